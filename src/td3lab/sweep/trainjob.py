"""What one training of a sweep is: a `TrainJob`, typed, made from a job of the plan. The
command line that runs it belongs to cli (`cli.train.job_arguments`), which passes that
function down to the executor: the sweep never spells an option of `td3lab train`."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from td3lab.runfolder import layout
from td3lab.sweep.options import CompareOptions
from td3lab.sweep.plan import Planned


@dataclass(frozen=True)
class TrainJob:
    """One `td3lab train`: the run folders it trains, new or resumed, and with how many
    threads. A new job trains one run from its config's sources; a resumed one carries
    its runs on from their folders (a population: all of them together), each folder's
    config.json being the config."""

    runs: tuple[Path, ...]  # the run folders; a population's members in its order
    resume: bool  # the folders hold their runs
    threads: int  # PyTorch threads (the executor gives every thread pool of the process as many)
    # --env, the user's word: a new run's environment, and on resume what a module:Env id
    # needs to be imported (a folder alone never makes td3lab import code).
    env_id: str | None = None
    # New: the run's --total-steps (None: its config's). Resumed: the total the runs are
    # extended to (None: each keeps its own).
    total_steps: int | None = None
    # A new run's config, resolved by `td3lab train` as compare resolved it (unused on resume).
    algo: str | None = None
    seed: int | None = None
    config: Path | None = None  # the --config TOML file
    sets: tuple[str, ...] = ()  # every --set: the comparison's, then the run's grid values
    device: str | None = None


# What turns a TrainJob into `td3lab train`'s arguments (after `td3lab train`): cli's.
Command = Callable[[TrainJob], list[str]]


def train_job(
    job: list[Planned], options: CompareOptions, threads: int, resume: bool | None = None
) -> TrainJob:
    """The TrainJob of a job of the plan, in this machine's --out. `resume`: whether the
    folders hold their runs, by default as they do now (a population's always do:
    `prepare_population` first). The Ray driver asks for both, as only the node knows."""
    first = job[0]
    if resume is None:
        resume = len(job) > 1 or first.state == "unfinished"
    runs = tuple(p.folder for p in job)
    if resume:
        extended = any(p.extends_from is not None for p in job)
        total = first.total_steps if extended else None
        return TrainJob(runs, True, threads, options.env_id, total)
    return TrainJob(
        runs,
        False,
        threads,
        options.env_id,
        options.total_steps,
        algo=first.algo,
        seed=first.seed,
        config=options.config,
        sets=(*options.sets, *first.sets),
        device=options.device,
    )


def prepare_population(job: list[Planned]) -> None:
    """A population resumes all its members' folders together (`TrainJob.resume`), so a
    new member's folder gets its config.json first; it is unfinished from then on."""
    if len(job) == 1:
        return
    for p in job:
        if p.state == "new":
            p.folder.mkdir(parents=True, exist_ok=True)
            layout.write_config(p.folder, p.config)
            p.state = "unfinished"

"""Planning a sweep (`td3lab compare`): which runs, what each run folder holds now, and
the `td3lab train` command that trains or resumes each. The executors (`local`, `ray`)
import this module and never each other."""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from td3lab.config import flatten
from td3lab.errors import UsageError
from td3lab.runfolder import layout
from td3lab.runfolder.paths import check_output_folder

# How a run is trained: `td3lab train` in a fresh interpreter. Tests point this elsewhere.
TRAIN_COMMAND = [sys.executable, "-m", "td3lab", "train"]
DEFAULT_PROGRESS_S = 60.0


@dataclass
class Planned:
    """One run of the comparison and what its folder holds now."""

    algo: str
    seed: int
    grid: list[tuple[str, str]]  # (field, value as given on the command line)
    folder: Path
    config: dict[str, Any]
    state: str = "new"  # new, finished, unfinished or diverged
    # The folder's total_steps where it is smaller than this comparison's: the run, finished
    # or not, resumes and is extended (`train --resume RUN --total-steps N`).
    extends_from: int | None = None

    @property
    def label(self) -> str:
        grid = f" ({', '.join(f'{k}={v}' for k, v in self.grid)})" if self.grid else ""
        return f"{self.algo}{grid} seed {self.seed}"

    @property
    def to_train(self) -> bool:
        """Whether compare trains it: not finished, nor diverged (it would only diverge
        again; the user decides, docs/checkpoints.md)."""
        return self.state in ("new", "unfinished")

    @property
    def total_steps(self) -> int:
        total = self.config.get("total_steps", 0)
        return total if isinstance(total, int) else 0

    @property
    def sets(self) -> list[str]:
        return [f"{k}={v}" for k, v in self.grid]


def cpu_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def split_values(text: str) -> list[str]:
    """Split `v1,v2,...` on the commas that are not inside [...], {...} or quotes."""
    values, depth, quote, current = [], 0, "", []
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            values.append("".join(current).strip())
            current = []
            continue
        current.append(ch)
    values.append("".join(current).strip())
    return values


def parse_grid(items: list[str], sets: list[str]) -> list[tuple[str, list[str]]]:
    """`--grid FIELD=v1,v2` options as (field, [values]), rejecting what cannot be crossed."""
    grid: list[tuple[str, list[str]]] = []
    set_fields = {s.split("=", 1)[0].strip() for s in sets}
    for item in items:
        name, sep, raw = item.partition("=")
        name = name.strip()
        if not sep or not name or not raw.strip():
            raise UsageError(f"--grid expects FIELD=v1,v2,..., got '{item}'")
        if name in ("algo", "seed"):
            raise UsageError(f"--grid {name}: use --{name}s for that")
        if name in (g[0] for g in grid):
            raise UsageError(f"--grid {name} is given twice")
        if name in set_fields:
            raise UsageError(f"'{name}' is in both --set and --grid")
        values = split_values(raw)
        if any(not v for v in values):
            raise UsageError(f"--grid {name}: empty value in '{raw}'")
        if len(set(values)) != len(values):
            raise UsageError(f"--grid {name}: a value is repeated in '{raw}'")
        grid.append((name, values))
    return grid


def parse_seeds(text: str) -> list[int]:
    """`0,1,2` or `0-4` (inclusive) or a mix; seeds are non-negative and distinct."""
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        try:
            if "-" in part[1:]:
                lo, hi = part.split("-", 1)
                seeds += range(int(lo), int(hi) + 1)
            else:
                seeds.append(int(part))
        except ValueError:
            raise UsageError(f"--seeds expects numbers like 0,1,2 or 0-4, got '{text}'") from None
    if not seeds or any(s < 0 for s in seeds):
        raise UsageError(f"--seeds expects non-negative seeds, got '{text}'")
    if len(set(seeds)) != len(seeds):
        raise UsageError(f"--seeds repeats a seed: '{text}'")
    return seeds


def _slug(value: str) -> str:
    text = value.strip().strip("[]").replace(",", "-").replace(" ", "")
    return "".join(c if c.isalnum() or c in "._+-" else "_" for c in text) or "_"


def folder_name(algo: str, grid: list[tuple[str, str]], seed: int) -> str:
    """`td3-3c__seed0`, or with grid values `td3__actor_lr=0.0003__seed0`."""
    return "__".join([algo, *(f"{k}={_slug(v)}" for k, v in grid), f"seed{seed}"])


def _crossed(grid: list[tuple[str, list[str]]]) -> list[list[tuple[str, str]]]:
    combos: list[list[tuple[str, str]]] = [[]]
    for name, values in grid:
        combos = [c + [(name, v)] for c in combos for v in values]
    return combos


def plan(args: argparse.Namespace) -> list[Planned]:
    """Every run of the comparison, each config resolved (so validated) before any starts."""
    from td3lab.config import PRESETS, resolve

    algos = [a.strip() for a in args.algos.split(",") if a.strip()]
    if not algos:
        raise UsageError("--algos names no preset")
    unknown = [a for a in algos if a not in PRESETS]
    if unknown:
        raise UsageError(
            f"unknown preset(s) {', '.join(unknown)} (choose from {', '.join(PRESETS)})"
        )
    if len(set(algos)) != len(algos):
        raise UsageError("--algos repeats a preset")
    seeds = parse_seeds(args.seeds)
    grid = parse_grid(args.grid, args.sets)
    out = Path(args.out)
    check_output_folder(out)
    planned, names = [], set()
    spellings: dict[tuple[str, str], str] = {}
    for algo in algos:
        for combo in _crossed(grid):
            for seed in seeds:
                cfg = resolve(
                    algo=algo,
                    config_file=args.config,
                    sets=[*args.sets, *(f"{k}={v}" for k, v in combo)],
                    env_id=args.env_id,
                    seed=seed,
                    total_steps=args.total_steps,
                    device=getattr(args, "device", None),
                )
                config = _json(cfg.to_dict())
                _refuse_same_values(combo, flatten(config), spellings)
                name = folder_name(algo, combo, seed)
                if name in names:
                    raise UsageError(f"two grid values give the same run folder name '{name}'")
                names.add(name)
                planned.append(Planned(algo, seed, combo, out / name, config))
    # Seed by seed (every preset's seed 0 first): a comparison stopped part-way can
    # still compare every preset.
    planned.sort(key=lambda p: seeds.index(p.seed))
    for p in planned:
        p.state = _folder_state(p)
    return planned


def _refuse_same_values(
    combo: list[tuple[str, str]], resolved: dict[str, Any], spellings: dict[tuple[str, str], str]
) -> None:
    """Refuse two spellings of one grid value (`1e-3` and `0.001`): they would train two
    runs of the same config under two folder names. `spellings` maps each (field, resolved
    value) seen so far to the spelling that gave it."""
    for field, text in combo:
        key = (field, json.dumps(resolved.get(field), sort_keys=True))
        first = spellings.setdefault(key, text)
        if first != text:
            raise UsageError(
                f"--grid {field}: {first} and {text} are the same value ({key[1]}) and would "
                "train the same run twice; give it once"
            )


def config_warnings(runs: list[Planned]) -> list[str]:
    """Each config warning (`config.warnings_for`) once, with how many runs it concerns."""
    from td3lab.config import from_dict, warnings_for

    found: dict[str, int] = {}
    for p in runs:
        for w in warnings_for(from_dict(p.config)):
            found[w] = found.get(w, 0) + 1
    return [f"{w} ({n} of {len(runs)} runs)" for w, n in found.items()]


def plan_line(runs: list[Planned], out: Path) -> str:
    """`td3lab compare: 15 run(s) into OUT: 3 finished, 1 unfinished, 11 new`."""
    counts = {s: sum(p.state == s for p in runs) for s in ("finished", "unfinished", "new")}
    diverged = sum(p.state == "diverged" for p in runs)
    extends = extension_line(runs)
    return (
        f"td3lab compare: {len(runs)} run(s) into {out}: {counts['finished']} finished, "
        f"{counts['unfinished']} unfinished, {counts['new']} new"
        + (f", {diverged} diverged (skipped)" if diverged else "")
        + (f"; {extends}" if extends else "")
    )


def extension_line(runs: list[Planned]) -> str | None:
    """`extends 15 runs from 300,000 to 1,000,000 steps`, by the totals they had; None when
    no run is extended."""
    groups: dict[tuple[int, int], int] = {}
    for p in runs:
        if p.extends_from is not None:
            key = (p.extends_from, p.total_steps)
            groups[key] = groups.get(key, 0) + 1
    parts = [
        f"{n} run{'s' if n > 1 else ''} from {old:,} to {new:,} steps"
        for (old, new), n in sorted(groups.items())
    ]
    return f"extends {', '.join(parts)}" if parts else None


def print_plan(runs: list[Planned], jobs: list[list[Planned]]) -> None:
    """What --dry-run prints: the finished runs, then the jobs in the order they start,
    each run with its state, its steps so far and its folder."""
    for p in runs:
        if p.state == "finished":
            print(f"  {p.label}: finished -> {p.folder}")
        elif p.state == "diverged":
            print(f"  {p.label}: {diverged_text(p)}")
    for i, job in enumerate(jobs, 1):
        together = f" (population of {len(job)})" if len(job) > 1 else ""
        for p in job:
            done = layout.resume_step(p.folder) if p.state == "unfinished" else 0
            steps = f", resumes at {done:,}/{p.total_steps:,} steps" if done else ""
            if p.extends_from is not None:
                steps += f", extends from {p.extends_from:,}"
            print(f"  {i}. {p.label}: {p.state}{steps}{together} -> {p.folder}")


def print_warnings(runs: list[Planned]) -> None:
    for warning in config_warnings(runs):
        print(f"td3lab compare: warning: {warning}", file=sys.stderr, flush=True)


def _json(value: Any) -> Any:
    """The value as config.json stores it (tuples become lists, and so on)."""
    return json.loads(json.dumps(value))


def _folder_state(p: Planned) -> str:
    folder = p.folder
    check_output_folder(folder, "run folder")  # a dangling link, say: its training would fail
    if not folder.exists() or (folder.is_dir() and not any(folder.iterdir())):
        return "new"
    if not folder.is_dir():
        raise UsageError(f"{folder} exists and is not a folder")
    if not layout.is_run_folder(folder):
        raise UsageError(
            f"{folder} exists but holds no {layout.CONFIG}: not a run folder; move it away"
        )
    try:
        existing = layout.read_config(folder)
    except UsageError as e:
        raise UsageError(f"{e}; move the folder away") from None
    old, new = flatten(existing), flatten(p.config)
    have, want = old.get("total_steps"), new.get("total_steps")
    # A smaller total_steps is a run to extend, checked below; any other difference refuses.
    longer = type(have) is int and type(want) is int and have < want
    # Only fields both know are compared, so that a td3lab that adds a field can still resume.
    for key in sorted(old.keys() & new.keys() - ({"total_steps"} if longer else set())):
        if old[key] != new[key]:
            shorter = " (a run can only be extended)" if key == "total_steps" else ""
            raise UsageError(
                f"{folder} holds a run with {key}={json.dumps(old[key])}, this comparison asks "
                f"for {json.dumps(new[key])}{shorter}; use another --out or move the folder away"
            )
    status = layout.read_status(folder)
    if status.state == "diverged":
        return "diverged"
    if longer:
        from td3lab.config import from_dict
        from td3lab.train.loop import check_extension

        check_extension(from_dict(existing), want, layout.resume_step(folder), folder)
        p.extends_from = have
        return "unfinished"
    return "finished" if status.finished(p.config.get("total_steps")) else "unfinished"


def diverged_text(p: Planned) -> str:
    """What compare says of a run that diverged in an earlier compare, which it skips."""
    reason = layout.read_status(p.folder).text("reason") or "no reason recorded"
    return (
        f"DIVERGED earlier ({reason}), skipped; to train it again, move the folder away or "
        f"resume it from its last finite checkpoint (td3lab train --resume {p.folder})"
    )


def populations(
    todo: list[Planned], args: argparse.Namespace, local: bool = True
) -> list[list[Planned]]:
    """The jobs of a sweep: its unfinished runs grouped into populations (one job each),
    or each run alone with `--population off`. `auto` forms new populations where they
    pay (`population_pays`), `on` wherever they can be formed.

    Runs share a population when their configs differ only in `config.PER_AGENT`; every
    other difference makes separate populations, never a wrong one. A population that has
    started (its members' run.json name it) is formed again exactly, so that it resumes
    exactly; a run started alone stays alone. New runs are split into populations of
    sizes as even as possible, at most `--max-population` or as many as fit in memory
    (`local`: this machine's; a Ray cluster's nodes check their own)."""
    from td3lab.config import from_dict, population_key

    mode = getattr(args, "population", None) or "auto"
    cap = getattr(args, "max_population", None)
    if cap is not None and cap < 1:
        raise UsageError("--max-population must be at least 1")
    if mode == "off" or not todo:
        return longest_first([[p] for p in todo], todo, local)
    groups: dict[str, list[Planned]] = {}
    for p in todo:
        groups.setdefault(population_key(p.config), []).append(p)
    jobs = []
    for group in groups.values():
        fresh, started = _started(group)
        jobs += started
        if not fresh:
            continue
        cfg = from_dict(fresh[0].config)
        if mode == "auto" and not population_pays(cfg):
            jobs += [[p] for p in fresh]
            continue
        limit = _fits(cfg, len(fresh), cap, local)
        n = math.ceil(len(fresh) / limit)
        size, extra = divmod(len(fresh), n)
        start = 0
        for i in range(n):
            end = start + size + (i < extra)
            jobs.append(fresh[start:end])
            start = end
    return longest_first(jobs, todo, local)


def longest_first(
    jobs: list[list[Planned]], todo: list[Planned], local: bool
) -> list[list[Planned]]:
    """Seed by seed as `plan` orders the runs, and within a seed the job with the most work
    left first: the slowest trainings start early instead of running alone at the end of
    the sweep beside idle workers (a population's seed is its first member's). `local`:
    the environments' sizes count too; a Ray driver, which need not have the nodes'
    environments, counts the hidden layers alone."""
    from td3lab.config import from_dict

    rank: dict[int, int] = {}
    for p in todo:
        rank.setdefault(p.seed, len(rank))
    dims: dict[str, tuple[int, int]] = {}

    def work(p: Planned) -> float:
        cfg = from_dict(p.config)
        if cfg.env_id not in dims:
            dims[cfg.env_id] = (0, 0)
            if local:
                # An order is no reason to refuse a sweep: a training reports a broken
                # environment itself.
                with contextlib.suppress(Exception):
                    dims[cfg.env_id] = env_dims(cfg.env_id)
        left = max(0, p.total_steps - layout.resume_step(p.folder))
        return left * step_cost(cfg, *dims[cfg.env_id])

    def key(job: list[Planned]) -> tuple[int, float, int]:
        return rank[job[0].seed], -sum(work(p) for p in job), todo.index(job[0])

    return sorted(jobs, key=key)


def step_cost(cfg: Any, obs_dim: int, act_dim: int) -> float:
    """Multiply-adds of one environment step's update, counted from the network sizes: it
    orders the dear presets as their measured speeds do (docs/speed.md). Each critic update
    runs the target actor, every target critic, and every critic forward and backward;
    every `policy_delay` updates the actor goes forward and backward through a critic."""
    from td3lab.train.memory import network_parameters

    actor, critic = network_parameters(cfg, obs_dim, act_dim)
    critic_update = actor + 4 * cfg.n_critics * critic
    actor_update = 3 * (actor + critic) / cfg.policy_delay
    return cfg.batch_size * (critic_update + actor_update)


def _started(group: list[Planned]) -> tuple[list[Planned], list[list[Planned]]]:
    """The runs of a group that have not started, and the jobs of those that have: each
    started population whose members are all here, as it was; every other started run
    alone."""
    fresh, by_marker, alone = [], {}, []
    for p in group:
        status = layout.read_status(p.folder)
        if status.values is None and not layout.list_checkpoints(p.folder):
            fresh.append(p)
            continue
        names = status.names("population")
        if names is not None and len(names) > 1:
            by_marker.setdefault(json.dumps(names), []).append(p)
        else:
            alone.append([p])
    jobs = []
    for marker, members in by_marker.items():
        names = json.loads(marker)
        if sorted(p.folder.name for p in members) == sorted(names):
            jobs.append(sorted(members, key=lambda p: names.index(p.folder.name)))
        else:  # some members finished, are elsewhere, or went on alone
            alone += [[p] for p in members]
    return fresh, jobs + alone


def population_pays(cfg: Any) -> bool:
    """Whether runs of `cfg` train faster as one population than one at a time: on a GPU,
    where one agent uses a sliver of the chip. No CPU kind has measured faster, fp32 or
    bf16 (docs/speed.md, "Populations"), so a CPU forms them only with `--population on`.
    Judged from the config and this machine (for Ray: the driver's)."""
    import torch

    device = str(cfg.device)
    return device.startswith("cuda") or (device == "auto" and torch.cuda.is_available())


def _fits(cfg: Any, size: int, cap: int | None, local: bool) -> int:
    """The largest population of `cfg`'s runs to form: `cap`, refused here with one line
    when that many would not fit in this machine's memory; else as many as fit (on a Ray
    cluster, whose nodes this machine cannot measure: all of them, each node's training
    refusing what does not fit there)."""
    if not local:
        return cap or size
    from td3lab.train.loop import resolve_device
    from td3lab.train.memory import check_fits, max_population

    obs_dim, act_dim = env_dims(cfg.env_id)
    device = resolve_device(cfg.device)
    if cap is not None:
        check_fits(cfg, obs_dim, act_dim, device, agents=min(cap, size))
        return cap
    fits = max_population(cfg, obs_dim, act_dim, device)
    return max(1, fits) if fits is not None else size


@functools.cache
def env_dims(env_id: str) -> tuple[int, int]:
    """Observation and action sizes of the user's own environment (--env, --config), made
    once per process however many plans ask."""
    from td3lab.train.envs import make_env

    env = make_env(env_id)
    try:
        return env.observation_space.shape[0], env.action_space.shape[0]
    finally:
        env.close()


def population_line(jobs: list[list[Planned]]) -> str:
    """`populations: 5 jobs (3, 3, 3, 3, 3 runs); each trains its runs as one computation`."""
    sizes = ", ".join(str(len(job)) for job in jobs)
    return (
        f"populations: {len(jobs)} job(s) of {sizes} run(s); each trains its runs as one "
        "batched computation (--population off: one training per run)"
    )


def job_name(job: list[Planned]) -> str:
    """The log name of a job: its run's folder, or the first member's and how many more."""
    first = job[0].folder.name
    return first if len(job) == 1 else f"{first}+{len(job) - 1}"


def job_args(
    job: list[Planned],
    args: argparse.Namespace,
    threads: int,
    folders: list[str] | None = None,
) -> list[str]:
    """The arguments of `td3lab train` (after `train`) for a job. A population resumes
    all its members' folders (`train --resume RUN RUN ...`), so a new member's
    config.json is written first: this function writes it. `folders` stand in for the
    members' folders where the job trains somewhere else (a Ray node)."""
    if len(job) == 1:
        folder = None if folders is None else folders[0]
        return train_args(job[0], args, threads, folder)
    for p in job:
        if p.state == "new":
            p.folder.mkdir(parents=True, exist_ok=True)
            layout.write_config(p.folder, p.config)
            p.state = "unfinished"
    env = ["--env", args.env_id] if args.env_id is not None else []
    folders = [str(p.folder) for p in job] if folders is None else folders
    return ["--resume", *folders, *env, *_extend(job), "--threads", str(threads), "--no-progress"]


def _extend(job: list[Planned]) -> list[str]:
    """`--total-steps N` where a resumed job is extended (a population's members alike)."""
    if all(p.extends_from is None for p in job):
        return []
    return ["--total-steps", str(job[0].total_steps)]


def job_argv(job: list[Planned], args: argparse.Namespace, threads: int) -> list[str]:
    return [*TRAIN_COMMAND, *job_args(job, args, threads)]


def train_args(
    p: Planned,
    args: argparse.Namespace,
    threads: int,
    folder: Path | str | None = None,
    config: Path | str | None = None,
    state: str | None = None,
) -> list[str]:
    """The arguments of `td3lab train` for this run (after `train`). `folder`, `config` and
    `state` stand in for the run folder, the --config file and the folder's state where the
    run trains somewhere else (a Ray node); by default they are this machine's."""
    folder = p.folder if folder is None else folder
    config = args.config if config is None else config
    common = ["--threads", str(threads), "--no-progress"]
    if (state or p.state) == "unfinished":
        # The folder's config.json is the config; train refuses any other option with it
        # but --env, which a module:Env id needs (the user's word, not the folder's), and
        # --total-steps, which extends it.
        env = ["--env", args.env_id] if args.env_id is not None else []
        return ["--resume", str(folder), *env, *_extend([p]), *common]
    argv = ["--algo", p.algo, "--seed", str(p.seed), "--out", str(folder)]
    if config is not None:
        argv += ["--config", str(config)]
    if args.env_id is not None:
        argv += ["--env", args.env_id]
    if args.total_steps is not None:
        argv += ["--total-steps", str(args.total_steps)]
    if getattr(args, "device", None) is not None:
        argv += ["--device", args.device]
    for item in [*args.sets, *p.sets]:
        argv += ["--set", item]
    return argv + common


def train_argv(p: Planned, args: argparse.Namespace, threads: int) -> list[str]:
    return [*TRAIN_COMMAND, *train_args(p, args, threads)]


def child_env(threads: int) -> dict[str, str]:
    env = dict(os.environ)
    # Every thread pool of the child, not only PyTorch's intra-op one, gets the same limit.
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        env[var] = str(threads)
    # The child must import the same td3lab as this process, installed or not.
    src = str(Path(__file__).resolve().parent.parent)
    env["PYTHONPATH"] = os.pathsep.join([src, *filter(None, [env.get("PYTHONPATH")])])
    return env


# Starts a training the way a shell would, from whichever executor runs it:
# - with the signal mask cleared and SIGINT/SIGTERM at their defaults: a Ray worker runs
#   with SIGINT blocked, and a blocked mask survives exec, so the training would never see
#   the SIGINT that asks it to checkpoint and stop;
# - dying with its parent (Linux's PR_SET_PDEATHSIG survives exec), so that a killed
#   compare or Ray worker leaves no orphan training behind, still holding its run's lock.
# After the exec the process is exactly the argv it was given.
_LAUNCH = """\
import ctypes, os, signal, sys
signal.pthread_sigmask(signal.SIG_SETMASK, [])
for signum in (signal.SIGINT, signal.SIGTERM):
    signal.signal(signum, signal.SIG_DFL)
try:
    ctypes.CDLL(None).prctl(1, signal.SIGKILL)
except (OSError, AttributeError):
    pass
if os.getppid() != int(sys.argv[1]):
    sys.exit(1)
os.execv(sys.argv[2], sys.argv[2:])
"""


def launch_argv(argv: list[str]) -> list[str]:
    """`argv` (a program's path and its arguments) started through `_LAUNCH`, as a child
    of this process that dies with it. Popen this from the thread that waits for it: the
    death signal follows the thread that forked."""
    return [sys.executable, "-c", _LAUNCH, str(os.getpid()), *argv]


def last_line(path: Path) -> str:
    try:
        lines = [ln.strip() for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    return lines[-1][:200] if lines else ""


def auto_workers(jobs: list[list[Planned]], cores: int, threads: int | None) -> int:
    """`--workers auto`: up to one training per core (per --threads cores), no more than
    there are jobs or than fit in memory together; one where a job trains on a GPU, as
    several processes sharing one were not measured (docs/speed.md, "Trainings side by
    side"). The configs are the user's own (--env, --config), so their envs may be made."""
    import torch

    from td3lab.config import from_dict
    from td3lab.train.loop import resolve_device
    from td3lab.train.memory import PROCESS, available_host, need

    cpu = torch.device("cpu")
    largest = 0
    for job in jobs:
        cfg = from_dict(job[0].config)
        if resolve_device(cfg.device).type != "cpu":
            return 1
        one = need(cfg, *env_dims(cfg.env_id))
        largest = max(largest, one.times(len(job)).host(cpu) + PROCESS)
    n = max(1, min(len(jobs), cores // (threads or 1)))
    room = available_host()
    if room is not None and largest:
        n = min(n, max(1, room // largest))
    return n


def threads_per_run(args: argparse.Namespace, cores: int, workers: int) -> int:
    """Threads per training: --threads, else the cores split among the workers that run.
    `--workers auto` asks for no more workers than --threads leaves cores for."""
    auto = args.workers == "auto"
    if not auto and args.workers < 1:
        raise UsageError("--workers must be at least 1")
    if not auto and args.workers > cores:
        raise UsageError(
            f"--workers {args.workers} exceeds the {cores} CPU core(s) this process may use"
        )
    if args.threads is None:
        return max(1, cores // workers)
    if args.threads < 1:
        raise UsageError("--threads must be at least 1")
    if (1 if auto else args.workers) * args.threads > cores:
        asked = (
            f"--threads {args.threads}"
            if auto
            else (f"--workers {args.workers} × --threads {args.threads}")
        )
        raise UsageError(
            f"{asked} exceeds the {cores} CPU core(s); oversubscribed trainings run many "
            "times slower"
        )
    return args.threads


def progress_every(args: argparse.Namespace) -> float:
    every = getattr(args, "progress_every", None)
    every = DEFAULT_PROGRESS_S if every is None else every
    if not (math.isfinite(every) and every >= 0):
        raise UsageError("--progress-every must be a number of seconds, 0 or more")
    return every


def raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt

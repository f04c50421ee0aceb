"""`td3lab train`: one run into its folder, or `--resume` of one run or of a population; and
`job_arguments`, the one maker of `td3lab train`'s command line for a sweep's `TrainJob`."""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path
from typing import Any

from td3lab.cli import width, wrap
from td3lab.errors import Diverged, RunFailed, UsageError
from td3lab.sweep.trainjob import TrainJob


def _field_lines() -> str:
    """The --set reference, each help wrapped to the terminal beside its field's name."""
    import textwrap

    from td3lab.config import field_help

    columns = width()
    lines = []
    for name, text, default in field_help():
        wrapped = textwrap.wrap(
            f"{text} (default {default!r})",
            width=columns,
            initial_indent=f"  {name:26s} ",
            subsequent_indent=" " * 29,
        )
        lines += wrapped
    return "\n".join(lines)


def register(sub: argparse._SubParsersAction) -> None:
    from td3lab.config import PRESETS

    fields = _field_lines()
    p = sub.add_parser(
        "train",
        help="train one agent into a run folder",
        description=wrap(
            "Train one agent. Config: defaults < --algo preset < --config file "
            "< --env/--seed/--total-steps < --set FIELD=VALUE."
        ),
        epilog="config fields for --set:\n" + fields,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--algo", help=f"preset: {', '.join(PRESETS)}")
    p.add_argument("--config", type=Path, help="TOML config file (see configs/)")
    p.add_argument(
        "--env",
        dest="env_id",
        help="Gymnasium environment id; with --resume, the run's own id, needed when it "
        "names a module to import (module:Env)",
    )
    p.add_argument("--seed", type=int)
    p.add_argument(
        "--total-steps",
        type=int,
        help="environment steps to train for; with --resume, a larger number extends the "
        "run (exactly as if it had been asked for from the start)",
    )
    p.add_argument("--device", help="cpu, cuda or auto")
    p.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a config field (dotted for nested, e.g. network.hidden=[256,256])",
    )
    p.add_argument("--out", type=Path, help="run folder (default runs/ALGO-ENV-sSEED)")
    p.add_argument(
        "--resume",
        type=Path,
        nargs="+",
        metavar="RUN",
        help="carry on RUN from its latest checkpoint; several RUNs whose configs differ "
        "only in per-agent fields (seed, learning rates, tau, gamma, noise) carry on as one "
        "population, trained as one batched computation (what td3lab compare starts)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="replace an existing run folder (one with a config.json; nothing else)",
    )
    p.add_argument("--threads", type=int, help="PyTorch intra-op threads")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def job_arguments(job: TrainJob) -> list[str]:
    """`td3lab train`'s arguments (after `td3lab train`) for a sweep's job: the one place
    they are made, for every executor (compare passes this function down to the sweep). A
    sweep's trainings write to logs, never a progress bar."""
    common = ["--threads", str(job.threads), "--no-progress"]
    env = ["--env", job.env_id] if job.env_id is not None else []
    if job.resume:
        # The folders' config.json is the config; train refuses any other option with it
        # but --env, which a module:Env id needs (the user's word, not the folder's), and
        # --total-steps, which extends the runs.
        total = ["--total-steps", str(job.total_steps)] if job.total_steps is not None else []
        return ["--resume", *(str(run) for run in job.runs), *env, *total, *common]
    (run,) = job.runs
    argv = ["--algo", str(job.algo), "--seed", str(job.seed), "--out", str(run)]
    if job.config is not None:
        argv += ["--config", str(job.config)]
    argv += env
    if job.total_steps is not None:
        argv += ["--total-steps", str(job.total_steps)]
    if job.device is not None:
        argv += ["--device", job.device]
    for item in job.sets:
        argv += ["--set", item]
    return argv + common


def run(args: argparse.Namespace) -> int:
    import torch

    if args.threads is not None:
        if args.threads < 1:
            raise UsageError("--threads must be at least 1")
        torch.set_num_threads(args.threads)
    if args.resume is None:
        trainer = _new(args)
    else:
        runs = _resumed_runs(args)
        if len(runs) > 1:
            return _train_population(runs, args)
        trainer = _resume(runs[0], args)
        if trainer is None:
            return 0
    return _run(trainer, [trainer], "checkpoint saved", str(trainer.out))


def _new(args: argparse.Namespace) -> Any:
    """A new run's Trainer, its folder checked (and replaced with --force)."""
    from td3lab.config import resolve, warnings_for
    from td3lab.runfolder.layout import lock_run
    from td3lab.runfolder.paths import check_output_folder
    from td3lab.train.loop import Trainer

    cfg = resolve(
        algo=args.algo,
        config_file=args.config,
        sets=args.sets,
        env_id=args.env_id,
        seed=args.seed,
        total_steps=args.total_steps,
        device=args.device,
    )
    out = args.out or Path("runs") / f"{cfg.algo}-{cfg.env_id}-s{cfg.seed}"
    check_output_folder(out, force=args.force)
    if out.is_dir() and any(out.iterdir()):
        if not args.force:
            raise UsageError(
                f"run folder {out} already exists; use --resume {out} to carry on "
                "or --force to replace it"
            )
        _check_replaceable(out)
    # Everything that can be refused (the environment too) is checked before the folder exists.
    trainer = Trainer(cfg, out, progress=not args.no_progress)
    for warning in warnings_for(cfg):
        print(f"td3lab: warning: {warning}", file=sys.stderr)
    if args.force and out.exists():
        lock_run(out).close()  # refuses to delete a folder that is training
        shutil.rmtree(out)
    print(
        f"td3lab: training {cfg.algo} on {cfg.env_id} (seed {cfg.seed}) into {out}",
        file=sys.stderr,
    )
    return trainer


def _check_replaceable(out: Path) -> None:
    """--force deletes `out`: only a run folder, and never the working folder or one
    around it."""
    from td3lab.runfolder import layout

    if not layout.is_run_folder(out):
        raise UsageError(
            f"--force replaces a run folder, and {out} is none (no {layout.CONFIG}): "
            "name a new or empty folder with --out"
        )
    here, target = Path.cwd().resolve(), out.resolve()
    if here == target or target in here.parents:
        raise UsageError(f"--force would delete {out}, which holds the working folder {here}")


def _resumed_runs(args: argparse.Namespace) -> list[Path]:
    """The --resume folders, refused with any option but --env and --total-steps, or
    named twice."""
    given = [
        f for f in ("algo", "config", "seed", "device", "out") if getattr(args, f) is not None
    ] + (["set"] if args.sets else [])
    if given or args.force:
        raise UsageError(
            "--resume takes its config from the run folder (--total-steps aside, which "
            "extends it); drop the other options"
        )
    runs = args.resume
    seen: dict[Path, Path] = {}
    for run in runs:
        if run.resolve() in seen:
            raise UsageError(f"--resume names {run} twice")
        seen[run.resolve()] = run
    return runs


def _resume(run: Path, args: argparse.Namespace) -> Any:
    """The Trainer that carries `run` on; None when it had finished already (then said)."""
    from td3lab.train.loop import Trainer

    trainer = Trainer.resume(
        run, progress=not args.no_progress, env_id=args.env_id, total_steps=args.total_steps
    )
    for note in trainer.notes:
        print(f"td3lab: warning: {note}", file=sys.stderr)
    if trainer.extended_from is not None:
        print(
            f"td3lab: extending {run} from {trainer.extended_from:,} to "
            f"{trainer.cfg.total_steps:,} steps",
            file=sys.stderr,
        )
    if trainer.trained:
        trainer.complete()
        print(f"td3lab: {run} already finished ({trainer.step} steps)", file=sys.stderr)
        return None
    print(f"td3lab: resuming {run} at step {trainer.step}", file=sys.stderr)
    return trainer


def _run(job: Any, trainers: list[Any], saved: str, resume: str) -> int:
    """Train a run or a population; its exit status, and what to do next."""
    from td3lab.train.loop import Interrupted

    try:
        job.run()
    except RunFailed as e:
        print(f"td3lab: error: {e}", file=sys.stderr)
        return 1
    except Diverged as e:  # run.json says diverged; its last checkpoint is finite
        print(f"td3lab: error: {e}", file=sys.stderr)
        return 3
    except Interrupted as e:
        print(
            f"td3lab: stopped at step {e.step}; {saved}, resume with "
            f"td3lab train --resume {resume}",
            file=sys.stderr,
        )
        return 128 + e.signum
    for trainer in trainers:
        _summary(trainer)
    return 0


def _train_population(runs: list[Path], args: argparse.Namespace) -> int:
    from td3lab.train.population import Population

    for run in runs:
        if not run.is_dir():
            raise UsageError(f"{run} is not a run folder")
    population = Population.resume(
        runs, progress=not args.no_progress, env_id=args.env_id, total_steps=args.total_steps
    )
    for note in population.notes:
        print(f"td3lab: warning: {note}", file=sys.stderr)
    names = ", ".join(str(r) for r in runs)
    # A member may be at the new total already (an interrupted extension).
    extended = next((m.extended_from for m in population.members if m.extended_from), None)
    if extended is not None:
        print(
            f"td3lab: extending {names} from {extended:,} to {population.cfg.total_steps:,} steps",
            file=sys.stderr,
        )
    if population.step >= population.cfg.total_steps:
        population.complete()
        print(f"td3lab: {names} already finished ({population.step} steps)", file=sys.stderr)
        return 0
    print(
        f"td3lab: training {len(runs)} runs as one population from step {population.step}: {names}",
        file=sys.stderr,
    )
    resume = " ".join(str(r) for r in runs)
    return _run(population, population.members, "checkpoints saved", resume)


def _summary(trainer: Any) -> None:
    """What a finished run gave and where to look next."""
    from td3lab.runfolder import layout
    from td3lab.text import duration

    out, wall = trainer.out, trainer.wall_time()
    best = trainer.counters.best_eval
    lines = [f"td3lab: finished {trainer.step:,} steps in {duration(wall)} into {out}"]
    if trainer.counters.last_eval is not None and best is not None:
        lines.append(
            f"  evaluation return: final {trainer.counters.last_eval:.1f}, best {best[0]:.1f} "
            f"at step {best[1]:,}"
        )
    files = [f"{name}.csv" for name in layout.LOGS]
    files += [layout.BEST] if best is not None else []
    which = "" if best is not None else " --checkpoint last"
    lines += [
        f"  files: {out}/{', '.join(files)}, {layout.CHECKPOINTS}/",
        f"  next: td3lab eval {out}{which} --episodes 100 | td3lab record {out}{which} "
        f"--out video.mp4 | td3lab report {out}",
    ]
    print("\n".join(lines), file=sys.stderr)

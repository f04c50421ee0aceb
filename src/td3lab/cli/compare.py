"""`td3lab compare`: train every (preset, grid values, seed) into its own run folder, with
the local executor or on a Ray cluster (`td3lab.sweep`). Rerunning the same command skips
finished runs and resumes unfinished ones.

Here the command line becomes the sweep's typed `CompareOptions`, and the executor gets
`cli.train.job_arguments`, which makes each of its jobs into `td3lab train`'s command line:
the sweep (a layer below cli) imports neither cli nor argparse's Namespace."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from td3lab.cli.train import job_arguments
from td3lab.errors import UsageError
from td3lab.sweep.options import CompareOptions

RAY_ONLY = {
    "address": "--address",
    "max_concurrent": "--max-concurrent",
    "max_retries": "--max-retries",
    "transfer": "--transfer",
}


def workers_value(text: str) -> int | str:
    """`--workers`: a count, or `auto`."""
    if text == "auto":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expects a number or auto, not {text!r}") from None


def _check_backend_options(args: argparse.Namespace) -> None:
    backend = getattr(args, "backend", "local")
    if backend == "local":
        given = [flag for key, flag in RAY_ONLY.items() if getattr(args, key, None) is not None]
        if given:
            raise UsageError(f"{given[0]} applies to --backend ray only")
    elif getattr(args, "workers", None) is not None:
        raise UsageError("--workers applies to --backend local; with Ray use --max-concurrent")


def options(args: argparse.Namespace) -> CompareOptions:
    """compare's parsed command line as the sweep takes it."""
    return CompareOptions(
        algos=args.algos,
        seeds=args.seeds,
        grid=tuple(args.grid),
        sets=tuple(args.sets),
        env_id=args.env_id,
        total_steps=args.total_steps,
        config=args.config,
        device=args.device,
        out=args.out,
        population=args.population,
        max_population=args.max_population,
        workers=args.workers,
        threads=args.threads,
        address=args.address,
        max_concurrent=args.max_concurrent,
        max_retries=args.max_retries,
        transfer=args.transfer,
        progress_every=args.progress_every,
        dry_run=args.dry_run,
        argv=tuple(getattr(args, "argv", ["compare"])),
    )


def run_compare(args: argparse.Namespace) -> int:
    _check_backend_options(args)
    if getattr(args, "backend", "local") == "ray":
        return ray_backend().run(options(args), command=job_arguments)
    from td3lab.sweep import local

    return local.run(options(args), command=job_arguments)


RAY_INSTALL_HINT = (
    "--backend ray needs Ray, an optional extra: from td3lab's folder, "
    "pip install -c constraints.txt -e '.[ray]'"
)


def ray_backend() -> Any:
    """td3lab.sweep.ray, imported only here: Ray is an optional extra (and slow to import)."""
    try:
        import ray  # noqa: F401
    except ImportError:
        raise UsageError(RAY_INSTALL_HINT) from None
    from td3lab.sweep import ray as backend

    return backend


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "compare",
        help="train several presets (and grid values) over several seeds",
        description="Train every (preset, grid values, seed) into its own run folder under "
        "--out, with --workers local processes (--backend local) or as tasks on a Ray "
        "cluster (--backend ray). Rerun the same command to skip finished runs and continue "
        "unfinished ones. Then: td3lab report OUT.",
    )
    _add_run_arguments(p)
    _add_executor_arguments(p)
    _add_ray_arguments(p)
    p.add_argument(
        "--progress-every",
        type=float,
        metavar="SECONDS",
        help="progress of the job and of each running run this often, when not on a terminal "
        "(default 60; a terminal gets a bar; 0: none)",
    )
    p.add_argument("--dry-run", action="store_true", help="print the plan and start nothing")
    p.set_defaults(func=run_compare)


def _add_run_arguments(p: argparse.ArgumentParser) -> None:
    """What the runs are: presets, seeds, grid, config, and where they go."""
    p.add_argument("--algos", required=True, help="comma-separated presets, e.g. ddpg,td3,td3-3c")
    p.add_argument("--seeds", default="0", help="seeds: 0,1,2 or 0-4 (default 0)")
    p.add_argument("--env", dest="env_id", help="Gymnasium environment id (default: the preset's)")
    p.add_argument("--total-steps", type=int, help="environment steps per run")
    p.add_argument("--config", type=Path, help="TOML config file applied to every run")
    p.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="config override for every run (repeatable)",
    )
    p.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="FIELD=V1,V2,...",
        help="cross these values of a config field with the presets and seeds (repeatable); "
        "list values keep their brackets: network.hidden=[64,64],[256,256]",
    )
    p.add_argument("--device", help="cpu, cuda or auto for every new run (default: the preset's)")
    p.add_argument(
        "--out",
        type=Path,
        default=Path("runs/compare"),
        help="parent of the run folders",
    )


def _add_executor_arguments(p: argparse.ArgumentParser) -> None:
    """How they train: the executor, populations, workers and threads."""
    p.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="local: a pool of processes on this machine (default); ray: one Ray task per run",
    )
    p.add_argument(
        "--population",
        choices=("auto", "on", "off"),
        default="auto",
        help="on: runs whose configs differ only in per-agent fields (seed, learning rates, "
        "tau, gamma, noise) train together as one batched computation, a population, each "
        "in its own run folder; auto (default): on where populations are faster (a GPU), "
        "else off; off: one training per run",
    )
    p.add_argument(
        "--max-population",
        type=int,
        metavar="K",
        help="at most K runs in one population (default: as many as fit in memory)",
    )
    p.add_argument(
        "--workers",
        type=workers_value,
        help="local: trainings at once, or auto: up to one per core (per --threads cores), "
        "as many as fit in memory, one on a GPU (default 1)",
    )
    p.add_argument(
        "--threads",
        type=int,
        help="PyTorch threads per training (local default: cores // workers; ray default 1, "
        "and the CPUs each task declares)",
    )


def _add_ray_arguments(p: argparse.ArgumentParser) -> None:
    ray = p.add_argument_group("--backend ray (docs/ray.md)")
    ray.add_argument(
        "--address",
        help="auto, or HOST:PORT of the head node (default: RAY_ADDRESS, else the cluster "
        "started on this machine, else a Ray instance on this machine alone)",
    )
    ray.add_argument(
        "--max-concurrent",
        type=int,
        help="at most this many tasks at once (a task trains one run, or one population)",
    )
    ray.add_argument(
        "--max-retries",
        type=int,
        help="retries of a run whose process or node dies (default 3); each resumes from "
        "the last checkpoint that reached --out",
    )
    ray.add_argument(
        "--transfer",
        choices=("auto", "stream", "shared"),
        help="how run folders reach --out: stream (sent back at each checkpoint and at the "
        "end), shared (every node sees --out at the same path), auto (default: shared where "
        "the node sees it)",
    )

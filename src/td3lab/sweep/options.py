"""What `td3lab compare` asks of a sweep, typed: cli builds it from its parsed command line
(`cli.compare.options`), and every part of the sweep reads it, never an argparse Namespace."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class CompareOptions:
    """compare's options as given, unchecked: each part of the sweep checks those it uses
    (the plan its runs, the executors their workers, threads and Ray options)."""

    # The runs: every (preset, grid values, seed), each config resolved from these.
    algos: str  # comma-separated presets
    seeds: str = "0"  # 0,1,2 or 0-4
    grid: tuple[str, ...] = ()  # each --grid FIELD=V1,V2,...
    sets: tuple[str, ...] = ()  # each --set FIELD=VALUE, for every run
    env_id: str | None = None
    total_steps: int | None = None
    config: Path | None = None  # the --config TOML file
    device: str | None = None
    out: Path = Path("runs/compare")  # the parent of the run folders
    # The jobs: runs alone, or grouped into populations.
    population: str = "auto"  # auto, on or off
    max_population: int | None = None
    # The executors.
    workers: int | str | None = None  # local: a count or auto; None: 1
    threads: int | None = None  # PyTorch threads per training
    address: str | None = None  # ray: the cluster
    max_concurrent: int | None = None
    max_retries: int | None = None
    transfer: str | None = None  # auto, stream or shared
    progress_every: float | None = None  # seconds; None: the default
    dry_run: bool = False
    argv: tuple[str, ...] = ("compare",)  # the command as typed, which --out records

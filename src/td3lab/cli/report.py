"""`td3lab report`: the paper's figures and Table 2, in numbers, from any set of run folders.

Only the command-line wiring: `td3lab --help` imports neither numpy nor matplotlib.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got '{text}'") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


# Replicates of a bootstrap: far more than any interval needs, and each costs memory.
MAX_BOOTSTRAP = 1_000_000


def _bootstrap(text: str) -> int:
    value = _positive_int(text)
    if value > MAX_BOOTSTRAP:
        raise argparse.ArgumentTypeError(f"must be at most {MAX_BOOTSTRAP:,}, got {value:,}")
    return value


def _threshold(text: str) -> float | str:
    if text.lower() == "none":
        return "none"
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or 'none', got '{text}'") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number or 'none', got '{text}'")
    return value


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "report",
        help="figures, Table 2 in numbers and statistics over seeds from run folders",
        description="Write report.md, a self-contained report.html and PNG figures from run "
        "folders (finished or still running). PATH is a run folder or a folder holding run "
        "folders at any depth. Runs are grouped by config.json's algo plus any config field "
        "that differs between runs of the same algo (the grid of `td3lab compare`).",
    )
    p.add_argument("paths", nargs="+", type=Path, metavar="PATH", help="run folder(s) or parents")
    p.add_argument("--out", type=Path, help="report folder (default: FIRST_PATH/report)")
    p.add_argument(
        "--window",
        type=_positive_int,
        default=100,
        help="episodes of the moving average of training returns (default 100)",
    )
    p.add_argument(
        "--threshold",
        type=_threshold,
        help="solved return line and target (default: the env's reward_threshold; 'none': off)",
    )
    p.add_argument(
        "--bootstrap",
        type=_bootstrap,
        default=2000,
        metavar="N",
        help="bootstrap replicates of every confidence interval (default 2000)",
    )
    p.add_argument(
        "--keep-runs",
        type=Path,
        metavar="DIR",
        help="first copy each run's metric files (config, run.json, CSVs; no checkpoints) "
        "into DIR under its name in the report, and write the report from the copies",
    )
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    import sys

    from td3lab.report.build import build_report

    # No --threshold: each environment's registry entry decides; 'none': no threshold at all.
    threshold = {None: "auto", "none": None}.get(args.threshold, args.threshold)
    out = args.out or Path(args.paths[0]) / "report"
    result = build_report(
        args.paths,
        out,
        window=args.window,
        threshold=threshold,
        reps=args.bootstrap,
        keep_runs=args.keep_runs,
    )
    for warning in result.warnings:
        print(f"td3lab report: warning: {warning}", file=sys.stderr)
    print(
        f"td3lab report: {result.n_runs} run(s) in {result.n_groups} group(s); "
        f"wrote {result.markdown} and {result.html.name} ({len(result.images)} figures), "
        f"{' and '.join(p.name for p in result.summary)}"
    )
    if result.unfinished:
        print(f"td3lab report: {len(result.unfinished)} run(s) unfinished:")
        for line in result.unfinished:
            print(f"  {line}")
    return 0

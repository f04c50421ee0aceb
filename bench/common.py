"""What every part of the speed benchmark (bench/run.py) shares: the shapes it measures at,
the names of td3lab's speed modes, rates from timed windows, and its worker processes."""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RUN = HERE / "run.py"  # the entry point, which also runs the workers (`run.py worker-...`)
RESULTS = HERE / "results"
PRESETS = ("ddpg", "td3", "td3-3c", "td3-new-layers", "td7")
OBS_DIM, ACT_DIM = 24, 4  # BipedalWalker-v3
BATCH = 256


def ab_arguments(p: argparse.ArgumentParser) -> None:
    """The A/B scripts' checkouts and presets (td7 only when asked: it is slow)."""
    p.add_argument("--before", type=Path, required=True, help="the old checkout's root")
    p.add_argument("--after", type=Path, required=True, help="the new checkout's root")
    p.add_argument(
        "--presets", nargs="*", choices=PRESETS, default=[p for p in PRESETS if p != "td7"]
    )


def mode_name(precision: str, compiled: bool) -> str:
    return f"{precision}+{'compile' if compiled else 'eager'}"


def compile_flag(compiled: bool) -> str:
    """The value of `compile` on a command line (`--compile`, `--set compile=`)."""
    return "true" if compiled else "false"


def all_modes() -> list[tuple[str, bool]]:
    """Every (precision, compile) mode td3lab offers."""
    from td3lab.config import PRECISIONS

    return [(p, c) for p in PRECISIONS if p != "auto" for c in (False, True)]


def native_bf16(device: str) -> bool:
    import torch

    from td3lab.algo.fast import native_bf16 as native

    return native(torch.device(device))


def default_mode(device: str = "cpu") -> tuple[str, bool]:
    """The default config's mode on this machine (precision `auto` resolved)."""
    import torch

    from td3lab.algo.fast import resolve_precision
    from td3lab.config import Config

    cfg = Config()
    return resolve_precision(cfg.precision, torch.device(device)), cfg.compile


def windows(marks: list[tuple[float, float]]) -> list[float]:
    """Rates between consecutive (count, seconds) marks."""
    return [
        (n1 - n0) / (t1 - t0)
        for (n0, t0), (n1, t1) in zip(marks[:-1], marks[1:], strict=True)
        if t1 > t0
    ]


def windowed_rate(
    fn: Callable[[int], None], seconds: float, window: int, sync: Callable[[], None]
) -> tuple[int, dict[str, Any]]:
    """Calls of `fn(i)` per second, for about `seconds`: the number of calls, and the median
    and best of windows of `window` calls (`sync` waits for the device at each window's end)."""
    marks = [(0, time.perf_counter())]
    n, deadline = 0, time.perf_counter() + seconds
    while time.perf_counter() < deadline:
        for _ in range(window):
            fn(n)
            n += 1
        sync()
        marks.append((n, time.perf_counter()))
    return n, rate_summary(windows(marks))


def rate_summary(rates: list[float]) -> dict[str, Any]:
    return {
        "median": statistics.median(rates) if rates else None,
        "best": max(rates) if rates else None,
        "windows": [round(r, 2) for r in rates],
    }


def pooled(rounds: list[dict[str, Any]]) -> dict[str, Any]:
    """One end-to-end figure from the same run repeated in several rounds: the median and
    best of all their windows; each run's own result is kept under `rounds`."""
    if "skipped" in rounds[0]:
        return rounds[0]
    per_run = (
        "steps_per_s", "steps_per_s_overall", "process_s", "first_window_s",
        "run_json_steps_per_s", "warnings",
    )  # fmt: skip
    out = {k: v for k, v in rounds[0].items() if k not in per_run}
    out["steps_per_s"] = rate_summary([w for r in rounds for w in r["steps_per_s"]["windows"]])
    out["rounds"] = rounds
    return out


def warning_lines(stderr: str) -> list[str]:
    """The first five lines of a process's stderr that mention a warning."""
    return [line for line in stderr.splitlines() if "warning" in line.lower()][:5]


def run_process(
    cmd: list[str], timeout: float, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess:
    """Run `cmd` from the repository root, its output captured; a failure raises with the
    end of its stderr."""
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, cwd=ROOT)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[:4])} ... failed:\n{p.stderr[-3000:]}")
    return p


def child(args: list[str], timeout: float, env: dict[str, str] | None = None) -> dict[str, Any]:
    """Run `python bench/run.py <worker> ...` in its own process; its last line is JSON."""
    p = run_process([sys.executable, str(RUN), *args], timeout, env)
    out = json.loads(p.stdout.strip().splitlines()[-1])
    warnings = warning_lines(p.stderr)
    if warnings:
        out["warnings"] = warnings
    return out

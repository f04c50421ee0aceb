"""4. Stable-Baselines3's TD3 with td3lab's td3 hyperparameters, end to end: bench/sb3_td3.py
run by the interpreter of its own virtual environment bench/.venv-sb3 (created on first
use from the pinned bench/sb3-requirements.txt; never td3lab's)."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from common import HERE, pooled, rate_summary, run_process

SB3_VENV = HERE / ".venv-sb3"
SB3_REQUIREMENTS = HERE / "sb3-requirements.txt"  # every package of bench/.venv-sb3, pinned


def sb3_python(create: bool) -> Path | None:
    py = SB3_VENV / "bin" / "python"
    if py.exists():
        return py
    if not create:
        return None
    print("bench: creating bench/.venv-sb3 (stable-baselines3 for comparison only)", flush=True)
    subprocess.run([sys.executable, "-m", "venv", str(SB3_VENV)], check=True)
    subprocess.run(
        [
            str(py),
            "-m",
            "pip",
            "install",
            "--quiet",
            "--disable-pip-version-check",
            "-r",
            str(SB3_REQUIREMENTS),
        ],  # fmt: skip
        check=True,
    )
    return py


def sb3_end_to_end(a: argparse.Namespace, env: dict[str, str] | None = None) -> dict[str, Any]:
    py = sb3_python(create=not a.quick and not a.skip_sb3)
    if py is None or a.skip_sb3:
        return {"skipped": "no bench/.venv-sb3 (the full benchmark creates it)"}
    cmd = [
        str(py), str(HERE / "sb3_td3.py"), "--learning-starts", str(a.learning_starts),
        "--steps", str(a.sb3_steps), "--window", str(a.e2e_window), "--device", a.device,
    ]  # fmt: skip
    if a.threads:
        cmd += ["--threads", str(a.threads)]
    started = time.perf_counter()
    p = run_process(cmd, 600, env)
    r = json.loads(p.stdout.strip().splitlines()[-1])
    return {
        "steps_per_s": rate_summary(r["window_steps_per_s"]),
        "steps_per_s_overall": r["steps_per_s"],
        "learning_steps": a.sb3_steps,
        "process_s": time.perf_counter() - started,
        "threads": r["threads"],
        "versions": {"torch": r["torch"], "stable_baselines3": r["stable_baselines3"]},
        "ld_preload": (env or {}).get("LD_PRELOAD"),
    }


def sb3_with_jemalloc(
    a: argparse.Namespace, sb3: dict[str, Any], env: dict[str, str]
) -> dict[str, Any]:
    """With --sb3-jemalloc, Stable-Baselines3 once more with td3lab's jemalloc preloaded
    (`env`), for what the allocator alone is worth; otherwise why it did not run."""
    # Stable-Baselines3 as it installs (`sb3`) is the reference of the ratios; this run is
    # not part of every benchmark (docs/speed.md has what it measured).
    if "skipped" in sb3:
        return sb3
    if a.quick or not a.sb3_jemalloc:
        return {"skipped": "quick mode" if a.quick else "not asked for (--sb3-jemalloc)"}
    if not env.get("LD_PRELOAD"):
        return {"skipped": "no jemalloc library found"}
    out = pooled([sb3_end_to_end(a, env)])
    print(f"bench:   sb3 + jemalloc{'':21s}{out['steps_per_s']['median']:7.1f} steps/s")
    return out

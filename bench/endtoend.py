"""3. End to end: environment steps/s of `td3lab train` on BipedalWalker-v3 once learning
has started, in the default mode, the fastest mode and the fastest float32 mode (and the
fastest with a deviating train_freq), in rounds that alternate with Stable-Baselines3's
runs (sb3.py); and the ratios td3lab/sb3."""

from __future__ import annotations

import argparse
import csv
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from common import (
    compile_flag,
    default_mode,
    mode_name,
    pooled,
    rate_summary,
    run_process,
    warning_lines,
    windows,
)
from sb3 import sb3_end_to_end, sb3_with_jemalloc

Run = tuple[str, bool, int]  # (precision, compile, train_freq)


def train_command(
    precision: str, compiled: bool, a: argparse.Namespace, out: Path, train_freq: int
) -> list[str]:
    total = a.learning_starts + a.e2e_steps
    cmd = [
        sys.executable, "-m", "td3lab", "train", "--algo", "td3", "--env", "BipedalWalker-v3",
        "--seed", "0", "--total-steps", str(total), "--device", a.device, "--no-progress",
        "--out", str(out),
        "--set", f"learning_starts={a.learning_starts}",
        "--set", f"precision='{precision}'",
        "--set", f"compile={compile_flag(compiled)}",
        "--set", "eval_episodes=0",
        "--set", "checkpoint_every=0",
        "--set", f"log_every={a.e2e_window}",
        "--set", f"train_freq={train_freq}",
    ]  # fmt: skip
    if a.threads:
        cmd += ["--threads", str(a.threads)]
    return cmd


def td3lab_end_to_end(
    precision: str, compiled: bool, a: argparse.Namespace, out: Path, train_freq: int = 1
) -> dict[str, Any]:
    """`td3lab train` into the new run folder `out`, its steady rate read from train.csv."""
    started = time.perf_counter()
    p = run_process(train_command(precision, compiled, a, out, train_freq), 600)
    with open(out / "train.csv") as f:
        rows = list(csv.DictReader(f))
    # train.csv has a row every `log_every` updates: step and wall time. The first window
    # holds the compilation; the steady rate is measured from the first row on.
    marks = [(float(r["step"]), float(r["wall_time"])) for r in rows]
    steady = windows(marks)
    with open(out / "run.json") as f:
        run = json.load(f)
    return {
        "mode": mode_name(precision, compiled),
        "train_freq": train_freq,
        "steps_per_s": rate_summary(steady),
        "steps_per_s_overall": (marks[-1][0] - marks[0][0]) / (marks[-1][1] - marks[0][1]),
        "first_window_s": marks[0][1],
        "learning_steps": a.e2e_steps,
        "process_s": time.perf_counter() - started,
        "run_json_steps_per_s": run.get("steps_per_s"),
        "warnings": warning_lines(p.stderr),
    }


def end_to_end_schedule(paired: list[Any], once: list[Any], rounds: int) -> list[Any]:
    """The order of the end-to-end runs; None stands for a Stable-Baselines3 run.

    A shared VM's speed drifts over tens of seconds (docs/speed.md), so the td3lab runs that
    the ratios compare (`paired`) alternate with SB3's, in rounds of mirrored order (A SB3 B,
    then B SB3 A): a drift linear in time weighs on every figure alike. The runs in `once`
    (the deviating train_freq one) come after, once."""
    order = [*paired[: len(paired) // 2], None, *paired[len(paired) // 2 :]]
    schedule = [x for i in range(rounds) for x in (order if i % 2 == 0 else order[::-1])]
    return schedule + once


def end_to_end_runs(
    a: argparse.Namespace, fastest: tuple[str, bool], fastest_fp32: tuple[str, bool]
) -> dict[str, Run]:
    """The td3lab runs by name; train_freq > 1 deviates from one update per step. Quick mode
    takes the code path once per train_freq, eagerly in the default precision: the modes are
    the same path, and a compile would cost each of its short runs more than it trains."""
    k = a.train_freq
    if a.quick:
        precision = default_mode(a.device)[0]
        return {
            "default precision (quick)": (precision, False, 1),
            f"default precision, train_freq={k} (quick deviation)": (precision, False, k),
        }
    return {
        "default": (*default_mode(a.device), 1),
        "fastest": (*fastest, 1),
        "fastest fp32": (*fastest_fp32, 1),
        f"fastest, train_freq={k} (deviation)": (*fastest, k),
    }


def run_schedule(
    a: argparse.Namespace, schedule: list[Run | None], plain: dict[str, str]
) -> tuple[dict[Run, list[dict[str, Any]]], list[dict[str, Any]]]:
    """Every run of `schedule` in its order: td3lab's results by run, and SB3's rounds."""
    done: dict[Run, list[dict[str, Any]]] = {}
    sb3_rounds: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="td3lab-bench-") as tmp:
        for n, run in enumerate(schedule):
            if run is None:
                s = sb3_end_to_end(a, plain)
                sb3_rounds.append(s)
                if "skipped" not in s:
                    print(f"bench:   sb3{'':32s}{s['steps_per_s']['median']:7.1f} steps/s")
                continue
            e = td3lab_end_to_end(*run[:2], a, Path(tmp) / f"e2e-{n}", train_freq=run[2])
            done.setdefault(run, []).append(e)
            print(
                f"bench:   td3lab {mode_name(*run[:2]):13s} train_freq {run[2]:<3d}"
                f"{e['steps_per_s']['median']:12.1f} steps/s",
                flush=True,
            )
    return done, sb3_rounds


def measure_end_to_end(
    a: argparse.Namespace, runs: dict[str, Run], plain: dict[str, str], env: dict[str, str]
) -> dict[str, Any]:
    """td3lab's `runs` (with jemalloc, `env`) alternating with Stable-Baselines3's (as it
    installs, `plain`); {"td3lab": {name (mode): figure}, "sb3": ..., "sb3_jemalloc": ...}."""
    paired = list(dict.fromkeys(run for run in runs.values() if run[2] == 1))
    once = [run for run in dict.fromkeys(runs.values()) if run not in paired]
    done, sb3_rounds = run_schedule(a, end_to_end_schedule(paired, once, a.rounds), plain)
    figures = {run: {**pooled(done[run]), "alternated": run in paired} for run in done}
    e2e = {f"{name} ({mode_name(*run[:2])})": figures[run] for name, run in runs.items()}
    sb3 = pooled(sb3_rounds)
    return {"td3lab": e2e, "sb3": sb3, "sb3_jemalloc": sb3_with_jemalloc(a, sb3, env)}


def vs_sb3(end_to_end: dict[str, Any]) -> dict[str, Any]:
    """The ratios td3lab/sb3 (and /sb3 with jemalloc) of every run, and per round."""
    e2e, sb3 = end_to_end["td3lab"], end_to_end["sb3"]
    ratios: dict[str, Any] = {"td3lab_vs_sb3": {}, "td3lab_vs_sb3_jemalloc": {}}
    for key, ref in (
        ("td3lab_vs_sb3", sb3),
        ("td3lab_vs_sb3_jemalloc", end_to_end["sb3_jemalloc"]),
    ):
        ref_rate = ref.get("steps_per_s", {}).get("median")
        for name, e in e2e.items():
            if ref_rate:
                ratios[key][name] = e["steps_per_s"]["median"] / ref_rate
    # The same ratio within each round alone: how far one round's figure can be trusted.
    ratios["td3lab_vs_sb3_each_round"] = {
        name: [
            t["steps_per_s"]["median"] / s["steps_per_s"]["median"]
            for t, s in zip(e["rounds"], sb3["rounds"], strict=True)
        ]
        for name, e in e2e.items()
        if e["alternated"] and "rounds" in sb3
    }
    return ratios

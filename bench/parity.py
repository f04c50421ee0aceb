"""Does bfloat16 cost learning? TD3 on Pendulum-v1, five seeds, fp32 against bf16.

    python bench/parity.py            # about 15 minutes on 2 cores
    python bench/parity.py --quick    # a smoke run of the same code (2 seeds, 3,000 steps)

Each run is a real `td3lab train` (the td3 preset: 400-300 networks, batch 256) of 15,000
steps with 1,000 random ones, two runs at a time with one thread each. The final
evaluation (10 deterministic episodes at step 15,000) of every seed is compared.

bf16 passes when its mean final return is no more than one standard deviation (the larger
of the two precisions' spreads over seeds) below fp32's, and every bf16 seed learned
(final return above -400; a random policy scores about -1,200 to -1,500).

Writes bench/results/parity-<date>-<host>.json and .md.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
LEARNED = -400.0


def run_args(seed: int, precision: str, compile_: bool, steps: int, out: Path) -> list[str]:
    return [
        sys.executable,
        "-m",
        "td3lab",
        "train",
        "--algo",
        "td3",
        "--env",
        "Pendulum-v1",
        "--seed",
        str(seed),
        "--total-steps",
        str(steps),
        "--threads",
        "1",
        "--no-progress",
        "--out",
        str(out),
        "--set",
        "learning_starts=1000",
        "--set",
        "eval_every=5000",
        "--set",
        f"precision='{precision}'",
        "--set",
        f"compile={'true' if compile_ else 'false'}",
    ]


def final_return(out: Path) -> tuple[float, list[float]]:
    with open(out / "evals.csv") as f:
        rows = list(csv.DictReader(f))
    return float(rows[-1]["return_mean"]), [float(r["return_mean"]) for r in rows]


def summary(values: list[float]) -> dict[str, float]:
    return {
        "mean": statistics.fmean(values),
        "std": statistics.stdev(values) if len(values) > 1 else 0.0,
        "min": min(values),
        "max": max(values),
    }


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="2 seeds, 3,000 steps: a smoke run")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--steps", type=int, default=15_000)
    p.add_argument("--compile", default="true", choices=("true", "false"))
    p.add_argument("--jobs", type=int, default=2, help="runs at a time")
    p.add_argument("--out", type=Path, default=None, help="result file stem")
    return p


Running = list[tuple[subprocess.Popen, int, str, Path]]
Done = dict[tuple[int, str], tuple[float, list[float]]]


def run_all(
    seeds: int, steps: int, compile_: bool, jobs_at_once: int
) -> tuple[dict[str, list[float]], dict[str, list[list[float]]]]:
    """Every (seed, precision) run, `jobs_at_once` at a time: each precision's final
    returns and evaluation curves, in seed order."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    finals: dict[str, list[float]] = {"fp32": [], "bf16": []}
    curves: dict[str, list[list[float]]] = {"fp32": [], "bf16": []}
    with tempfile.TemporaryDirectory(prefix="td3lab-parity-") as tmp:
        jobs = [(s, prec) for s in range(seeds) for prec in ("fp32", "bf16")]
        running: Running = []
        done: Done = {}
        while jobs or running:
            while jobs and len(running) < jobs_at_once:
                seed, prec = jobs.pop(0)
                out = Path(tmp) / f"{prec}-s{seed}"
                cmd = run_args(seed, prec, compile_, steps, out)
                running.append(
                    (subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE), seed, prec, out)
                )
            time.sleep(1.0)
            reap(running, done)
        for (_seed, prec), (final, curve) in sorted(done.items()):
            finals[prec].append(final)
            curves[prec].append(curve)
    return finals, curves


def reap(running: Running, done: Done) -> None:
    """Move the finished runs from `running` to `done`; exit on the first that failed."""
    for item in list(running):
        proc, seed, prec, out = item
        if proc.poll() is None:
            continue
        running.remove(item)
        err = proc.stderr.read().decode() if proc.stderr else ""
        if proc.returncode != 0:
            print(err, file=sys.stderr)
            raise SystemExit(f"parity: {prec} seed {seed} failed")
        done[(seed, prec)] = final_return(out)
        print(f"parity: {prec} seed {seed}: final {done[(seed, prec)][0]:.1f}", flush=True)


def markdown(result: dict, verdict: str) -> list[str]:
    """The result as the .md file's lines (also printed)."""
    finals, tolerance = result["final_return"], result["tolerance"]
    md = [
        f"# bf16 parity, {result['date']} on {result['host']}",
        "",
        f"TD3 (td3 preset, 400-300, batch 256) on Pendulum-v1, {result['total_steps']} steps "
        f"(1,000 random), {result['seeds']} seeds, compile={str(result['compile']).lower()}; "
        "final evaluation return (10 deterministic episodes).",
        "",
        "| precision | mean | std | min | max | per seed |",
        "|---|---|---|---|---|---|",
    ]
    for prec in ("fp32", "bf16"):
        s = result[prec]
        per_seed = ", ".join(f"{v:.0f}" for v in finals[prec])
        md.append(
            f"| {prec} | {s['mean']:.1f} | {s['std']:.1f} | {s['min']:.1f} | {s['max']:.1f} "
            f"| {per_seed} |"
        )
    md += [
        "",
        f"Difference of means (bf16 − fp32): {result['difference_of_means']:.1f}; "
        f"tolerance (larger std): {tolerance:.1f}. Criterion: {result['criterion']}. "
        f"**{verdict}**.",
        "",
    ]
    return md


def main() -> int:
    a = parser().parse_args()
    seeds, steps = (2, 3_000) if a.quick else (a.seeds, a.steps)
    compile_ = a.compile == "true"
    started = time.perf_counter()
    finals, curves = run_all(seeds, steps, compile_, a.jobs)
    fp32, bf16 = summary(finals["fp32"]), summary(finals["bf16"])
    tolerance = max(fp32["std"], bf16["std"])
    passed = bf16["mean"] >= fp32["mean"] - tolerance and min(finals["bf16"]) > LEARNED
    verdict = "PASSED" if passed else "FAILED"
    if a.quick:  # 3,000 steps learn nothing yet: a smoke run of the code, not a verdict
        passed, verdict = None, "not judged (quick)"
    result = {
        "what": "TD3 (td3 preset) on Pendulum-v1: final evaluation return, fp32 vs bf16",
        "date": date.today().isoformat(),
        "host": platform.node(),
        "quick": a.quick,
        "seeds": seeds,
        "total_steps": steps,
        "learning_starts": 1000,
        "compile": compile_,
        "threads_per_run": 1,
        "final_return": finals,
        "eval_curves": curves,
        "fp32": fp32,
        "bf16": bf16,
        "difference_of_means": bf16["mean"] - fp32["mean"],
        "tolerance": tolerance,
        "criterion": "mean(bf16) >= mean(fp32) - max(std) and every bf16 seed > -400",
        "passed": passed,
        "wall_s": time.perf_counter() - started,
    }
    RESULTS.mkdir(exist_ok=True)
    stem = (
        a.out or RESULTS / f"parity-{result['date']}-{result['host']}{'-quick' if a.quick else ''}"
    )
    Path(f"{stem}.json").write_text(json.dumps(result, indent=2) + "\n")
    md = markdown(result, verdict)
    Path(f"{stem}.md").write_text("\n".join(md))
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

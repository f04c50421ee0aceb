"""Paired A/B of `td3lab train` end to end between two source trees, alternating rounds:

    python bench/ab_train.py --before /path/to/old/src --after src --rounds 7
    python bench/ab_train.py ... --set precision=bf16 --set train_freq=16   # another mode

td3 on BipedalWalker-v3, fp32 + compile (unless --set says otherwise), 2 threads, 4,000 steps
after 3,000 random ones, no evaluation or checkpoint; each round's steady steps/s is the
median of train.csv's windows (the first window, which holds the compilation, left out).
Stop other trainings first."""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
import tempfile

ARGS = [
    "train", "--algo", "td3", "--env", "BipedalWalker-v3", "--seed", "0", "--total-steps",
    "7000", "--no-progress", "--threads", "2", "--set", "learning_starts=3000", "--set",
    "precision='fp32'", "--set", "compile=true", "--set", "eval_episodes=0", "--set",
    "checkpoint_every=0", "--set", "log_every=250",
]  # fmt: skip


def steady_rate(src: str, sets: list[str]) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, PYTHONPATH=os.path.abspath(src))
        extra = [x for kv in sets for x in ("--set", kv)]  # later --set values win
        cmd = [sys.executable, "-m", "td3lab", *ARGS, *extra, "--out", f"{tmp}/run"]
        subprocess.run(cmd, env=env, check=True, capture_output=True)
        with open(f"{tmp}/run/train.csv") as f:
            marks = [(float(r["step"]), float(r["wall_time"])) for r in csv.DictReader(f)]
    windows = zip(marks[1:], marks[2:], strict=False)  # consecutive rows
    return statistics.median((b[0] - a[0]) / (b[1] - a[1]) for a, b in windows)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--before", required=True, help="the old tree's src folder")
    p.add_argument("--after", required=True, help="the new tree's src folder")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--set", action="append", default=[], help="KEY=VALUE for both trees")
    a = p.parse_args()
    rates: dict[str, list[float]] = {"before": [], "after": []}
    for r in range(a.rounds):
        for name in ("before", "after") if r % 2 == 0 else ("after", "before"):
            rates[name].append(steady_rate(getattr(a, name), a.set))
            print(name, round(rates[name][-1], 1), flush=True)
    ratios = [y / x for x, y in zip(rates["before"], rates["after"], strict=True)]
    print(json.dumps({**{k: [round(v, 1) for v in vs] for k, vs in rates.items()},
                      "median_ratio": round(statistics.median(ratios), 3)}))  # fmt: skip


if __name__ == "__main__":
    main()

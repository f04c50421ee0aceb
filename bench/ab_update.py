"""Paired A/B of the update alone between two checkouts, alternating rounds:

    python bench/ab_update.py --before /path/to/old/checkout --after . --rounds 3

Each round runs every preset and mode once in each checkout (its own `bench/run.py
worker-update`, its own `src` on the path), the order mirrored every other round, so that
the machine's drift over the hour falls on both alike. Per preset and mode: each round's
ratio after/before and their median. Stop other trainings first."""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

from common import ab_arguments, all_modes, compile_flag, mode_name  # noqa: E402


def update_rate(
    checkout: Path, preset: str, precision: str, compiled: bool, seconds: float
) -> float:
    cmd = [
        sys.executable, str(checkout / "bench" / "run.py"), "worker-update", "--preset", preset,
        "--precision", precision, "--compile", compile_flag(compiled), "--seconds", str(seconds),
        "--window", "50",
    ]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(checkout / "src"))
    p = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True, timeout=600)
    return json.loads(p.stdout.strip().splitlines()[-1])["updates_per_s"]["median"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ab_arguments(p)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--seconds", type=float, default=2.0, help="measurement per process")
    a = p.parse_args()
    cases = [(pr, m) for pr in a.presets for m in all_modes()]
    rates: dict[str, dict[str, list[float]]] = {}
    for r in range(a.rounds):
        for preset, (precision, compiled) in cases if r % 2 == 0 else cases[::-1]:
            key = f"{preset} {mode_name(precision, compiled)}"
            per = rates.setdefault(key, {"before": [], "after": []})
            for name in ("before", "after") if r % 2 == 0 else ("after", "before"):
                tree = getattr(a, name)
                per[name].append(update_rate(tree, preset, precision, compiled, a.seconds))
            print(key, {k: round(v[-1], 1) for k, v in per.items()}, flush=True)
    out = {}
    for key, per in rates.items():
        ratios = [y / x for x, y in zip(per["before"], per["after"], strict=True)]
        out[key] = {
            **{k: [round(v, 1) for v in vs] for k, vs in per.items()},
            "ratios": [round(x, 3) for x in ratios],
            "median_ratio": round(statistics.median(ratios), 3),
        }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()

"""Golden outputs: the rows of short fixed-seed runs, kept to show that a change of the
code's shape changed no result (tests/test_golden.py checks the fp32-eager ones).

    python tests/golden/runs.py record --mode fp32-eager   # write tests/golden/MACHINE/fp32-eager/
    python tests/golden/runs.py check --mode default       # train again, compare

Runs go through the `td3lab train` command, so that they mean the same before and after
the modules move. Wall-clock columns are dropped: they are the only ones that may differ.
Rows are kept per machine kind (`machine()`: the CPU, its family and model, its vector
instructions, the torch version): float32 products round differently on AVX2, AVX-512 and
AMX, and even on two models with the same instructions, so another kind of CPU trains a
slightly different run, and the test skips where nothing was recorded.
One PyTorch thread: batch norm's reductions round differently when split over two, and a
second thread would wait on the test worker beside it (`make test` runs one per core).
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
LOGS = ("episodes", "evals", "train")
WALL_CLOCK = {"wall_time", "updates_per_s"}
MODES = {
    "fp32-eager": ["--set", "precision=fp32", "--set", "compile=false"],
    "default": [],
}
PENDULUM = [
    "--env", "Pendulum-v1", "--total-steps", "1000", "--set", "learning_starts=400",
    "--set", "eval_every=500", "--set", "eval_episodes=2", "--set", "log_every=100",
    "--set", "checkpoint_every=700",
]  # fmt: skip
BIPEDAL = [
    "--env", "BipedalWalker-v3", "--total-steps", "3000", "--set", "learning_starts=1000",
    "--set", "eval_every=1500", "--set", "eval_episodes=1", "--set", "log_every=250",
    "--set", "checkpoint_every=2000",
]  # fmt: skip
COMMON = ["--seed", "3", "--set", "batch_size=128", "--set", "buffer_size=5000"]
RUNS = {
    **{
        f"pendulum-{algo}": ["--algo", algo, *PENDULUM]
        for algo in ("ddpg", "td3-1c", "td3", "td3-3c", "td3-new-layers")
    },
    "bipedal-td3": ["--algo", "td3", *BIPEDAL],
    "bipedal-td3-new-layers": ["--algo", "td3-new-layers", *BIPEDAL],
}


def machine(model: bool = True) -> str:
    """`amd-epyc-f25-m17-avx512f-torch2.13.0`: the kind of machine whose rows these are.
    Two models of one vendor's CPU with the same vector instructions can still round
    differently (their libraries pick other kernels), so the kind names the CPU family and
    model; `model=False` gives the older names without them, under which rows recorded
    before are kept."""
    import torch

    name, flags, ids = "cpu", set(), {}
    with open("/proc/cpuinfo") as f:
        for line in f:
            key, _, value = line.partition(":")
            key = key.strip()
            if key == "model name" and name == "cpu":
                name = value.strip()
            elif key in ("cpu family", "model") and key not in ids:
                ids[key] = value.strip()
            elif key == "flags":
                flags = set(value.split())
    isa = next((x for x in ("amx_bf16", "avx512f", "avx2") if x in flags), "baseline")
    family = f"f{ids.get('cpu family', '')} m{ids.get('model', '')}" if model else ""
    slug = "".join(c if c.isalnum() else "-" for c in f"{name} {family} {isa}".lower())
    return f"{'-'.join(filter(None, slug.split('-')))}-torch{torch.__version__.split('+')[0]}"


def recorded(mode: str, name: str) -> Path:
    """Where this machine's rows are: under its kind, else under its kind's older name."""
    specific = HERE / machine() / mode / name
    legacy = HERE / machine(model=False) / mode / name
    return specific if specific.is_dir() or not legacy.is_dir() else legacy


def train(name: str, mode: str, out: Path) -> None:
    argv = [
        sys.executable, "-m", "td3lab", "train", *RUNS[name], *COMMON, *MODES[mode],
        "--threads", "1", "--no-progress", "--out", str(out),
    ]  # fmt: skip
    done = subprocess.run(argv, capture_output=True, text=True, timeout=900)
    if done.returncode != 0:
        raise RuntimeError(f"{name} ({mode}) failed: {done.stderr.strip()[-2000:]}")


def rows(folder: Path, log: str) -> list[dict[str, str]]:
    with open(folder / f"{log}.csv", newline="") as f:
        return [{k: v for k, v in r.items() if k not in WALL_CLOCK} for r in csv.DictReader(f)]


def differences(expected: Path, got: Path) -> list[str]:
    """What differs between two run folders' rows, one line each (empty: identical)."""
    found = []
    for log in LOGS:
        want, have = rows(expected, log), rows(got, log)
        if len(want) != len(have):
            found.append(f"{log}.csv: {len(have)} rows, expected {len(want)}")
        for i, (w, h) in enumerate(zip(want, have, strict=False)):
            # A column added since the rows were recorded is not compared.
            keys = [k for k in w if w.get(k) != h.get(k)]
            if keys:
                found.append(f"{log}.csv row {i + 1}: {keys[0]} {h.get(keys[0])} != {w[keys[0]]}")
                break
    return found


def record(name: str, mode: str) -> None:
    """Train `name` and keep its rows (wall-clock columns dropped) under HERE/mode/name."""
    with tempfile.TemporaryDirectory() as tmp:
        train(name, mode, Path(tmp) / "run")
        target = HERE / machine() / mode / name  # never under an older name
        target.mkdir(parents=True, exist_ok=True)
        for log in LOGS:
            kept = rows(Path(tmp) / "run", log)
            with open(target / f"{log}.csv", "w", newline="") as f:
                with open(Path(tmp) / "run" / f"{log}.csv", newline="") as src:
                    header = [k for k in next(csv.reader(src)) if k not in WALL_CLOCK]
                writer = csv.DictWriter(f, header, lineterminator="\n")
                writer.writeheader()
                writer.writerows(kept)


def check(name: str, mode: str) -> list[str]:
    with tempfile.TemporaryDirectory() as tmp:
        train(name, mode, Path(tmp) / "run")
        return differences(recorded(mode, name), Path(tmp) / "run")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("action", choices=("record", "check"))
    parser.add_argument("--mode", choices=tuple(MODES), required=True)
    parser.add_argument("--runs", default=",".join(RUNS), help="comma-separated run names")
    args = parser.parse_args()
    failed = 0
    for name in args.runs.split(","):
        if args.action == "record":
            record(name, args.mode)
            print(f"{name} ({args.mode}): recorded", flush=True)
        else:
            diffs = check(name, args.mode)
            failed += bool(diffs)
            print(f"{name} ({args.mode}): {'; '.join(diffs) or 'identical'}", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

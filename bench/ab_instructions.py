"""Paired A/B of the update's work between two checkouts, in instructions rather than time:

    python bench/ab_instructions.py --before /path/to/old/checkout --after . --updates 500
    python bench/ab_instructions.py ... --end-to-end --set train_freq=16   # td3lab train

On a VM whose speed moves by ±30% from one minute to the next, a 3% change of the update's
rate cannot be timed in a few rounds. The instructions it retires barely move: `perf stat`
counts them (user space, every thread) over `--updates` updates after the compilation and
a warm-up, one PyTorch thread (no spin-waiting), each preset and mode in each checkout's own
process with its own `src`. `--end-to-end`: whole `td3lab train` processes (td3 on
BipedalWalker-v3, bf16 + compile unless --set says otherwise, one thread) of 3,000 random
steps then 1,000 or 3,000 learning steps; their difference over 2,000 is one learning step's
instructions, the update's and the loop's, the compilation cancelled. Needs Linux `perf`
with user-space counters. Stop other trainings first (they do not change the counts, but
they make it slow)."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

from common import ACT_DIM, OBS_DIM, ab_arguments, all_modes, mode_name  # noqa: E402


def count(checkout: Path, preset: str, precision: str, compiled: bool, updates: int) -> int:
    """Instructions (user space) of `updates` updates in `checkout`'s td3lab."""
    with tempfile.TemporaryDirectory() as tmp:
        ctl, ack = f"{tmp}/ctl", f"{tmp}/ack"
        os.mkfifo(ctl)
        os.mkfifo(ack)
        worker = [__file__, "--worker", preset, precision, str(compiled), str(updates), ctl, ack]
        control = ["-D", "-1", "--control", f"fifo:{ctl},{ack}"]  # counted between the fifo's words
        return perf_instructions(checkout, worker, control, {"OMP_NUM_THREADS": "1"})


def perf_instructions(
    checkout: Path, args: list[str], perf_args: list[str], env: dict[str, str]
) -> int:
    """`perf stat`'s user-space instructions of `python ARGS` with `checkout`'s src."""
    with tempfile.TemporaryDirectory() as tmp:
        cmd = ["perf", "stat", "-x,", "-e", "instructions:u", *perf_args, "-o", f"{tmp}/stat",
               sys.executable, *args]  # fmt: skip
        env = dict(os.environ, PYTHONPATH=str(checkout / "src"), **env)
        subprocess.run(cmd, env=env, check=True, capture_output=True, timeout=900)
        line = next(x for x in Path(f"{tmp}/stat").read_text().splitlines() if "instructions" in x)
        return int(line.split(",")[0])


E2E = [
    "train", "--algo", "td3", "--env", "BipedalWalker-v3", "--seed", "0", "--no-progress",
    "--threads", "1", "--set", "learning_starts=3000", "--set", "precision='bf16'", "--set",
    "compile=true", "--set", "eval_episodes=0", "--set", "checkpoint_every=0",
]  # fmt: skip


def count_train(checkout: Path, steps: int, sets: list[str]) -> int:
    """Instructions (user space, the process and its children) of one `td3lab train`."""
    with tempfile.TemporaryDirectory() as tmp:
        extra = [x for kv in sets for x in ("--set", kv)]
        train = ["-m", "td3lab", *E2E, "--total-steps", str(steps), *extra, "--out", f"{tmp}/run"]
        return perf_instructions(checkout, train, [], {})


def end_to_end(a: argparse.Namespace) -> dict[str, float]:
    per = {}
    for name in ("before", "after"):
        tree = getattr(a, name)
        per[name] = (count_train(tree, 6000, a.set) - count_train(tree, 4000, a.set)) / 2000
        print(name, round(per[name]), flush=True)
    return {**{k: round(v) for k, v in per.items()}, "ratio": per["after"] / per["before"]}


def worker(preset: str, precision: str, compiled: str, updates: str, ctl: str, ack: str) -> None:
    import torch
    from modes import ready_batches

    from td3lab.algo import fast
    from td3lab.algo.agent import TD3Agent
    from td3lab.config import resolve

    device = torch.device("cpu")
    fast.prepare_process(device)
    sets = [f"precision='{precision}'", f"compile={compiled.lower()}"]
    cfg = resolve(algo=preset, sets=sets)
    torch.manual_seed(0)
    agent = TD3Agent(cfg, OBS_DIM, ACT_DIM, device)
    batches = ready_batches(device)
    for i in range(50):  # the compilation of both stages, then a warm-up
        agent.update(batches[i % 32])

    def say(word: str) -> None:
        with open(ctl, "w") as c:
            c.write(word + "\n")
        with open(ack) as a:
            a.readline()

    say("enable")
    for i in range(int(updates)):
        agent.update(batches[i % 32])
    say("disable")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ab_arguments(p)
    p.add_argument("--updates", type=int, default=500)
    p.add_argument("--end-to-end", action="store_true", help="whole td3lab train runs")
    p.add_argument("--set", action="append", default=[], help="KEY=VALUE, --end-to-end")
    a = p.parse_args()
    if a.end_to_end:
        print(json.dumps({"end_to_end": end_to_end(a), "sets": a.set}))
        return
    out = {}
    for preset in a.presets:
        for precision, compiled in all_modes():
            per = {
                name: count(getattr(a, name), preset, precision, compiled, a.updates) / a.updates
                for name in ("before", "after")
            }
            key = f"{preset} {mode_name(precision, compiled)}"
            out[key] = {
                **{k: round(v) for k, v in per.items()},
                "ratio": per["after"] / per["before"],
            }
            print(key, out[key], flush=True)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        worker(*sys.argv[2:8])
    else:
        main()

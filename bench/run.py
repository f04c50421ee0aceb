"""td3lab's speed benchmark: one command, one JSON file and one markdown table.

    python bench/run.py              # the full benchmark (docs/speed.md: how long it takes)
    python bench/run.py --quick      # every code path, briefly (the test suite's)

What it measures, in this order (docs/speed.md explains each number), a module each:

1. matmul GFLOP/s at exactly the networks' shapes, float32 and bfloat16, and the update
   rate they bound: the time of one update's matrix products alone, at those rates
   (bound.py);
2. updates/s of td3lab's update alone (`TD3Agent.update` on ready batches), for the ddpg,
   td3, td3-3c, td3-new-layers and td7 presets in every precision/compile mode, with the
   compile time apart from the steady-state rate (modes.py; td7's batches are uniform: its
   LAP sampling is the buffer's, measured in docs/td7.md);
3. end-to-end environment steps/s of `td3lab train` on BipedalWalker-v3 once learning has
   started, in the default mode, the fastest mode and the fastest float32 mode
   (endtoend.py);
4. the same figure for Stable-Baselines3's TD3 with the same hyperparameters, run in its
   own virtual environment bench/.venv-sb3 (created on first use; never td3lab's), in
   rounds that alternate with 3 (td3lab, SB3, td3lab, then the mirror image) (sb3.py);
5. the resident memory of a process holding a full 1,000,000-transition BipedalWalker
   buffer while it trains, evaluates and writes a checkpoint (memory.py);
6. ms per batch sampled from that buffer, uniform and with LAP's priorities (sampling.py);

and prints the ratios td3lab/sb3 and td3lab/bound (report.py). Every measurement runs in
its own process (`run.py worker-...`). Rates are the median over windows of about a second
(the best window is kept too), so that a neighbour's burst on a shared machine moves one
window, not the result. common.py holds what the parts share, host.py the machine.

Results: bench/results/<date>-<host>.json and .md (--out DIR to put them elsewhere).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import date
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

from bound import worker_matmul  # noqa: E402
from common import BATCH, RESULTS, child, default_mode, mode_name, pooled  # noqa: E402
from endtoend import end_to_end_runs, end_to_end_schedule, measure_end_to_end  # noqa: E402
from host import Neighbours, machine  # noqa: E402
from memory import measure_memory, worker_rss  # noqa: E402
from modes import fastest_modes, measure_updates, measured_modes, worker_update  # noqa: E402
from report import ratios, write_results  # noqa: E402
from sampling import worker_sampling  # noqa: E402

from td3lab.train import allocator  # noqa: E402

__all__ = ["end_to_end_schedule", "main", "pooled", "worker_main"]  # tests/test_bench.py


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description="td3lab's speed benchmark (see docs/speed.md)")
    p.add_argument(
        "--quick",
        action="store_true",
        help="every code path briefly: td3 in every mode, td7 in fp32 eager",
    )
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--skip-sb3", action="store_true", help="do not run stable-baselines3")
    p.add_argument(
        "--sb3-jemalloc",
        action="store_true",
        help="run stable-baselines3 once more with jemalloc preloaded (+40 s)",
    )
    p.add_argument(
        "--train-freq", type=int, default=16, help="train_freq of the deviating end-to-end run"
    )
    p.add_argument("--out", type=Path, default=RESULTS, help="folder for the results")
    a = p.parse_args()
    quick = a.quick
    # Quick mode (the test suite's) takes each code path with as little work as still gives
    # a rate: a window or two per measurement, so its rates say nothing about speed.
    a.seconds = 0.25 if quick else 3.0  # steady-state measurement per preset and mode
    a.window = 10 if quick else 100  # updates per window
    a.learning_starts = 300 if quick else 10_000
    a.e2e_steps = 200 if quick else 4_000
    a.sb3_steps = 300 if quick else 2_500
    a.e2e_window = 50 if quick else 250
    a.rounds = 1 if quick else 2  # alternating td3lab and SB3 end-to-end runs
    a.worker_flags = ["--device", a.device] + (["--quick"] if quick else [])
    return a


def environments(a: argparse.Namespace) -> tuple[dict[str, str], dict[str, str]]:
    """The environment of Stable-Baselines3's runs (no LD_PRELOAD) and of td3lab's: with
    jemalloc, as the `td3lab` command runs (allocator.py)."""
    plain = dict(os.environ)
    plain.pop("LD_PRELOAD", None)
    if a.threads:
        plain["OMP_NUM_THREADS"] = str(a.threads)
    return plain, allocator.preload_env(plain)


def header(a: argparse.Namespace) -> dict[str, Any]:
    return {
        "date": date.today().isoformat(),
        "quick": a.quick,
        "device": a.device,
        "machine": machine(),
        "command": "python bench/run.py" + (" --quick" if a.quick else ""),
        "settings": {
            "batch_size": BATCH,
            "update_seconds_per_mode": a.seconds,
            "update_window": a.window,
            "learning_starts": a.learning_starts,
            "td3lab_learning_steps": a.e2e_steps,
            "sb3_learning_steps": a.sb3_steps,
            "end_to_end_window_steps": a.e2e_window,
            "end_to_end_rounds": a.rounds,
            "end_to_end": "eval_episodes=0, checkpoint_every=0 (only the final one)"
            + ("; quick: eager, in the default precision" if a.quick else ""),
            "jemalloc": allocator.find_jemalloc(),
        },
    }


@contextmanager
def phase(neighbours: dict[str, float], name: str, title: str) -> Iterator[None]:
    """Announce a phase by its `title`; `neighbours[name]`: the cores other processes kept
    busy during it."""
    print(f"bench: {title}", flush=True)
    probe = Neighbours()
    yield
    neighbours[name] = probe.cores()


def main() -> int:
    a = parse_args()
    started = time.perf_counter()
    plain, env = environments(a)
    result = header(a)
    modes = measured_modes(a, result)
    result["default_mode"] = mode_name(*default_mode(a.device))
    neighbours: dict[str, float] = {}
    with phase(neighbours, "matmul", "matmul rates at the networks' shapes"):
        result["matmul"] = child(["worker-matmul", *a.worker_flags], 300, env)
    with phase(neighbours, "update", "update alone"):
        result["update"] = measure_updates(a, modes, env)
    fastest, fastest_fp32 = fastest_modes(modes, result["update"]["td3"])
    runs = end_to_end_runs(a, fastest, fastest_fp32)
    with phase(neighbours, "end_to_end", "end to end"):
        result["end_to_end"] = measure_end_to_end(a, runs, plain, env)
    result["memory"] = measure_memory(a, fastest, env)
    with phase(neighbours, "sampling", "replay sampling"):
        result["sampling"] = child(["worker-sampling", *a.worker_flags, *timing(a)], 300, env)
    result["ratios"] = ratios(result)
    result["machine"]["loadavg_end"] = os.getloadavg()
    result["neighbour_cores"] = neighbours
    result["wall_s"] = time.perf_counter() - started
    write_results(result, a.out)
    return 0


def timing(a: argparse.Namespace) -> list[str]:
    return ["--seconds", str(a.seconds), "--window", str(a.window)]


def worker_main(argv: list[str]) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("worker")
    p.add_argument("--device", default="cpu")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--preset")
    p.add_argument("--precision")
    p.add_argument("--compile")
    p.add_argument("--seconds", type=float, default=4.0)
    p.add_argument("--window", type=int, default=100)
    a = p.parse_args(argv)
    fn = {
        "worker-matmul": worker_matmul,
        "worker-update": worker_update,
        "worker-rss": worker_rss,
        "worker-sampling": worker_sampling,
    }
    print(json.dumps(fn[a.worker](a)))
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1].startswith("worker-"):
        raise SystemExit(worker_main(sys.argv[1:]))
    raise SystemExit(main())

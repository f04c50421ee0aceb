"""Is td3lab's hand-written Adam worth keeping? `td3lab train` end to end, compiled, with
the Adam that `algo.fast` writes into the update's graph against `torch.optim.Adam`'s own
step compiled into the same graph (docs/speed.md, "Adam in the graph").

    python bench/adam.py            # BipedalWalker-v3, td3, 3,000 steps after learning starts

Each variant runs in its own process, alternating, three rounds; the figure is the steps/s
of the training phase (after the first update has compiled), from run.json and the CSVs.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

VARIANTS = ("hand-written", "torch.optim")


def torch_adam_in_the_graph() -> None:
    """Make the compiled stages step torch.optim.Adam itself: gradients from autograd.grad
    set as `.grad`, then `optimizer.step()`, all traced into the stage's graph."""
    import torch

    from td3lab.algo import fast

    def state(optimizer: torch.optim.Adam) -> torch.optim.Adam:
        return optimizer

    def minimize(optimizer: torch.optim.Adam) -> Any:
        params = optimizer.param_groups[0]["params"]

        def step(loss: torch.Tensor) -> None:
            grads = torch.autograd.grad(loss, params)
            for p, g in zip(params, grads, strict=True):
                p.grad = g
            optimizer.step()

        return step

    fast.adam_state = state
    fast.adam_minimize = minimize


def worker(variant: str, steps: int, out: Path) -> dict[str, Any]:
    import torch

    from td3lab.config import resolve
    from td3lab.train.loop import Trainer

    if variant == "torch.optim":
        torch_adam_in_the_graph()
    torch.set_num_threads(2)
    learning_starts = 1000
    cfg = resolve(
        algo="td3",
        env_id="BipedalWalker-v3",
        total_steps=learning_starts + steps,
        sets=[f"learning_starts={learning_starts}", "eval_episodes=0", "checkpoint_every=0",
              f"log_every={steps // 10}"],
    )  # fmt: skip
    t = Trainer(cfg, out, progress=False)
    t.run()
    with open(out / "train.csv") as f:
        rows = [line.split(",") for line in f.read().splitlines()[1:]]
    # train rows: step, updates, ..., updates_per_s, wall_time; rate between rows 2 and last
    s0, w0 = int(rows[1][0]), float(rows[1][-1])
    s1, w1 = int(rows[-1][0]), float(rows[-1][-1])
    return {
        "variant": variant,
        "steps_per_s": (s1 - s0) / (w1 - w0),
        "compiled": t.agent.compiled,
        "compile_s": t.agent.compile_seconds,
        "final_critic_loss": float(rows[-1][2]),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worker", choices=VARIANTS)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(worker(args.worker, args.steps, args.out)))
        return 0
    results: dict[str, list[dict[str, Any]]] = {v: [] for v in VARIANTS}
    for r in range(args.rounds):
        order = VARIANTS if r % 2 == 0 else VARIANTS[::-1]
        for variant in order:
            with tempfile.TemporaryDirectory() as tmp:
                cmd = [sys.executable, __file__, "--worker", variant, "--steps", str(args.steps),
                       "--out", str(Path(tmp) / "run")]  # fmt: skip
                start = time.perf_counter()
                p = subprocess.run(cmd, capture_output=True, text=True, timeout=1200)
                if p.returncode != 0:
                    print(f"{variant}: failed\n{p.stderr[-3000:]}", flush=True)
                    return 1
                result = json.loads(p.stdout.strip().splitlines()[-1])
                result["process_s"] = time.perf_counter() - start
                results[variant].append(result)
                print(json.dumps(result), flush=True)
    medians = {v: statistics.median(r["steps_per_s"] for r in rs) for v, rs in results.items()}
    ratio = medians["hand-written"] / medians["torch.optim"]
    print(f"median steps/s: {medians}; hand-written / torch.optim = {ratio:.3f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""1. The matrix-product bound: matmul GFLOP/s at exactly the networks' shapes, float32 and
bfloat16, and the update rate they bound (the time of one update's matrix products alone,
at those rates). `worker_matmul` runs in its own process (`run.py worker-matmul`)."""

from __future__ import annotations

import argparse
import time
from typing import Any

from common import ACT_DIM, BATCH, OBS_DIM, PRESETS

# The big products alone, for reference: what the hardware does at its best here.
REFERENCE = {"2x256x400x300": (256, 400, 300), "2x256x512x512": (256, 512, 512)}


def update_matmuls(cfg: Any, obs_dim: int, act_dim: int) -> list[dict[str, Any]]:
    """Every matrix product of one update (critic stage every update, actor stage every
    `policy_delay`), as (members, rows, inner, cols, count per update, layer kind)."""
    n, h, d = cfg.n_critics, cfg.network.hidden, cfg.policy_delay
    actor = [obs_dim, *h, act_dim]
    critic = [obs_dim + act_dim, *h, 1]
    calls: list[dict[str, Any]] = []

    def add(m: int, rows: int, inner: int, cols: int, per: float, output: bool) -> None:
        calls.append({"m": m, "shape": (rows, inner, cols), "per_update": per, "output": output})

    def forward(sizes: list[int], m: int, per: float) -> None:
        for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
            add(m, BATCH, a, b, per, i == len(sizes) - 2)

    def backward(sizes: list[int], m: int, per: float, weights: bool, first_input: bool) -> None:
        for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
            out = i == len(sizes) - 2
            if weights:  # dW = xᵀ g: [a, B] x [B, b]
                add(m, a, BATCH, b, per, out)
            if i > 0 or first_input:  # dx = g Wᵀ: [B, b] x [b, a]
                add(m, BATCH, b, a, per, out)

    forward(actor, 1, 1.0)  # target actor
    forward(critic, n, 1.0)  # target critics
    forward(critic, n, 1.0)  # critics
    backward(critic, n, 1.0, weights=True, first_input=False)
    forward(actor, 1, 1.0 / d)  # actor
    forward(critic, 1, 1.0 / d)  # Q_1 of the actor's action
    backward(critic, 1, 1.0 / d, weights=False, first_input=True)  # through Q_1 to the action
    backward(actor, 1, 1.0 / d, weights=True, first_input=False)
    return calls


class MatmulTimer:
    """Seconds per batched product `[m, rows, inner] x [m, inner, cols]`, each shape and
    dtype timed once (the best of five rounds of `seconds / 5`)."""

    def __init__(self, device: Any, seconds: float) -> None:
        self.device, self.seconds = device, seconds
        self.cache: dict[tuple, float] = {}

    def sync(self) -> None:
        import torch

        if self.device.type == "cuda":
            torch.cuda.synchronize()

    def __call__(self, m: int, shape: tuple[int, int, int], dtype: Any) -> float:
        key = (m, shape, dtype)
        if key not in self.cache:
            self.cache[key] = self.time(m, shape, dtype)
        return self.cache[key]

    def time(self, m: int, shape: tuple[int, int, int], dtype: Any) -> float:
        import torch

        rows, inner, cols = shape
        x = torch.randn(m, rows, inner, device=self.device).to(dtype)
        w = torch.randn(m, inner, cols, device=self.device).to(dtype)
        for _ in range(5):
            torch.bmm(x, w)
        best = float("inf")
        for _ in range(5):  # best of five rounds: the machine's rate, not a neighbour's
            self.sync()
            n, start = 0, time.perf_counter()
            while time.perf_counter() - start < self.seconds / 5:
                torch.bmm(x, w)
                n += 1
            self.sync()
            best = min(best, (time.perf_counter() - start) / n)
        return best


def preset_bound(preset: str, timed: MatmulTimer) -> dict[str, Any]:
    """One preset's FLOPs per update, and per precision the GFLOP/s and updates/s its
    matrix products alone allow."""
    import torch

    from td3lab.config import resolve

    calls = update_matmuls(resolve(algo=preset), OBS_DIM, ACT_DIM)
    flops = sum(2 * c["m"] * c["shape"][0] * c["shape"][1] * c["shape"][2] * c["per_update"]
                for c in calls)  # fmt: skip
    per_precision = {}
    for precision in ("fp32", "bf16"):
        # As td3lab computes it: bf16 for the hidden layers, float32 for output layers.
        seconds_per_update = 0.0
        for c in calls:
            dtype = torch.bfloat16 if precision == "bf16" and not c["output"] else torch.float32
            seconds_per_update += timed(c["m"], c["shape"], dtype) * c["per_update"]
        per_precision[precision] = {
            "gflop_per_s": flops / seconds_per_update / 1e9,
            "bound_updates_per_s": 1.0 / seconds_per_update,
        }
    return {"gflop_per_update": flops / 1e9, **per_precision}


def worker_matmul(a: argparse.Namespace) -> dict[str, Any]:
    import torch

    timed = MatmulTimer(torch.device(a.device), 0.05 if a.quick else 0.25)
    out: dict[str, Any] = {preset: preset_bound(preset, timed) for preset in PRESETS}
    out["reference"] = {}
    for name, shape in REFERENCE.items():
        flops = 2 * 2 * shape[0] * shape[1] * shape[2]
        out["reference"][name] = {
            "float32": flops / timed(2, shape, torch.float32) / 1e9,
            "bfloat16": flops / timed(2, shape, torch.bfloat16) / 1e9,
        }
    out["threads"] = torch.get_num_threads()
    return out


def update_vs_bound(update: dict[str, Any], matmul: dict[str, Any]) -> dict[str, Any]:
    """td3lab's update rate against its precision's matmul bound, per preset and mode."""
    out: dict[str, Any] = {}
    for preset, per_mode in update.items():
        for mode, u in per_mode.items():
            bound = matmul[preset][mode.split("+")[0]]["bound_updates_per_s"]
            rate = u["updates_per_s"]["median"]
            out.setdefault(preset, {})[mode] = {
                "updates_per_s": rate,
                "bound": bound,
                "ratio": rate / bound,
            }
    return out

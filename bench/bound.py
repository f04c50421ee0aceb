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
    """Every matrix product of one update as td3lab computes it (critic stage every update,
    actor stage every `policy_delay`; with SALE the encoder's step first and the encoders'
    products wherever an actor or critic reads an embedding), as (members, rows, inner,
    cols, count per update, layer kind). tests/test_bench.py checks it against the products
    of real updates."""
    n, d = cfg.n_critics, cfg.policy_delay
    e = cfg.sale_dim if cfg.sale else 0
    actor = layers(obs_dim, cfg.network.hidden, act_dim, extra=e)
    critic = layers(obs_dim + act_dim, cfg.network.hidden, 1, extra=2 * e)
    zs = layers(obs_dim, cfg.sale_hidden, e) if e else []
    zsa = layers(e + act_dim, cfg.sale_hidden, e) if e else []
    q_actor = n if cfg.actor_q == "mean" else 1  # the critics the actor's loss reads
    calls: list[dict[str, Any]] = []

    def add(m: int, rows: int, inner: int, cols: int, per: float, output: bool) -> None:
        calls.append({"m": m, "shape": (rows, inner, cols), "per_update": per, "output": output})

    def forward(net: list[tuple[int, int]], m: int, per: float) -> None:
        for i, (a, b) in enumerate(net):
            add(m, BATCH, a, b, per, i == len(net) - 1)

    def backward(
        net: list[tuple[int, int]], m: int, per: float, weights: bool, first_input: bool
    ) -> None:
        for i, (a, b) in enumerate(net):
            out = i == len(net) - 1
            if weights:  # dW = xᵀ g: [a, B] x [B, b]
                add(m, a, BATCH, b, per, out)
            if i > 0 or first_input:  # dx = g Wᵀ: [B, b] x [b, a]
                add(m, BATCH, b, a, per, out)

    def embeddings(per: float) -> None:  # z_s, then z_sa, on the fixed encoders
        forward(zs, 1, per)
        forward(zsa, 1, per)

    if e:  # the encoder's step: z_s(s'), z_s(s), z_sa; back through z_sa to z_s
        forward(zs, 1, 2.0)
        forward(zsa, 1, 1.0)
        backward(zsa, 1, 1.0, weights=True, first_input=True)
        backward(zs, 1, 1.0, weights=True, first_input=False)
    forward(zs, 1, 1.0)  # the target actor's z_s(s') (none without SALE)
    forward(actor, 1, 1.0)  # target actor
    embeddings(1.0)
    forward(critic, n, 1.0)  # target critics
    embeddings(1.0)
    forward(critic, n, 1.0)  # critics
    backward(critic, n, 1.0, weights=True, first_input=False)
    forward(zs, 1, 1.0 / d)  # the actor's z_s(s)
    forward(actor, 1, 1.0 / d)  # actor
    embeddings(1.0 / d)
    forward(critic, q_actor, 1.0 / d)  # Q of the actor's action
    backward(critic, q_actor, 1.0 / d, weights=False, first_input=True)  # to the action
    backward(zsa, 1, 1.0 / d, weights=False, first_input=True)  # and through z_sa
    backward(actor, 1, 1.0 / d, weights=True, first_input=False)
    return calls


def layers(in_dim: int, hidden: list[int], out_dim: int, extra: int = 0) -> list[tuple[int, int]]:
    """A network's (fan-in, fan-out) per layer; `extra` (SALE's embeddings) joins layer 1."""
    sizes = [in_dim, *hidden, out_dim]
    net = list(zip(sizes[:-1], sizes[1:], strict=True))
    if extra:
        net[1] = (net[1][0] + extra, net[1][1])
    return net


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

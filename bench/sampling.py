"""6. Replay sampling: ms per batch of 256 from a full BipedalWalker buffer of 1,000,000
transitions, uniform and with LAP's priorities (the sample, then `update_priority`, as
each TD7 update does), beside the reference's one-level cumulative sum over every priority
and td7's update alone (its share of a step's work). `worker_sampling` runs in its own
process (`run.py worker-sampling`)."""

from __future__ import annotations

import argparse
from typing import Any

from common import ACT_DIM, BATCH, OBS_DIM, windowed_rate


def worker_sampling(a: argparse.Namespace) -> dict[str, Any]:
    import torch

    from td3lab.train.buffer import ReplayBuffer

    device = torch.device(a.device)
    n = 100_000 if a.quick else 1_000_000
    g = torch.Generator(device=device).manual_seed(2)
    buffers = {}
    for name, prioritized in (("uniform", False), ("lap", True)):
        buffer = ReplayBuffer(n, OBS_DIM, ACT_DIM, device, seed=1, prioritized=prioritized)
        for field in buffer.fields():
            field.copy_(torch.rand(field.shape, generator=g, device=device))
        buffer.size = n
        if prioritized:  # priorities spread as LAP's are (≥ min_priority 1)
            every = torch.arange(n, device=device)
            buffer.update_priority(every, 1 + 3 * torch.rand(n, generator=g, device=device))
        buffers[name] = buffer
    new = 1 + torch.rand(BATCH, generator=g, device=device)

    def uniform() -> None:
        buffers["uniform"].sample(BATCH)

    def lap() -> None:
        buffers["lap"].sample(BATCH)
        buffers["lap"].update_priority(buffers["lap"].indices, new)

    def reference() -> None:  # TD7's buffer.py: cumsum of all priorities, then searchsorted
        p = buffers["lap"].priority[:n]
        csum = torch.cumsum(p, 0)
        u = torch.rand(BATCH, generator=g, device=device) * csum[-1]
        idx = torch.searchsorted(csum, u)
        for field in buffers["lap"].fields():
            field.index_select(0, idx)

    out: dict[str, Any] = {"buffer_transitions": n, "batch": BATCH}
    for name, fn in (("uniform", uniform), ("lap", lap), ("reference_one_level", reference)):
        out[name] = batches_per_s(fn, a, device)
    out["threads"] = torch.get_num_threads()
    return out


def batches_per_s(fn: Any, a: argparse.Namespace, device: Any) -> dict[str, Any]:
    """Calls of `fn` per second: the median and best of windows of `a.window` calls."""
    import torch

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize()

    for _ in range(10):
        fn()
    sync()
    return windowed_rate(lambda i: fn(), a.seconds, a.window, sync)[1]


def sampling_table(r: dict[str, Any]) -> list[str]:
    """The markdown lines: ms per batch, and LAP's extra time against td7's update."""
    s = r["sampling"]

    def ms(name: str) -> float:
        return 1e3 / s[name]["median"]

    lines = [
        "",
        f"## Replay sampling: ms per batch of {s['batch']} from a full "
        f"{s['buffer_transitions']:,}-transition buffer",
        "",
        "| uniform | LAP: sample + update_priority | the reference's one-level cumsum |",
        "|---|---|---|",
        f"| {ms('uniform'):.3f} | {ms('lap'):.3f} | {ms('reference_one_level'):.3f} |",
    ]
    td7 = r["update"].get("td7", {})
    mode = r["default_mode"] if r["default_mode"] in td7 else next(iter(td7), None)
    if mode:  # the default mode's td7 update (quick: the one mode it measures)
        update_ms = 1e3 / td7[mode]["updates_per_s"]["median"]
        extra = ms("lap") - ms("uniform")
        lines += [
            "",
            f"LAP's extra time per update: {extra:.3f} ms, against td7's update alone in "
            f"{mode}: {update_ms:.2f} ms ({100 * extra / (update_ms + ms('uniform')):.1f}% "
            "of the two).",
        ]
    return lines

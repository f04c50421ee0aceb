"""2. The update alone: updates/s of `TD3Agent.update` on ready batches, per preset and
speed mode (precision × compile), the compile time apart from the steady-state rate.
`worker_update` runs in its own process (`run.py worker-update`), one per preset and mode."""

from __future__ import annotations

import argparse
import time
from typing import Any

from common import (
    ACT_DIM,
    BATCH,
    OBS_DIM,
    PRESETS,
    all_modes,
    child,
    compile_flag,
    mode_name,
    native_bf16,
    windowed_rate,
)


def measured_modes(a: argparse.Namespace, result: dict[str, Any]) -> list[tuple[str, bool]]:
    """The modes this run measures, recorded in `result` (`modes`, `modes_skipped`)."""
    modes = all_modes()
    if a.quick and not native_bf16(a.device):
        # The code paths on this CPU's own arithmetic: emulated bf16 is slow to compile, only
        # to measure nothing (tests/test_speed_modes.py checks its arithmetic).
        result["modes_skipped"] = [mode_name(*m) for m in modes if m[0] == "bf16"]
        modes = [m for m in modes if m[0] != "bf16"]
    result["modes"] = [mode_name(*m) for m in modes]
    return modes


def ready_batches(device: Any, n: int = 32) -> list[Any]:
    """`n` batches sampled from a full buffer of random transitions."""
    import torch

    from td3lab.train.buffer import ReplayBuffer

    buffer = ReplayBuffer(100_000, OBS_DIM, ACT_DIM, device, seed=1)
    g = torch.Generator(device=device).manual_seed(2)
    for field in (buffer.obs, buffer.next_obs, buffer.actions, buffer.rewards):
        field.copy_(torch.rand(field.shape, generator=g, device=device) * 2 - 1)
    buffer.terminated.copy_((torch.rand(buffer.terminated.shape, device=device) < 0.01).float())
    buffer.size = buffer.capacity
    return [buffer.sample(BATCH) for _ in range(n)]


def worker_update(a: argparse.Namespace) -> dict[str, Any]:
    import torch

    from td3lab.algo import fast
    from td3lab.algo.agent import TD3Agent
    from td3lab.config import resolve

    device = torch.device(a.device)
    fast.prepare_process(device)  # as the trainer does
    sets = [f"precision='{a.precision}'", f"compile={a.compile}", f"device='{a.device}'"]
    cfg = resolve(algo=a.preset, sets=sets)
    torch.manual_seed(0)
    agent = TD3Agent(cfg, OBS_DIM, ACT_DIM, device)
    batches = ready_batches(device)

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize()

    # First calls: compilation (if any) of both stages, then a warm-up.
    start = time.perf_counter()
    agent.update(batches[0])
    agent.update(batches[1])
    sync()
    first_two = time.perf_counter() - start
    for i in range(5 if a.quick else 100):
        agent.update(batches[i % 32])
    sync()
    n, rates = windowed_rate(lambda i: agent.update(batches[i % 32]), a.seconds, a.window, sync)
    return {
        "preset": a.preset,
        "mode": mode_name(a.precision, a.compile == "true"),
        "compiled": agent.compiled,
        "compile_s": agent.compile_seconds,
        "first_two_updates_s": first_two,
        "updates": n,
        "updates_per_s": rates,
        "threads": torch.get_num_threads(),
    }


def measure_updates(
    a: argparse.Namespace, modes: list[tuple[str, bool]], env: dict[str, str]
) -> dict[str, Any]:
    """Every preset in every mode, one worker process each (quick: every mode on td3, and
    td7, whose update has stages of its own, in fp32 eager); {preset: {mode: result}}."""
    update: dict[str, Any] = {}
    for preset in PRESETS:
        for precision, compiled in modes:
            quick_td7 = (preset, precision, compiled) == ("td7", "fp32", False)
            if a.quick and preset != "td3" and not quick_td7:
                continue  # the other presets' updates are td3's code with other sizes
            args = ["worker-update", "--preset", preset, "--precision", precision]
            args += ["--compile", compile_flag(compiled), "--seconds", str(a.seconds)]
            args += ["--window", str(a.window), *a.worker_flags]
            u = child(args, 300, env)
            update.setdefault(preset, {})[u["mode"]] = u
            print(
                f"bench:   {preset:15s} {u['mode']:13s} {u['updates_per_s']['median']:7.1f}/s"
                f"  (compile {u['compile_s']:.1f} s)",
                flush=True,
            )
    return update


def fastest_modes(
    modes: list[tuple[str, bool]], td3: dict[str, Any]
) -> tuple[tuple[str, bool], tuple[str, bool]]:
    """The modes of the highest td3 update rate: of all, and of the float32 ones."""

    def rate(m: tuple[str, bool]) -> float:
        return td3[mode_name(*m)]["updates_per_s"]["median"]

    fastest = max(modes, key=rate)
    fastest_fp32 = max((m for m in modes if m[0] == "fp32"), key=rate)
    return fastest, fastest_fp32

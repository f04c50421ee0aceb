"""5. Memory: the resident memory of a process holding a full 1,000,000-transition
BipedalWalker buffer while it trains, evaluates and writes a checkpoint. `worker_rss` runs
in its own process (`run.py worker-rss`), once per mode measured."""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import threading
from pathlib import Path
from typing import Any

from common import child, compile_flag, default_mode, mode_name


def fill(buf: Any) -> None:
    """Write every page of the replay buffer `buf` and mark it full."""
    import torch

    g = torch.Generator(device=buf.device).manual_seed(0)
    for field in (buf.obs, buf.next_obs, buf.actions, buf.rewards, buf.terminated):
        field.copy_(torch.rand(field.shape, generator=g, device=buf.device))  # every page
    buf.size, buf.pos = buf.capacity, 0


def worker_rss(a: argparse.Namespace) -> dict[str, Any]:
    from td3lab.config import resolve
    from td3lab.train.loop import Trainer

    steps = 100 if a.quick else 1000
    sets = ["learning_starts=0", "eval_episodes=1", f"eval_every={steps}", "log_every=100"]
    sets += [f"precision='{a.precision}'", f"compile={a.compile}"]
    cfg = resolve(
        algo="td3", env_id="BipedalWalker-v3", total_steps=steps, device=a.device, sets=sets
    )
    with tempfile.TemporaryDirectory(prefix="td3lab-rss-") as tmp:
        trainer = Trainer(cfg, Path(tmp) / "run", progress=False)
        buf = trainer.buffer
        fill(buf)
        filled = rss_now()
        sampler = TreeRss()
        sampler.start()
        trainer.run()  # trains, evaluates once, and writes a checkpoint of the full buffer
        sampler.stop()
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return {
        "buffer_transitions": buf.capacity,
        "buffer_bytes": sum(
            t.numel() * t.element_size()
            for t in (buf.obs, buf.next_obs, buf.actions, buf.rewards, buf.terminated)
        ),  # fmt: skip
        "rss_after_fill_bytes": filled,
        "peak_rss_bytes": peak,
        "process_tree_peak_rss_bytes": sampler.peak,
        "helper_processes": sampler.children,
        "mode": mode_name(cfg.precision, cfg.compile),
        "training_steps": steps,
    }


def measure_memory(
    a: argparse.Namespace, fastest: tuple[str, bool], env: dict[str, str]
) -> dict[str, Any]:
    """The default mode's and, where it differs, the fastest mode's (quick mode: the default
    precision's, eagerly, as its end-to-end runs); {name (mode): result}."""
    print("bench: memory with a full 1M buffer", flush=True)
    memory: dict[str, Any] = {}
    memory_runs = {"default": default_mode(a.device), "fastest": fastest}
    if a.quick:
        memory_runs = {"default precision (quick)": (default_mode(a.device)[0], False)}
    elif memory_runs["fastest"] == memory_runs["default"]:
        del memory_runs["fastest"]
    for name, mode in memory_runs.items():
        flags = ["--precision", mode[0], "--compile", compile_flag(mode[1])]
        rss = child(["worker-rss", *flags, *a.worker_flags], 300, env)
        memory[f"{name} ({mode_name(*mode)})"] = rss
        print(f"bench:   {mode_name(*mode):13s} peak {rss['peak_rss_bytes'] / 2**20:6.0f} MiB")
    return memory


def rss_now(pid: int | str = "self") -> int:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


class TreeRss(threading.Thread):
    """Samples the resident memory of this process plus its descendants (torch.compile's
    helper processes, if any) every 50 ms; keeps the peak of the sum."""

    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.peak, self.children, self._done = 0, 0, threading.Event()

    def descendants(self) -> list[int]:
        parents: dict[int, list[int]] = {}
        for entry in os.listdir("/proc"):
            if entry.isdigit():
                try:
                    with open(f"/proc/{entry}/stat") as f:
                        ppid = int(f.read().rsplit(")", 1)[1].split()[1])
                except (OSError, IndexError, ValueError):
                    continue
                parents.setdefault(ppid, []).append(int(entry))
        found, todo = [], [os.getpid()]
        while todo:
            kids = parents.get(todo.pop(), [])
            found += kids
            todo += kids
        return found

    def run(self) -> None:
        while not self._done.is_set():
            kids = self.descendants()
            self.children = max(self.children, len(kids))
            self.peak = max(self.peak, rss_now() + sum(rss_now(k) for k in kids))
            self._done.wait(0.05)

    def stop(self) -> None:
        self._done.set()
        self.join()

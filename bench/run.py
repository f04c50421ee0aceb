"""td3lab's speed benchmark: one command, one JSON file and one markdown table.

    python bench/run.py              # the full benchmark, under 10 minutes on 2 cores
    python bench/run.py --quick      # every code path in about two minutes (the test suite's)

What it measures, in this order (docs/speed.md explains each number):

1. matmul GFLOP/s at exactly the networks' shapes, float32 and bfloat16, and the update
   rate they bound: the time of one update's matrix products alone, at those rates;
2. updates/s of td3lab's update alone (`TD3Agent.update` on ready batches), for the ddpg,
   td3, td3-3c and td3-new-layers presets in every precision/compile mode, with the
   compile time apart from the steady-state rate;
3. end-to-end environment steps/s of `td3lab train` on BipedalWalker-v3 once learning has
   started, in the default mode, the fastest mode and the fastest float32 mode;
4. the same figure for Stable-Baselines3's TD3 with the same hyperparameters, run in its
   own virtual environment bench/.venv-sb3 (created on first use; never td3lab's), in
   rounds that alternate with 3 (td3lab, SB3, td3lab, then the mirror image);
5. the resident memory of a process holding a full 1,000,000-transition BipedalWalker
   buffer while it trains, evaluates and writes a checkpoint;

and prints the ratios td3lab/sb3 and td3lab/bound. Every measurement runs in its own
process. Rates are the median over windows of about a second (the best window is kept
too), so that a neighbour's burst on a shared machine moves one window, not the result.

Results: bench/results/<date>-<host>.json and .md (--out DIR to put them elsewhere).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from datetime import date
from pathlib import Path
from typing import Any

from td3lab.runfolder.files import atomic_write_text
from td3lab.train import allocator

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS = HERE / "results"
SB3_VENV = HERE / ".venv-sb3"
SB3_REQUIREMENTS = HERE / "sb3-requirements.txt"  # every package of bench/.venv-sb3, pinned
PRESETS = ("ddpg", "td3", "td3-3c", "td3-new-layers")
OBS_DIM, ACT_DIM = 24, 4  # BipedalWalker-v3
BATCH = 256


def mode_name(precision: str, compiled: bool) -> str:
    return f"{precision}+{'compile' if compiled else 'eager'}"


def all_modes() -> list[tuple[str, bool]]:
    """Every (precision, compile) mode td3lab offers."""
    from td3lab.config import PRECISIONS

    return [(p, c) for p in PRECISIONS if p != "auto" for c in (False, True)]


def native_bf16(device: str) -> bool:
    import torch

    from td3lab.algo.fast import native_bf16 as native

    return native(torch.device(device))


def default_mode(device: str = "cpu") -> tuple[str, bool]:
    """The default config's mode on this machine (precision `auto` resolved)."""
    import torch

    from td3lab.algo.fast import resolve_precision
    from td3lab.config import Config

    cfg = Config()
    return resolve_precision(cfg.precision, torch.device(device)), cfg.compile


def windows(marks: list[tuple[float, float]]) -> list[float]:
    """Rates between consecutive (count, seconds) marks."""
    return [
        (n1 - n0) / (t1 - t0)
        for (n0, t0), (n1, t1) in zip(marks[:-1], marks[1:], strict=True)
        if t1 > t0
    ]


def rate_summary(rates: list[float]) -> dict[str, Any]:
    return {
        "median": statistics.median(rates) if rates else None,
        "best": max(rates) if rates else None,
        "windows": [round(r, 2) for r in rates],
    }


def run_process(
    cmd: list[str], timeout: float, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess:
    """Run `cmd` from the repository root, its output captured; a failure raises with the
    end of its stderr."""
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, cwd=ROOT)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[:4])} ... failed:\n{p.stderr[-3000:]}")
    return p


def child(args: list[str], timeout: float, env: dict[str, str] | None = None) -> dict[str, Any]:
    """Run `python bench/run.py <worker> ...` in its own process; its last line is JSON."""
    p = run_process([sys.executable, str(Path(__file__).resolve()), *args], timeout, env)
    out = json.loads(p.stdout.strip().splitlines()[-1])
    warnings = [line for line in p.stderr.splitlines() if "warning" in line.lower()]
    if warnings:
        out["warnings"] = warnings[:5]
    return out


# ---------------------------------------------------------------- 1. matmul bound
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


def worker_matmul(a: argparse.Namespace) -> dict[str, Any]:
    import torch

    from td3lab.config import resolve

    device = torch.device(a.device)
    seconds = 0.05 if a.quick else 0.25

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize()

    cache: dict[tuple, float] = {}

    def timed(m: int, shape: tuple[int, int, int], dtype: torch.dtype) -> float:
        key = (m, shape, dtype)
        if key not in cache:
            rows, inner, cols = shape
            x = torch.randn(m, rows, inner, device=device).to(dtype)
            w = torch.randn(m, inner, cols, device=device).to(dtype)
            for _ in range(5):
                torch.bmm(x, w)
            best = float("inf")
            for _ in range(5):  # best of five rounds: the machine's rate, not a neighbour's
                sync()
                n, start = 0, time.perf_counter()
                while time.perf_counter() - start < seconds / 5:
                    torch.bmm(x, w)
                    n += 1
                sync()
                best = min(best, (time.perf_counter() - start) / n)
            cache[key] = best
        return cache[key]

    out: dict[str, Any] = {}
    for preset in PRESETS:
        cfg = resolve(algo=preset)
        calls = update_matmuls(cfg, OBS_DIM, ACT_DIM)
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
        out[preset] = {"gflop_per_update": flops / 1e9, **per_precision}
    # The big products alone, for reference: what the hardware does at its best here.
    reference = {"2x256x400x300": (256, 400, 300), "2x256x512x512": (256, 512, 512)}
    out["reference"] = {}
    for name, shape in reference.items():
        flops = 2 * 2 * shape[0] * shape[1] * shape[2]
        out["reference"][name] = {
            "float32": flops / timed(2, shape, torch.float32) / 1e9,
            "bfloat16": flops / timed(2, shape, torch.bfloat16) / 1e9,
        }
    out["threads"] = torch.get_num_threads()
    return out


# ---------------------------------------------------------------- 2. update alone
def worker_update(a: argparse.Namespace) -> dict[str, Any]:
    import torch

    from td3lab.algo import fast
    from td3lab.algo.agent import TD3Agent
    from td3lab.config import resolve
    from td3lab.train.buffer import ReplayBuffer

    device = torch.device(a.device)
    fast.prepare_process(device)  # as the trainer does
    sets = [f"precision='{a.precision}'", f"compile={a.compile}", f"device='{a.device}'"]
    cfg = resolve(algo=a.preset, sets=sets)
    torch.manual_seed(0)
    agent = TD3Agent(cfg, OBS_DIM, ACT_DIM, device)
    buffer = ReplayBuffer(100_000, OBS_DIM, ACT_DIM, device, seed=1)
    g = torch.Generator(device=device).manual_seed(2)
    for field in (buffer.obs, buffer.next_obs, buffer.actions, buffer.rewards):
        field.copy_(torch.rand(field.shape, generator=g, device=device) * 2 - 1)
    buffer.terminated.copy_((torch.rand(buffer.terminated.shape, device=device) < 0.01).float())
    buffer.size = buffer.capacity
    batches = [buffer.sample(BATCH) for _ in range(32)]

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize()

    # First calls: compilation (if any) of both stages, then a warm-up.
    start = time.perf_counter()
    agent.update(batches[0])
    agent.update(batches[1])
    sync()
    first_two = time.perf_counter() - start
    for i in range(20 if a.quick else 100):
        agent.update(batches[i % 32])
    sync()
    marks = [(0, time.perf_counter())]
    n, deadline = 0, time.perf_counter() + a.seconds
    while time.perf_counter() < deadline:
        for _ in range(a.window):
            agent.update(batches[n % 32])
            n += 1
        sync()
        marks.append((n, time.perf_counter()))
    return {
        "preset": a.preset,
        "mode": mode_name(a.precision, a.compile == "true"),
        "compiled": agent.compiled,
        "compile_s": agent.compile_seconds,
        "first_two_updates_s": first_two,
        "updates": n,
        "updates_per_s": rate_summary(windows(marks)),
        "threads": torch.get_num_threads(),
    }


# ---------------------------------------------------------------- 3. end to end
def td3lab_end_to_end(
    precision: str, compiled: bool, a: argparse.Namespace, out: Path, train_freq: int = 1
) -> dict[str, Any]:
    """`td3lab train` into the new run folder `out`, its steady rate read from train.csv."""
    total = a.learning_starts + a.e2e_steps
    cmd = [
        sys.executable, "-m", "td3lab", "train", "--algo", "td3", "--env", "BipedalWalker-v3",
        "--seed", "0", "--total-steps", str(total), "--device", a.device, "--no-progress",
        "--out", str(out),
        "--set", f"learning_starts={a.learning_starts}",
        "--set", f"precision='{precision}'",
        "--set", f"compile={'true' if compiled else 'false'}",
        "--set", "eval_episodes=0",
        "--set", "checkpoint_every=0",
        "--set", f"log_every={a.e2e_window}",
        "--set", f"train_freq={train_freq}",
    ]  # fmt: skip
    if a.threads:
        cmd += ["--threads", str(a.threads)]
    started = time.perf_counter()
    p = run_process(cmd, 600)
    with open(out / "train.csv") as f:
        rows = list(csv.DictReader(f))
    # train.csv has a row every `log_every` updates: step and wall time. The first window
    # holds the compilation; the steady rate is measured from the first row on.
    marks = [(float(r["step"]), float(r["wall_time"])) for r in rows]
    steady = windows(marks)
    with open(out / "run.json") as f:
        run = json.load(f)
    return {
        "mode": mode_name(precision, compiled),
        "train_freq": train_freq,
        "steps_per_s": rate_summary(steady),
        "steps_per_s_overall": (marks[-1][0] - marks[0][0]) / (marks[-1][1] - marks[0][1]),
        "first_window_s": marks[0][1],
        "learning_steps": a.e2e_steps,
        "process_s": time.perf_counter() - started,
        "run_json_steps_per_s": run.get("steps_per_s"),
        "warnings": [line for line in p.stderr.splitlines() if "warning" in line.lower()][:5],
    }


def pooled(rounds: list[dict[str, Any]]) -> dict[str, Any]:
    """One end-to-end figure from the same run repeated in several rounds: the median and
    best of all their windows; each run's own result is kept under `rounds`."""
    if "skipped" in rounds[0]:
        return rounds[0]
    per_run = (
        "steps_per_s", "steps_per_s_overall", "process_s", "first_window_s",
        "run_json_steps_per_s", "warnings",
    )  # fmt: skip
    out = {k: v for k, v in rounds[0].items() if k not in per_run}
    out["steps_per_s"] = rate_summary([w for r in rounds for w in r["steps_per_s"]["windows"]])
    out["rounds"] = rounds
    return out


def end_to_end_schedule(paired: list[Any], once: list[Any], rounds: int) -> list[Any]:
    """The order of the end-to-end runs; None stands for a Stable-Baselines3 run.

    This VM's speed drifts by 10-30% over tens of seconds, so the td3lab runs that the
    ratios compare (`paired`) alternate with SB3's, in rounds of mirrored order (A SB3 B,
    then B SB3 A): a drift linear in time weighs on every figure alike. The runs in `once`
    (the deviating train_freq one) come after, once."""
    order = [*paired[: len(paired) // 2], None, *paired[len(paired) // 2 :]]
    schedule = [x for i in range(rounds) for x in (order if i % 2 == 0 else order[::-1])]
    return schedule + once


def sb3_python(create: bool) -> Path | None:
    py = SB3_VENV / "bin" / "python"
    if py.exists():
        return py
    if not create:
        return None
    print("bench: creating bench/.venv-sb3 (stable-baselines3 for comparison only)", flush=True)
    subprocess.run([sys.executable, "-m", "venv", str(SB3_VENV)], check=True)
    subprocess.run(
        [
            str(py),
            "-m",
            "pip",
            "install",
            "--quiet",
            "--disable-pip-version-check",
            "-r",
            str(SB3_REQUIREMENTS),
        ],  # fmt: skip
        check=True,
    )
    return py


def sb3_end_to_end(a: argparse.Namespace, env: dict[str, str] | None = None) -> dict[str, Any]:
    py = sb3_python(create=not a.quick and not a.skip_sb3)
    if py is None or a.skip_sb3:
        return {"skipped": "no bench/.venv-sb3 (the full benchmark creates it)"}
    cmd = [
        str(py), str(HERE / "sb3_td3.py"), "--learning-starts", str(a.learning_starts),
        "--steps", str(a.sb3_steps), "--window", str(a.e2e_window), "--device", a.device,
    ]  # fmt: skip
    if a.threads:
        cmd += ["--threads", str(a.threads)]
    started = time.perf_counter()
    p = run_process(cmd, 600, env)
    r = json.loads(p.stdout.strip().splitlines()[-1])
    return {
        "steps_per_s": rate_summary(r["window_steps_per_s"]),
        "steps_per_s_overall": r["steps_per_s"],
        "learning_steps": a.sb3_steps,
        "process_s": time.perf_counter() - started,
        "threads": r["threads"],
        "versions": {"torch": r["torch"], "stable_baselines3": r["stable_baselines3"]},
        "ld_preload": (env or {}).get("LD_PRELOAD"),
    }


# ---------------------------------------------------------------- 5. memory
def worker_rss(a: argparse.Namespace) -> dict[str, Any]:
    import torch

    from td3lab.config import resolve
    from td3lab.train.loop import Trainer

    steps = 300 if a.quick else 1000
    sets = ["learning_starts=0", "eval_episodes=1", f"eval_every={steps}", "log_every=100"]
    sets += [f"precision='{a.precision}'", f"compile={a.compile}"]
    cfg = resolve(
        algo="td3", env_id="BipedalWalker-v3", total_steps=steps, device=a.device, sets=sets
    )
    with tempfile.TemporaryDirectory(prefix="td3lab-rss-") as tmp:
        trainer = Trainer(cfg, Path(tmp) / "run", progress=False)
        buf = trainer.buffer
        g = torch.Generator(device=buf.device).manual_seed(0)
        for field in (buf.obs, buf.next_obs, buf.actions, buf.rewards, buf.terminated):
            field.copy_(torch.rand(field.shape, generator=g, device=buf.device))  # every page
        buf.size, buf.pos = buf.capacity, 0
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


# ---------------------------------------------------------------- neighbours
class Neighbours:
    """How many cores other processes kept busy during a phase: the machine's busy time
    (/proc/stat) less this benchmark's own (its process and its finished children)."""

    def __init__(self) -> None:
        self.start = (self.busy(), self.own(), time.perf_counter())

    @staticmethod
    def busy() -> float:
        try:
            with open("/proc/stat") as f:
                v = [int(x) for x in f.readline().split()[1:9]]
        except OSError:
            return 0.0
        user, nice, system, _idle, _iowait, irq, softirq, steal = v
        return (user + nice + system + irq + softirq + steal) / os.sysconf("SC_CLK_TCK")

    @staticmethod
    def own() -> float:
        t = os.times()
        return t.user + t.system + t.children_user + t.children_system

    def cores(self) -> float:
        busy, own, start = self.start
        elapsed = time.perf_counter() - start
        return max(0.0, (self.busy() - busy) - (self.own() - own)) / elapsed if elapsed else 0.0


# ---------------------------------------------------------------- the report
def machine() -> dict[str, Any]:
    import torch

    cpu = platform.processor() or platform.machine()
    flags: set[str] = set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return {
        "host": platform.node(),
        "cpu": cpu,
        "cores": os.cpu_count(),
        "amx_bf16": "amx_bf16" in flags,
        "avx512_bf16": "avx512_bf16" in flags,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "loadavg_start": os.getloadavg(),
    }


def fmt(x: float | None, digits: int = 0) -> str:
    return "–" if x is None else f"{x:,.{digits}f}"


def markdown(r: dict[str, Any]) -> str:
    m = r["machine"]
    rounds = r["settings"].get("end_to_end_rounds", 1)
    lines = [
        f"# td3lab speed, {r['date']} on {m['host']}{' (quick)' if r['quick'] else ''}",
        "",
        f"{m['cpu']}, {m['cores']} cores, AMX bf16: {'yes' if m['amx_bf16'] else 'no'}; "
        f"torch {m['torch']}, {m['torch_threads']} threads; device {r['device']}; "
        f"load average at start {m['loadavg_start'][0]:.2f}. Default mode: "
        f"{r['default_mode']}. Batch 256, BipedalWalker-v3 dimensions (24 → 4).",
        "",
        "## Update alone (updates/s, median of ~1 s windows; compile time apart)",
        "",
        "| preset | " + " | ".join(r["modes"]) + " | bound fp32 | bound bf16 |",
        "|---|" + "---|" * (len(r["modes"]) + 2),
    ]
    for preset in PRESETS:
        cells = []
        for mode in r["modes"]:
            u = r["update"].get(preset, {}).get(mode)
            if u is None:
                cells.append("–")
                continue
            cell = fmt(u["updates_per_s"]["median"])
            if u["compile_s"]:
                cell += f" ({u['compile_s']:.0f} s compile)"
            if mode.endswith("compile") and not u["compiled"]:
                cell += " (eager fallback)"
            cells.append(cell)
        b = r["matmul"][preset]
        lines.append(
            f"| {preset} | " + " | ".join(cells) + f" | {fmt(b['fp32']['bound_updates_per_s'])} "
            f"| {fmt(b['bf16']['bound_updates_per_s'])} |"
        )
    lines += [
        "",
        "Bound: one update's matrix products alone, timed at these shapes (bf16: hidden "
        "layers bf16, output layers fp32, as td3lab runs them).",
        "",
        "| preset | GFLOP/update | fp32 GFLOP/s | bf16 GFLOP/s | best mode / its bound |",
        "|---|---|---|---|---|",
    ]
    for preset in PRESETS:
        b = r["matmul"][preset]
        ratio = r["ratios"]["update_vs_bound"].get(preset, {})
        best = max(ratio.items(), key=lambda kv: kv[1]["updates_per_s"], default=None)
        cell = f"{best[0]}: {best[1]['ratio']:.2f}" if best else "–"
        lines.append(
            f"| {preset} | {b['gflop_per_update']:.2f} | {fmt(b['fp32']['gflop_per_s'])} | "
            f"{fmt(b['bf16']['gflop_per_s'])} | {cell} |"
        )
    ref = "; ".join(
        f"{k}: fp32 {v['float32']:.0f}, bf16 {v['bfloat16']:.0f}"
        for k, v in r["matmul"]["reference"].items()
    )
    lines += [
        "",
        f"Reference products, GFLOP/s: {ref}.",
        "",
        f"## End to end: `td3lab train` (td3) on BipedalWalker-v3 after "
        f"{r['settings']['learning_starts']:,} random steps, environment steps/s",
        "",
        f"td3lab's and Stable-Baselines3's runs alternate in {rounds} round(s) of mirrored "
        "order; a figure is the median of its rounds' windows pooled.",
        "",
        "| run | steps/s (median) | each round | best window | vs sb3 | each round vs sb3 "
        "| vs sb3 + jemalloc |",
        "|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    sb3 = r["end_to_end"]["sb3"]
    sb3_jemalloc = r["end_to_end"].get("sb3_jemalloc", {"skipped": "not run"})

    def times(x: float | None) -> str:
        return f"{x:.2f}×" if x else "–"

    def each(e: dict[str, Any]) -> str:
        return ", ".join(fmt(x["steps_per_s"]["median"]) for x in e.get("rounds", []))

    for name, e in r["end_to_end"]["td3lab"].items():
        vs = r["ratios"]["td3lab_vs_sb3"].get(name)
        vs_each = r["ratios"].get("td3lab_vs_sb3_each_round", {}).get(name, [])
        vs_j = r["ratios"].get("td3lab_vs_sb3_jemalloc", {}).get(name)
        lines.append(
            f"| td3lab {name} | {fmt(e['steps_per_s']['median'])} | {each(e)} | "
            f"{fmt(e['steps_per_s']['best'])} | {times(vs)} | "
            f"{', '.join(times(x) for x in vs_each)} | {times(vs_j)} |"
        )
    for label, s in (("", sb3), (" with jemalloc preloaded", sb3_jemalloc)):
        if "skipped" in s:
            lines.append(f"| stable-baselines3 TD3{label} | skipped: {s['skipped']} | | | | | |")
            continue
        vs = s["steps_per_s"]["median"] / sb3["steps_per_s"]["median"]
        lines.append(
            f"| stable-baselines3 {s['versions']['stable_baselines3']} TD3{label} | "
            f"{fmt(s['steps_per_s']['median'])} | {each(s)} | {fmt(s['steps_per_s']['best'])} | "
            f"{times(vs)} | | |"
        )
    first = next(iter(r["memory"].values()))
    lines += [
        "",
        f"## Memory: a process with the full {first['buffer_transitions']:,}-transition "
        f"BipedalWalker buffer ({first['buffer_bytes'] / 2**20:,.0f} MiB) filled, training, "
        "evaluating and writing a checkpoint (target: peak ≤ 1,024 MiB resident)",
        "",
        "| run | peak RSS | RSS after filling the buffer | peak with helper processes |",
        "|---|---|---|---|",
    ]
    for name, mem in r["memory"].items():
        lines.append(
            f"| {name} | **{mem['peak_rss_bytes'] / 2**20:,.0f} MiB** | "
            f"{mem['rss_after_fill_bytes'] / 2**20:,.0f} MiB | "
            f"{mem['process_tree_peak_rss_bytes'] / 2**20:,.0f} MiB "
            f"({mem['helper_processes']} helper processes) |"
        )
    busy = ", ".join(f"{k} {v:.2f}" for k, v in r.get("neighbour_cores", {}).items())
    lines += [
        "",
        f"Cores kept busy by other processes during each phase (0 = a quiet machine): {busy}.",
        f"Wall time of this benchmark: {r['wall_s']:.0f} s.",
        "",
    ]
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description="td3lab's speed benchmark (see docs/speed.md)")
    p.add_argument("--quick", action="store_true", help="a few hundred updates per measurement")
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
    a.seconds = 1.0 if quick else 3.0  # steady-state measurement per preset and mode
    a.window = 25 if quick else 100  # updates per window
    a.learning_starts = 300 if quick else 10_000
    a.e2e_steps = 400 if quick else 4_000
    a.sb3_steps = 300 if quick else 2_500
    a.e2e_window = 100 if quick else 250
    a.rounds = 1 if quick else 2  # alternating td3lab and SB3 end-to-end runs
    started = time.perf_counter()
    plain = dict(os.environ)
    plain.pop("LD_PRELOAD", None)
    if a.threads:
        plain["OMP_NUM_THREADS"] = str(a.threads)
    # td3lab's measurements run with jemalloc, as the `td3lab` command does (allocator.py).
    env = allocator.preload_env(plain)
    common = ["--device", a.device] + (["--quick"] if quick else [])

    result: dict[str, Any] = {
        "date": date.today().isoformat(),
        "quick": quick,
        "device": a.device,
        "machine": machine(),
        "command": "python bench/run.py" + (" --quick" if quick else ""),
        "settings": {
            "batch_size": BATCH,
            "update_seconds_per_mode": a.seconds,
            "update_window": a.window,
            "learning_starts": a.learning_starts,
            "td3lab_learning_steps": a.e2e_steps,
            "sb3_learning_steps": a.sb3_steps,
            "end_to_end_window_steps": a.e2e_window,
            "end_to_end_rounds": a.rounds,
            "end_to_end": "eval_episodes=0, checkpoint_every=0 (only the final one)",
            "jemalloc": allocator.find_jemalloc(),
        },
    }
    modes = all_modes()
    if quick and not native_bf16(a.device):
        # The code paths on this CPU's own arithmetic: emulated bf16 compiles for a minute
        # to measure nothing (tests/test_speed_modes.py checks its arithmetic).
        result["modes_skipped"] = [mode_name(*m) for m in modes if m[0] == "bf16"]
        modes = [m for m in modes if m[0] != "bf16"]
    result["modes"] = [mode_name(*m) for m in modes]
    result["default_mode"] = mode_name(*default_mode(a.device))

    neighbours: dict[str, float] = {}
    print("bench: matmul rates at the networks' shapes", flush=True)
    probe = Neighbours()
    result["matmul"] = child(["worker-matmul", *common], 300, env)
    neighbours["matmul"] = probe.cores()

    print("bench: update alone", flush=True)
    probe = Neighbours()
    result["update"] = {}
    for preset in PRESETS:
        for precision, compiled in modes:
            if quick and preset != "td3" and (precision, compiled) != ("fp32", False):
                continue  # quick: every mode on td3, every preset in fp32 eager
            args = ["worker-update", "--preset", preset, "--precision", precision]
            args += ["--compile", "true" if compiled else "false", "--seconds", str(a.seconds)]
            args += ["--window", str(a.window), *common]
            u = child(args, 300, env)
            result["update"].setdefault(preset, {})[u["mode"]] = u
            print(
                f"bench:   {preset:15s} {u['mode']:13s} {u['updates_per_s']['median']:7.1f}/s"
                f"  (compile {u['compile_s']:.1f} s)",
                flush=True,
            )

    neighbours["update"] = probe.cores()
    td3 = result["update"]["td3"]
    fastest = max(modes, key=lambda m: td3[mode_name(*m)]["updates_per_s"]["median"])
    fastest_fp32 = max(
        (m for m in modes if m[0] == "fp32"),
        key=lambda m: td3[mode_name(*m)]["updates_per_s"]["median"],
    )
    # (precision, compile, train_freq); train_freq > 1 deviates from one update per step.
    k = a.train_freq
    runs = {
        "default": (*default_mode(a.device), 1),
        "fastest": (*fastest, 1),
        "fastest fp32": (*fastest_fp32, 1),
        f"fastest, train_freq={k} (deviation)": (*fastest, k),
    }
    print("bench: end to end", flush=True)
    probe = Neighbours()
    paired = list(dict.fromkeys(run for run in runs.values() if run[2] == 1))
    once = [run for run in dict.fromkeys(runs.values()) if run not in paired]
    schedule = end_to_end_schedule(paired, once, a.rounds)
    done: dict[tuple[str, bool, int], list[dict[str, Any]]] = {}
    sb3_rounds: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="td3lab-bench-") as tmp:
        for n, run in enumerate(schedule):
            if run is None:
                s = sb3_end_to_end(a, plain)
                sb3_rounds.append(s)
                if "skipped" not in s:
                    print(f"bench:   sb3{'':32s}{s['steps_per_s']['median']:7.1f} steps/s")
                continue
            e = td3lab_end_to_end(*run[:2], a, Path(tmp) / f"e2e-{n}", train_freq=run[2])
            done.setdefault(run, []).append(e)
            print(
                f"bench:   td3lab {mode_name(*run[:2]):13s} train_freq {run[2]:<3d}"
                f"{e['steps_per_s']['median']:12.1f} steps/s",
                flush=True,
            )
    figures = {run: {**pooled(done[run]), "alternated": run in paired} for run in done}
    e2e = {f"{name} ({mode_name(*run[:2])})": figures[run] for name, run in runs.items()}
    sb3 = pooled(sb3_rounds)
    # Stable-Baselines3 as it installs is the reference of the ratios. With --sb3-jemalloc,
    # once more with td3lab's jemalloc preloaded, for what the allocator alone is worth
    # (measured: 0.91-1.06x, so it is not part of every run).
    sb3_jemalloc: dict[str, Any] = {"skipped": "no jemalloc library found"}
    if "skipped" in sb3:
        sb3_jemalloc = sb3
    elif quick or not a.sb3_jemalloc:
        sb3_jemalloc = {"skipped": "quick mode" if quick else "not asked for (--sb3-jemalloc)"}
    elif env.get("LD_PRELOAD"):
        sb3_jemalloc = pooled([sb3_end_to_end(a, env)])
        print(
            f"bench:   sb3 + jemalloc{'':21s}{sb3_jemalloc['steps_per_s']['median']:7.1f} steps/s"
        )
    result["end_to_end"] = {"td3lab": e2e, "sb3": sb3, "sb3_jemalloc": sb3_jemalloc}
    neighbours["end_to_end"] = probe.cores()

    print("bench: memory with a full 1M buffer", flush=True)
    result["memory"] = {}
    memory_runs = {"default": default_mode(a.device), "fastest": fastest}
    if memory_runs["fastest"] == memory_runs["default"]:
        del memory_runs["fastest"]
    for name, mode in memory_runs.items():
        flags = ["--precision", mode[0], "--compile", "true" if mode[1] else "false"]
        rss = child(["worker-rss", *flags, *common], 300, env)
        result["memory"][f"{name} ({mode_name(*mode)})"] = rss
        print(f"bench:   {mode_name(*mode):13s} peak {rss['peak_rss_bytes'] / 2**20:6.0f} MiB")

    # Ratios: td3lab / sb3 end to end, td3lab's update / its precision's matmul bound.
    ratios: dict[str, Any] = {
        "td3lab_vs_sb3": {},
        "td3lab_vs_sb3_jemalloc": {},
        "update_vs_bound": {},
    }
    for key, ref in (("td3lab_vs_sb3", sb3), ("td3lab_vs_sb3_jemalloc", sb3_jemalloc)):
        ref_rate = ref.get("steps_per_s", {}).get("median")
        for name, e in e2e.items():
            if ref_rate:
                ratios[key][name] = e["steps_per_s"]["median"] / ref_rate
    # The same ratio within each round alone: how far one round's figure can be trusted.
    ratios["td3lab_vs_sb3_each_round"] = {
        name: [
            t["steps_per_s"]["median"] / s["steps_per_s"]["median"]
            for t, s in zip(e["rounds"], sb3["rounds"], strict=True)
        ]
        for name, e in e2e.items()
        if e["alternated"] and "rounds" in sb3
    }
    for preset, per_mode in result["update"].items():
        for mode, u in per_mode.items():
            bound = result["matmul"][preset][mode.split("+")[0]]["bound_updates_per_s"]
            rate = u["updates_per_s"]["median"]
            ratios["update_vs_bound"].setdefault(preset, {})[mode] = {
                "updates_per_s": rate,
                "bound": bound,
                "ratio": rate / bound,
            }
    result["ratios"] = ratios
    result["machine"]["loadavg_end"] = os.getloadavg()
    result["neighbour_cores"] = neighbours
    result["wall_s"] = time.perf_counter() - started

    a.out.mkdir(parents=True, exist_ok=True)
    stem = a.out / f"{result['date']}-{platform.node()}{'-quick' if quick else ''}"
    md = markdown(result)
    atomic_write_text(stem.with_suffix(".json"), json.dumps(result, indent=2) + "\n")
    atomic_write_text(stem.with_suffix(".md"), md)
    print(md)
    each = ratios["td3lab_vs_sb3_each_round"]
    vs_sb3 = [
        f"{k} {v:.2f}×"
        + (f" (rounds {', '.join(f'{x:.2f}×' for x in each[k])})" if k in each else "")
        for k, v in ratios["td3lab_vs_sb3"].items()
    ]
    print("ratios td3lab/sb3: " + (", ".join(vs_sb3) or "no sb3 run"))
    print(
        "ratios td3lab/bound (td3): "
        + ", ".join(f"{k} {v['ratio']:.2f}" for k, v in ratios["update_vs_bound"]["td3"].items())
    )
    print(f"bench: wrote {stem}.json and {stem}.md ({result['wall_s']:.0f} s)")
    return 0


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
    fn = {"worker-matmul": worker_matmul, "worker-update": worker_update, "worker-rss": worker_rss}
    print(json.dumps(fn[a.worker](a)))
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1].startswith("worker-"):
        raise SystemExit(worker_main(sys.argv[1:]))
    raise SystemExit(main())

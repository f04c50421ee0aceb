"""What run.json says of a run beyond its counters: the device, the machine, the versions
and the source commit it trains with; and the device and the seeding a run starts with."""

from __future__ import annotations

import errno
import functools
import os
import platform
import random
import subprocess
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

import td3lab
from td3lab.errors import Diverged, UsageError
from td3lab.runfolder import layout
from td3lab.train import allocator

if TYPE_CHECKING:
    from td3lab.algo.agent import TD3Agent
    from td3lab.config import Config
    from td3lab.train.state import Counters


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise UsageError(f"device '{name}' requested but no CUDA device is available")
    return torch.device(name)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def write_status(
    out: Path,
    status: str,
    *,
    cfg: Config,
    device: torch.device,
    agent: TD3Agent,
    counters: Counters,
    wall: float,
    resumed_from: int | None,
    population: list[str] | None,
    reason: str | None = None,
    diverged_at: int | None = None,
) -> None:
    """run.json: the run's status, its counters and what it trains with."""
    best = counters.best_eval
    kind = device_kind(device)
    kinds = [] if resumed_from is None else _kinds_so_far(out)
    if kind is not None and kind not in kinds:
        kinds.append(kind)
    layout.write_status(
        out,
        {
            "status": status,
            "reason": reason,
            "algo": cfg.algo,
            "env_id": cfg.env_id,
            "seed": cfg.seed,
            "total_steps": cfg.total_steps,
            "steps_done": counters.step,
            "episodes_done": counters.episode,
            "updates_done": agent.updates,
            "wall_time": wall,
            "steps_per_s": counters.step / wall if wall > 0 else None,
            "updates_per_s": agent.updates / wall if wall > 0 else None,
            "device": str(device),
            "device_name": _device_name(device),
            "device_kind": kind,
            "device_kinds": kinds,  # every kind that trained it, in the order first seen
            "threads": torch.get_num_threads(),
            "allocator": allocator.current(),
            "precision": agent.precision,
            "compiled": agent.compiled,
            "compile_seconds": round(agent.compile_seconds, 3),
            "torch_version": torch.__version__,
            "td3lab_version": td3lab.__version__,
            "td3lab_commit": source_commit(),
            "cpu_cores": _cpu_cores(),
            "best_eval_return": best[0] if best else None,
            "best_eval_step": best[1] if best else None,
            "resumed_from_step": resumed_from,
            "population": population,
            "diverged_at_step": diverged_at,
            # What evaluations, best.safetensors, eval and export act with.
            "evaluated_policy": "kept" if cfg.policy_checkpoints else "current",
        },
    )


def _device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return _cpuinfo().get("model name") or platform.processor() or platform.machine()


# The vector instructions that decide how float32 and bfloat16 products round here.
_ISA = ("avx2", "avx512f", "avx512_bf16", "amx_bf16")
CPUINFO = "/proc/cpuinfo"


def device_kind(device: torch.device) -> str | None:
    """What makes two machines train a seed alike: for a CPU its vendor, family, model and
    vector instructions ("AuthenticAMD family 25 model 17: avx2 avx512f avx512_bf16"), for
    a GPU its compute capability; None where /proc/cpuinfo cannot be read."""
    if device.type == "cuda":
        major, minor = torch.cuda.get_device_capability(device)
        return f"compute capability {major}.{minor}"
    found = _cpuinfo()
    if not found:
        return None
    isa = [x for x in _ISA if x in found.get("flags", "").split()]
    ids = f"{found.get('vendor_id', 'cpu')} family {found.get('cpu family', '?')}"
    return f"{ids} model {found.get('model', '?')}: {' '.join(isa) or 'no AVX2'}"


def _cpuinfo() -> dict[str, str]:
    """The first processor's fields in /proc/cpuinfo (none where it cannot be read)."""
    found: dict[str, str] = {}
    try:
        with open(CPUINFO) as f:
            for line in f:
                key, _, value = line.partition(":")
                found.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    found.pop("", None)  # the blank lines between processors
    return found


def _kinds_so_far(out: Path) -> list[str]:
    """The device kinds the run's run.json lists, where that is a short list of strings
    (a stranger's file may hold anything: then none)."""
    kinds = layout.read_status(out).get("device_kinds")
    if isinstance(kinds, list) and len(kinds) <= 100:
        if all(isinstance(k, str) and 0 < len(k) <= 200 for k in kinds):
            return list(dict.fromkeys(kinds))
    return []


def _cpu_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


@functools.cache
def source_commit() -> str | None:
    """The git commit of the td3lab source that runs, `+dirty` when it has uncommitted
    changes; None outside a git checkout (an installed wheel)."""
    here = Path(td3lab.__file__).resolve().parent
    try:

        def git(*args: str) -> str:
            return subprocess.run(
                ["git", "-C", str(here), *args],
                capture_output=True, text=True, timeout=10, check=True,
            ).stdout.strip()  # fmt: skip

        commit = git("rev-parse", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no", "--", ".")
    except (OSError, subprocess.SubprocessError):
        return None
    return f"{commit}+dirty" if dirty else commit


def failure(error: OSError, last_checkpoint: int | None) -> str:
    """Why a run stopped on `error`, in one line, and what of it is kept."""
    if error.errno == errno.ENOSPC:
        reason = "no space left on device"
    else:
        reason = error.strerror or str(error) or type(error).__name__
    where = f" writing {error.filename}" if error.filename else ""
    kept = (
        f"the last checkpoint at step {last_checkpoint} is intact"
        if last_checkpoint is not None
        else "no checkpoint had been written"
    )
    return f"{reason}{where}; {kept}"


def divergence(error: Diverged, last_checkpoint: int | None) -> str:
    """Where a run diverged, in one line, and which checkpoint is the last finite one."""
    kept = (
        f"the last finite checkpoint is step {last_checkpoint:,}"
        if last_checkpoint is not None
        else "no checkpoint had been written"
    )
    return f"{error}; {kept}"

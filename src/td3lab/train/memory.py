"""How much memory a config needs, checked against the machine before anything is allocated.

A replay buffer of `buffer_size` transitions is allocated whole when a run starts, and a
checkpoint serialises it into a second copy while it is written (safetensors builds the
bytes of every tensor before writing them), so a config that does not fit would otherwise
grow until the kernel kills it, taking whatever else runs on the machine with it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from td3lab.config import Config
from td3lab.errors import UsageError

GIB = 2**30
FLOAT_BYTES = 4
# Copies of every parameter while training: online and target weights, the gradient,
# Adam's two moments, and a bfloat16 or compiled copy.
PARAM_COPIES = 6
# Room for what is not counted one by one (compiled graphs, allocator slack).
MARGIN = 256 * 2**20
# What a training process holds besides its buffer, networks and batches (Python, torch,
# gymnasium, compiled kernels), for counting several processes at once: sized from their
# measured peak memory (docs/speed.md, "Trainings side by side").
PROCESS = 512 * 2**20


def mlp_parameters(inputs: int, hidden: list[int], outputs: int, batch_norm: bool) -> int:
    sizes = [inputs, *hidden, outputs]
    weights = sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:], strict=True))
    return weights + (4 * sum(hidden) if batch_norm else 0)


def network_parameters(cfg: Config, obs_dim: int, act_dim: int) -> tuple[int, int]:
    """Parameters of the actor and of one critic (with SALE, their first hidden layers also
    take the embeddings: z_s for the actor, [z_sa, z_s] for a critic)."""
    net = cfg.network
    z = cfg.sale_dim if cfg.sale else 0
    first = net.hidden[1] if len(net.hidden) > 1 else 0
    return (
        mlp_parameters(obs_dim, net.hidden, act_dim, net.batch_norm) + z * first,
        mlp_parameters(obs_dim + act_dim, net.hidden, 1, net.batch_norm) + 2 * z * first,
    )


def encoder_parameters(cfg: Config, obs_dim: int, act_dim: int) -> int:
    """Parameters of one SALE encoder (z_s and z_sa); 0 without SALE."""
    if not cfg.sale:
        return 0
    z, hidden = cfg.sale_dim, cfg.sale_hidden
    return mlp_parameters(obs_dim, hidden, z, False) + mlp_parameters(z + act_dim, hidden, z, False)


@dataclass
class Need:
    """Bytes a run needs, by part."""

    buffer: int  # the replay buffer, once (a population's: all of them)
    networks: int  # actor, critics, targets, gradients and Adam state
    batch: int  # one update's activations
    copy: int = -1  # one run's buffer, serialised for its checkpoint (-1: all of `buffer`)

    def host(self, device: torch.device) -> int:
        """Bytes of main memory: the buffer, and a second copy of one run's buffer while
        its checkpoint is written (a population's members write theirs one at a time)."""
        on_host = device.type == "cpu"
        copy = self.buffer if self.copy < 0 else self.copy
        return self.buffer + copy + (self.networks + self.batch if on_host else 0) + MARGIN

    def times(self, agents: int) -> Need:
        """What a population of `agents` such runs needs: K buffers, the stacked networks
        and each agent's own copy of them."""
        if agents == 1:
            return self
        networks = 2 * self.networks * agents
        return Need(self.buffer * agents, networks, self.batch * agents, self.buffer)

    def device(self) -> int:
        """Bytes on an accelerator, when the run trains on one."""
        return self.buffer + self.networks + self.batch + MARGIN


def need(cfg: Config, obs_dim: int, act_dim: int, buffer: bool = True) -> Need:
    net = cfg.network
    actor, critic = network_parameters(cfg, obs_dim, act_dim)
    # SALE's three encoders and the trained one's gradient and moments: 6 copies, as counted
    params = actor + cfg.n_critics * critic + encoder_parameters(cfg, obs_dim, act_dim)
    row = 2 * obs_dim + act_dim + 2  # obs, next_obs, action, reward, terminated
    row += cfg.lap  # LAP's priority
    # Forward and backward activations of the actor and of every critic and its target.
    activations = cfg.batch_size * sum(net.hidden) * (1 + 2 * cfg.n_critics) * 4
    if cfg.sale:  # the encoders' passes: its loss, and the embeddings of every network
        activations += cfg.batch_size * 2 * sum(cfg.sale_hidden) * (3 + 2 * 3) * 4
    # The loop samples train_freq batches at once, and one more when it collects ahead.
    batches = cfg.train_freq + 1
    return Need(
        buffer=cfg.buffer_size * row * FLOAT_BYTES if buffer else 0,
        networks=params * PARAM_COPIES * FLOAT_BYTES,
        batch=(activations + batches * cfg.batch_size * row) * FLOAT_BYTES,
    )


def available_host() -> int | None:
    """Main memory this process may still use: MemAvailable, capped by a cgroup limit."""
    found = []
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                found.append(int(line.split()[1]) * 1024)
    except (OSError, ValueError, IndexError):
        pass
    found += _cgroup_available()
    return min(found) if found else None


def _cgroup_available() -> list[int]:
    """Room left under this process's cgroup (v2) memory limit, page cache it could
    reclaim (inactive files) not counted as used; empty without such a limit."""
    try:
        entry = Path("/proc/self/cgroup").read_text().splitlines()
        rel = next(line.split(":", 2)[2] for line in entry if line.startswith("0::"))
        folder = Path("/sys/fs/cgroup") / rel.lstrip("/")
        limit = (folder / "memory.max").read_text().strip()
        if limit == "max":
            return []
        used = int((folder / "memory.current").read_text())
        stat = dict(line.split() for line in (folder / "memory.stat").read_text().splitlines())
        return [int(limit) - used + int(stat.get("inactive_file", 0))]
    except (OSError, ValueError, StopIteration):
        return []


def _gib(n: int) -> str:
    return f"{n / GIB:.1f} GiB"


def check_fits(
    cfg: Config,
    obs_dim: int,
    act_dim: int,
    device: torch.device,
    buffer: bool = True,
    agents: int = 1,
) -> None:
    """One UsageError, saying how much is needed and how much there is, when the run (or
    a population of `agents` such runs, each with its own buffer) would not fit in this
    machine's memory."""
    one = need(cfg, obs_dim, act_dim, buffer)
    n = one.times(agents)
    parts = []
    if buffer:
        each = f"{agents} × {cfg.buffer_size:,}" if agents > 1 else f"{cfg.buffer_size:,}"
        parts.append(
            f"replay buffer of {each} transitions {_gib(n.buffer)}, "
            "and one more while a checkpoint is written"
        )
    parts.append(f"networks and optimizer {_gib(n.networks)}")
    what = "; ".join(parts)
    whole = f"a population of {agents} runs of this config" if agents > 1 else "this config"

    def advice(room: int, used: Any) -> str:
        if agents == 1:
            return "lower buffer_size or the network sizes"
        fits = fitting_agents(one, room, used)
        if fits < 1:
            return "not even one run fits: lower buffer_size or the network sizes"
        return f"--max-population {fits} would fit"

    host = available_host()
    if host is not None and n.host(device) > host:
        raise UsageError(
            f"{whole} needs about {_gib(n.host(device))} of memory ({what}); this machine "
            f"has {_gib(host)} available ({advice(host, lambda x: x.host(device))})"
        )
    if device.type == "cuda":
        free, _ = torch.cuda.mem_get_info(device)
        if n.device() > free:
            raise UsageError(
                f"{whole} needs about {_gib(n.device())} of GPU memory ({what}); "
                f"{device} has {_gib(free)} free ({advice(free, lambda x: x.device())})"
            )


def fitting_agents(one: Need, room: int, used: Any) -> int:
    """The most agents of need `one` whose population fits in `room` bytes by `used`."""
    k = 0
    while used(one.times(k + 1)) <= room:
        k += 1
        if k >= 10_000:
            break
    return k


def max_population(cfg: Config, obs_dim: int, act_dim: int, device: torch.device) -> int | None:
    """How many runs of `cfg` fit in one population here (None: no limit is known)."""
    one = need(cfg, obs_dim, act_dim)
    fits = []
    host = available_host()
    if host is not None:
        fits.append(fitting_agents(one, host, lambda x: x.host(device)))
    if device.type == "cuda":
        free, _ = torch.cuda.mem_get_info(device)
        fits.append(fitting_agents(one, free, lambda x: x.device()))
    return min(fits) if fits else None

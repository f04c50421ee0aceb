"""What a `TD3Agent` and a `PopulationAgent` are both built from: the four networks, the
acting function and the compiled stages. One agent is built with `agents=1`; a population of
K with its weights stacked along the member dimension (`agents=K`).
"""

from __future__ import annotations

import copy
from collections.abc import Callable

import torch

from td3lab.algo import fast, td3
from td3lab.algo.networks import Actor, Critics, policy_layers
from td3lab.config import Config, NetworkConfig
from td3lab.text import warn_once


def networks(
    cfg: Config, obs_dim: int, act_dim: int, device: torch.device, agents: int = 1
) -> td3.Networks:
    """The actor and the critics, initialised from the process's generator (actor first),
    and their targets: copies of them that no gradient reaches. Every network stays in eval
    mode: the update asks for batch statistics explicitly."""
    actor = Actor(obs_dim, act_dim, cfg.network, agents=agents).to(device)
    critics = Critics(cfg.n_critics, obs_dim, act_dim, cfg.network, agents=agents).to(device)
    actor_target, critics_target = copy.deepcopy(actor), copy.deepcopy(critics)
    for net in (actor_target, critics_target):
        net.requires_grad_(False)
    nets = td3.Networks(actor, critics, actor_target, critics_target)
    for net in nets:
        net.eval()
    return nets


def value_clip(cfg: Config, device: torch.device, agents: int = 1) -> td3.ValueClip | None:
    """TD7's value clipping state where the config asks for it, as the reference starts it:
    the range [0, 0] (so y = r until the first target update), the running max −1e8 and
    min 1e8; `[1]` per agent, `[K, 1]` for K agents."""
    if not cfg.target_value_clip:
        return None
    shape = (1,) if agents == 1 else (agents, 1)

    def full(value: float) -> torch.Tensor:
        return torch.full(shape, value, dtype=torch.float32, device=device)

    return td3.ValueClip(lo=full(0.0), hi=full(0.0), vmax=full(-1e8), vmin=full(1e8))


def acting(actor: Actor, spec: NetworkConfig, device: torch.device) -> Callable:
    """μ(s) as a NumPy array, on views of `actor`'s weights (`fast.acting`)."""
    return fast.acting(policy_layers(actor), spec, device)


def compiled(compile: bool, device: torch.device) -> fast.Compiled | None:
    """The update's compiled stages where `compile` asks for them and the compiler is
    here; None (the update runs eagerly) otherwise, with a warning if it asked."""
    if not compile:
        return None
    reason = fast.compiler_missing(device)
    if reason is not None:
        warn_once(f"compile=true but {reason}; the update runs eagerly")
        return None
    return fast.Compiled(device)

"""What a `TD3Agent` and a `PopulationAgent` are both built from: the four networks (and
SALE's three encoders), the acting function and the compiled stages. One agent is built
with `agents=1`; a population of K with its weights stacked along the member dimension
(`agents=K`).
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import NamedTuple

import torch

from td3lab.algo import fast, td3
from td3lab.algo.inference import policy_layers, sale_layers
from td3lab.algo.networks import Actor, Critics, Encoder, SaleActor, SaleCritics
from td3lab.config import Config, NetworkConfig
from td3lab.text import warn_once


def networks(
    cfg: Config, obs_dim: int, act_dim: int, device: torch.device, agents: int = 1
) -> td3.Networks:
    """The actor and the critics, initialised from the process's generator (actor first),
    and their targets: copies of them that no gradient reaches. Every network stays in eval
    mode: the update asks for batch statistics explicitly."""
    z = cfg.sale_dim if cfg.sale else 0
    actor = Actor(obs_dim, act_dim, cfg.network, agents=agents, zs_dim=z).to(device)
    critics = Critics(
        cfg.n_critics, obs_dim, act_dim, cfg.network, agents=agents, emb_dim=2 * z
    ).to(device)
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


class Encoders(NamedTuple):
    """SALE's encoders: the trained one, the fixed one the actor and critics read, and the
    fixed target one their targets read (the reference's encoder, fixed_encoder and
    fixed_encoder_target)."""

    encoder: Encoder
    fixed_encoder: Encoder
    fixed_encoder_target: Encoder


def encoders(
    cfg: Config, obs_dim: int, act_dim: int, device: torch.device, agents: int = 1
) -> Encoders | None:
    """With `sale`, the trained encoder, initialised from the process's generator after the
    actor and critics (as the reference does), and its two fixed copies, which no gradient
    reaches; None without."""
    if not cfg.sale:
        return None
    enc = Encoder(
        obs_dim, act_dim, cfg.sale_dim, cfg.sale_hidden, cfg.sale_activation, agents=agents
    ).to(device)
    fixed, fixed_target = copy.deepcopy(enc), copy.deepcopy(enc)
    for net in (fixed, fixed_target):
        net.requires_grad_(False)
    for net in (enc, fixed, fixed_target):
        net.eval()
    return Encoders(enc, fixed, fixed_target)


def update_networks(nets: td3.Networks, encs: Encoders | None) -> td3.Networks:
    """What the update reads: `nets` themselves, or with SALE wrappers that call them on
    the fixed encoder (the targets on the fixed target encoder)."""
    if encs is None:
        return nets
    fixed, target = encs.fixed_encoder, encs.fixed_encoder_target
    return td3.Networks(
        SaleActor(nets.actor, fixed),
        SaleCritics(nets.critics, fixed),
        SaleActor(nets.actor_target, target),
        SaleCritics(nets.critics_target, target),
    )


def acting(
    actor: Actor, spec: NetworkConfig, device: torch.device, encoder: Encoder | None = None
) -> Callable:
    """μ(s) as a NumPy array, on views of `actor`'s weights (`fast.acting`), and with SALE
    of the (fixed) `encoder`'s z_s weights: μ(s, z_s(s))."""
    return fast.acting(policy_layers(actor), spec, device, sale_layers(encoder))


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

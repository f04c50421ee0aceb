"""The TD3 update (Fujimoto et al., 2018, Algorithm 1) in plain eager PyTorch: the reference.

DDPG is the same update with one critic, a policy delay of 1 and no target smoothing, as
in Stable-Baselines3; N critics are one ensemble. A population of K agents runs the same
functions on `[K, B, ·]` batches: the losses are then `[K]`, one per agent, and their sum
is minimised, whose gradient is each agent's own. `fast` runs these functions compiled
and in bfloat16, with its own Adam, and is tested against them; nothing here knows it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import torch

from td3lab.algo.networks import Actor, Critics, Encoder, SaleActor, SaleCritics
from td3lab.config import Config

# Takes a loss and moves its parameters one optimizer step down its gradient.
Minimize = Callable[[torch.Tensor], None]


class Batch(NamedTuple):
    obs: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    next_obs: torch.Tensor
    terminated: torch.Tensor


# τ of the soft update: a number, or one tensor per parameter that broadcasts against it
# (a population's agents each with its own τ on its own members).
Tau = float | Sequence[torch.Tensor]


class Networks(NamedTuple):
    """What the update reads. With SALE, `SaleActor`/`SaleCritics` wrappers that call the
    networks as plain ones on the fixed encoder (the targets: on the fixed target encoder)."""

    actor: Actor | SaleActor
    critics: Critics | SaleCritics
    actor_target: Actor | SaleActor
    critics_target: Critics | SaleCritics


def encoder_loss(
    encoder: Encoder, obs: torch.Tensor, actions: torch.Tensor, next_obs: torch.Tensor
) -> torch.Tensor:
    """SALE's loss: mean_{b, j} (z_sa(z_s(s), a) − z_s(s'))², z_s(s') held fixed
    (`[K]` for K agents)."""
    with torch.no_grad():
        next_zs = encoder.zs(next_obs)
    pred = encoder.zsa(encoder.zs(obs), actions)
    return ((pred - next_zs) ** 2).mean(dim=(-2, -1))


def update_encoder(encoder: Encoder, batch: Batch, minimize: Minimize) -> torch.Tensor:
    """One step of the trained SALE encoder (before the critics' step); returns its loss."""
    loss = encoder_loss(encoder, batch.obs, batch.actions, batch.next_obs)
    minimize(loss.sum())
    return loss.detach()


class ValueClip(NamedTuple):
    """TD7's target value clipping, as device tensors `[1]` (`[K, 1]` for K agents): the
    range [lo, hi] the target critics' value is clamped to, and the running max and min of
    every target y so far, which become the range at each target update."""

    lo: torch.Tensor
    hi: torch.Tensor
    vmax: torch.Tensor
    vmin: torch.Tensor

    @torch.no_grad()
    def record(self, y: torch.Tensor) -> None:
        """The running max and min with this batch's targets `[B]` (`[K, B]`), in place."""
        self.vmax.copy_(torch.maximum(self.vmax, y.amax(dim=-1, keepdim=True)))
        self.vmin.copy_(torch.minimum(self.vmin, y.amin(dim=-1, keepdim=True)))

    @torch.no_grad()
    def refresh(self) -> None:
        """At a target update: the range becomes the running max and min."""
        self.hi.copy_(self.vmax)
        self.lo.copy_(self.vmin)


def td_target(
    nets: Networks,
    cfg: Config | Any,
    rewards: torch.Tensor,
    next_obs: torch.Tensor,
    terminated: torch.Tensor,
    noise: torch.Tensor | None,
    members: torch.Tensor | None = None,
    clip: ValueClip | None = None,
) -> torch.Tensor:
    """y = r + γ (1 − terminated) min_{i ∈ M} Q'_i(s', clip(μ'(s') + clip(σε, −c, c), −1, 1)),
    with ε the standard normal draws `noise` (None: no smoothing) and M the critics that the
    boolean mask `members` `[N]` (`[N, K]`) marks (None: all N). `cfg` is a Config, or a
    population's per-agent scalars as tensors that broadcast over its rows.

    `clip` (TD7's value clipping): the min is clamped to [clip.lo, clip.hi] first, and
    clip's running max and min take in the y computed."""
    next_actions = nets.actor_target(next_obs)
    if noise is not None:
        c = cfg.target_noise_clip
        noise = (noise * cfg.target_policy_noise).clamp(-c, c)
        next_actions = (next_actions + noise).clamp(-1.0, 1.0)
    target_q = nets.critics_target(next_obs, next_actions)
    if members is not None:
        # A critic outside the drawn subset can never be the minimum.
        target_q = target_q.masked_fill(~members.unsqueeze(-1), float("inf"))
    value = target_q.min(dim=0).values
    if clip is None:
        return rewards + cfg.gamma * (1.0 - terminated) * value
    y = rewards + cfg.gamma * (1.0 - terminated) * value.clamp(clip.lo, clip.hi)
    clip.record(y)
    return y


def lap_loss(delta: torch.Tensor, min_priority: float) -> torch.Tensor:
    """LAP's loss of the absolute TD errors δ `[N, B]` (`[N, K, B]`): Σ_i mean_b h(δ_i),
    h(x) = x²/2 below min_priority, min_priority·x from it (TD7's LAP_huber)."""
    h = torch.where(delta < min_priority, 0.5 * delta**2, min_priority * delta)
    return h.mean(dim=-1).sum(dim=0)


def lap_priority(delta: torch.Tensor, alpha: float, min_priority: float) -> torch.Tensor:
    """LAP's priorities of the batch's transitions, max_i(δ_i) floored at min_priority, to
    the power α: `[B]` (`[K, B]`)."""
    return delta.amax(dim=0).clamp(min=min_priority).pow(alpha)


def critic_loss(
    nets: Networks,
    obs: torch.Tensor,
    actions: torch.Tensor,
    y: torch.Tensor,
    lap_min_priority: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Σ_i mean_b (Q_i(s, a) − y)² (`[K]` for K agents), or LAP's loss of |Q_i − y| given
    `lap_min_priority`, and the critics' estimates `[N, B]` (`[N, K, B]`)."""
    q = nets.critics(obs, actions, batch_stats=True)
    if lap_min_priority is not None:
        return lap_loss((q - y).abs(), lap_min_priority), q
    return ((q - y) ** 2).mean(dim=-1).sum(dim=0), q


def actor_loss(nets: Networks, obs: torch.Tensor, actor_q: str = "first") -> torch.Tensor:
    """−mean_b Q_1(s, μ(s)) (`[K]` for K agents), or with `actor_q` "mean" the mean over
    the N critics and the batch (TD7), with gradients to the actor's weights only."""
    action = nets.actor(obs, batch_stats=True)
    if actor_q == "mean":
        q = nets.critics(obs, action, detach_params=True, batch_stats=False)
        return -q.mean(dim=(0, -1))
    return -nets.critics.q1(obs, action, detach_params=True, batch_stats=False).mean(dim=-1)


@torch.no_grad()
def soft_update(target: torch.nn.Module, source: torch.nn.Module, tau: Tau) -> None:
    """θ' ← τθ + (1 − τ)θ' for parameters; buffers (running statistics) are copied."""
    params = list(zip(target.parameters(), source.parameters(), strict=True))
    taus = [tau] * len(params) if isinstance(tau, int | float) else tau
    for (t, s), tau_p in zip(params, taus, strict=True):
        t.lerp_(s, tau_p)
    for t, s in zip(target.buffers(), source.buffers(), strict=True):
        t.copy_(s)


def update_critics(
    nets: Networks,
    cfg: Config | Any,
    batch: Batch,
    noise: torch.Tensor | None,
    minimize: Minimize,
    members: torch.Tensor | None = None,
    clip: ValueClip | None = None,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """One critic step; returns (loss, mean Q, critic disagreement) for the logs (`[K, 3]`
    for K agents), and with `cfg.lap` the batch's new priorities from the critics before
    the step (`[B]`, `[K, B]`; else None). `clip`: TD7's value clipping (`td_target`)."""
    # Target: smoothed target action, min over the target critics drawn (all by default),
    # no bootstrap past a terminal.
    with torch.no_grad():
        y = td_target(
            nets, cfg, batch.rewards, batch.next_obs, batch.terminated, noise, members, clip
        )

    # Critics: sum over critics of each one's mean squared error to y (batch norm trains),
    # or of LAP's loss.
    lap = cfg.lap_min_priority if cfg.lap else None
    loss, q = critic_loss(nets, batch.obs, batch.actions, y, lap)
    q = q.detach()
    priority = lap_priority((q - y).abs(), cfg.lap_alpha, lap) if lap is not None else None
    disagreement = q.std(dim=0).mean(dim=-1) if q.shape[0] > 1 else torch.zeros_like(loss)
    stats = torch.stack([loss.detach(), q.mean(dim=(0, -1)), disagreement], dim=-1)
    minimize(loss.sum())
    return stats, priority


def update_actor_and_targets(
    nets: Networks,
    cfg: Config | Any,
    obs: torch.Tensor,
    minimize: Minimize,
    taus: tuple[Tau, Tau] | None = None,
) -> torch.Tensor:
    """One actor step, then the soft update of both targets unless they are updated every
    `cfg.target_update_every` updates instead (by the agent, `update_targets`); returns
    the actor loss (`[K]` for K agents). `taus`: the actor's and the critics' τ where they
    are not `cfg.tau`."""
    # Actor: maximise Q_1(s, μ(s)) (or the mean over the critics); the critics are only
    # differentiated through, not trained.
    loss = actor_loss(nets, obs, cfg.actor_q)
    minimize(loss.sum())
    if cfg.target_update_every == 0:
        update_targets(nets, cfg, taus)
    return loss.detach()


def update_targets(nets: Networks, cfg: Config | Any, taus: tuple[Tau, Tau] | None = None) -> None:
    """Both targets: Polyak average of the weights with rate τ (τ = 1: an exact copy, since
    lerp with weight 1 returns its end), copy of the batch-norm statistics."""
    actor_tau, critics_tau = taus or (cfg.tau, cfg.tau)
    soft_update(nets.actor_target, nets.actor, actor_tau)
    soft_update(nets.critics_target, nets.critics, critics_tau)


def minimize_with(optimizer: torch.optim.Optimizer) -> Minimize:
    """The eager optimizer step: gradients by backward, then `optimizer.step()`."""

    def minimize(loss: torch.Tensor) -> None:
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    return minimize

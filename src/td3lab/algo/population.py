"""A population: K agents whose configs differ only in their seeds and per-agent scalars
(`config.PER_AGENT`), trained as one computation.

Every weight, target, Adam moment and statistic of the K agents is one tensor with the
agents stacked along its member dimension (`Actor` and `Critics` with `agents=K`), so one
update is the same handful of batched matrix products as one agent's, K times larger. The
update is `td3`'s own, run by `fast`'s stages on `[K, B, ·]` batches: each agent's loss
depends on its own weights only, so the gradient of their sum is every agent's own
gradient, and Adam and the soft update are elementwise, with each agent's lr and τ on its
members.

The K `TD3Agent`s the population is built from stay the agents of their runs: their
generators draw the smoothing noise, their counters and update statistics are kept
current, and `write_member` copies an agent's slice of the stacked tensors into it
whenever its run saves a file (checkpoint, policy), in exactly a single agent's format.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from td3lab.algo import build, fast, td3
from td3lab.algo.agent import TD3Agent, network_names, refresh_encoders, target_update_due
from td3lab.algo.td3 import Batch
from td3lab.config import Config, population_key
from td3lab.text import warn_once


class Scalars(NamedTuple):
    """The per-agent scalars `td3.td_target` reads, as tensors that broadcast over an
    agent's `[K, B, ·]` rows, and the shared settings the update reads (TD7's parts)."""

    gamma: torch.Tensor  # [K, 1]
    target_policy_noise: torch.Tensor  # [K, 1, 1]
    target_noise_clip: torch.Tensor  # [K, 1, 1]
    actor_q: str
    lap: bool
    lap_alpha: float
    lap_min_priority: float
    target_update_every: int


def can_share(configs: Sequence[Config]) -> bool:
    """Whether these configs may train as one population."""
    return len({population_key(c.to_dict()) for c in configs}) == 1


# ---------------------------------------------------------------- the population
class Moments:
    """Adam's state for one stacked network: both moments per parameter, one step count
    (all agents step together) and each parameter's per-member learning rate."""

    def __init__(
        self, params: list[nn.Parameter], lrs: list[torch.Tensor], like: torch.optim.Adam
    ) -> None:
        """`like`: an agent's own optimizer, whose betas and eps every agent shares."""
        group = like.param_groups[0]
        self.params = params
        self.exp_avgs = [torch.zeros_like(p) for p in params]
        self.exp_avg_sqs = [torch.zeros_like(p) for p in params]
        self.steps = [torch.zeros((), dtype=torch.float32, device=p.device) for p in params]
        self.lrs = lrs
        self.betas = tuple(group["betas"])
        self.eps = group["eps"]

    def state(self) -> fast.AdamState:
        # The lrs multiply in per member, so the step size's lr is 1.
        corrections = fast.adam_corrections(self.steps[0], self.betas, 1.0, self.params[0].device)
        return fast.AdamState(
            self.params,
            self.exp_avgs,
            self.exp_avg_sqs,
            self.steps,
            self.betas,
            self.eps,
            corrections,
            self.lrs,
        )


class PopulationAgent:
    """K agents of one shape as one stacked computation (see the module's docstring)."""

    def __init__(self, agents: Sequence[TD3Agent]) -> None:
        _check_agents(agents)
        self.agents = list(agents)
        first = self.agents[0]
        self.cfg = cfg = first.cfg
        self.k = len(agents)
        self.device, self.precision, self.act_dim = first.device, first.precision, first.act_dim
        obs_dim = first.actor.net.weights[0].shape[1]
        # The stacked weights are the agents' own (`read_member` below): their random
        # initialisation must not move the process's generator, which checkpoints hold.
        with torch.random.fork_rng(devices=[]):
            nets = build.networks(cfg, obs_dim, self.act_dim, self.device, agents=self.k)
            self.encoders = build.encoders(cfg, obs_dim, self.act_dim, self.device, self.k)
        self.actor, self.critics, self.actor_target, self.critics_target = nets
        self.nets = build.update_networks(nets, self.encoders)
        self.network_names = network_names(cfg)
        configs = [a.cfg for a in self.agents]
        self.encoder_adam = None
        if self.encoders is not None:
            self.encoder, self.fixed_encoder, self.fixed_encoder_target = self.encoders
            self.encoder_adam = self._moments(
                self.encoder, [c.encoder_lr for c in configs], first.encoder_optimizer
            )
        self.actor_adam = self._moments(
            self.actor, [c.actor_lr for c in configs], first.actor_optimizer
        )
        self.critic_adam = self._moments(
            self.critics, [c.critic_lr for c in configs], first.critic_optimizer
        )
        taus = [c.tau for c in configs]
        self.taus = (self._per_member(self.actor, taus), self._per_member(self.critics, taus))
        self.scalars = Scalars(
            self._column([c.gamma for c in configs], 1),
            self._column([c.target_policy_noise for c in configs], 2),
            self._column([c.target_noise_clip for c in configs], 2),
            cfg.actor_q,
            cfg.lap,
            cfg.lap_alpha,
            cfg.lap_min_priority,
            cfg.target_update_every,
        )
        self.value_clip = build.value_clip(cfg, self.device, agents=self.k)
        self.priorities: torch.Tensor | None = None  # [K, B], LAP's: row k for agent k
        self.target_updated = False
        self.smoothing = any(c.target_policy_noise > 0 for c in configs)
        self.updates = first.updates
        fields = len(first.stats.FIELDS)
        self.sums = torch.zeros((self.k, fields), dtype=torch.float64, device=self.device)
        for i, agent in enumerate(self.agents):
            self.read_member(i)
            self.sums[i] = agent.stats.sums
            agent.stats.sums = self.sums[i]  # the agent's statistics are its row of these
        acting_encoder = None if self.encoders is None else self.fixed_encoder
        self._act = build.acting(self.actor, cfg.network, self.device, acting_encoder)
        # Compiled where its agents are (they have found the compiler: `build.compiled`).
        self._compiled = fast.Compiled(self.device) if cfg.compile and first.compiled else None
        self._share_engine()

    def _moments(self, net: nn.Module, lrs: list[float], like: torch.optim.Adam) -> Moments:
        return Moments(list(net.parameters()), self._per_member(net, lrs), like)

    def _per_member(self, net: nn.Module, values: list[float]) -> list[torch.Tensor]:
        """Per-agent `values`, one tensor per parameter of `net` that puts each agent's
        value on that agent's members."""
        v = torch.tensor(values, dtype=torch.float32, device=self.device)
        return [v[_member_agents(net, p)] for p in net.parameters()]

    def _column(self, values: list[float], dims: int) -> torch.Tensor:
        """Per-agent `values` as `[K, 1, ...]` with `dims` ones, to broadcast over rows."""
        return torch.tensor(values, dtype=torch.float32, device=self.device).view(
            self.k, *[1] * dims
        )

    def networks(self) -> dict[str, nn.Module]:
        return {name: getattr(self, name) for name in self.network_names}

    @property
    def compiled(self) -> bool:
        return self._compiled is not None

    def _share_engine(self) -> None:
        # Each agent's run.json says how its updates ran: the population's way.
        for agent in self.agents:
            agent._compiled = self._compiled

    # ---------------------------------------------------------------- acting
    def policy(self, obs: np.ndarray) -> np.ndarray:
        """μ(s) of every agent: observations `[K, E, obs_dim]` (E per agent) to actions
        `[K, E, act_dim]`, as NumPy arrays, with batch norm in eval mode."""
        return self._act(obs)

    @torch.no_grad()
    def q_values(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Every critic's estimate, `[N, K, E]`, with batch norm in eval mode."""
        return self.nets.critics(obs, act)

    # ---------------------------------------------------------------- the update
    def actor_update_due(self) -> bool:
        return (self.updates + 1) % self.cfg.policy_delay == 0

    def update(self, batch: Batch) -> None:
        """One update of every agent on its own rows of `batch` (`[K, B, ·]`); then the
        targets' update where it is due, as each agent alone (`TD3Agent.update`)."""
        noise = self._smoothing_noise(batch.obs.shape[1])
        members = self._target_members()
        full = self.actor_update_due()
        args = (self.nets, self.scalars, self.precision, batch, noise, members)
        critic_adam = self.critic_adam.state()
        actor_adam = self.actor_adam.state() if full else None
        clip = self.value_clip
        sale = None if self.encoder_adam is None else (self.encoder, self.encoder_adam.state())
        priorities = None
        if self._compiled is not None:
            try:
                if full:
                    priorities = self._compiled.full(
                        *args, critic_adam, actor_adam, self.sums, self.taus, clip, sale
                    )
                else:
                    priorities = self._compiled.critic(*args, critic_adam, self.sums, clip, sale)
            except fast.CompileFailed as e:
                warn_once(f"{e}; the update runs eagerly")
                self._compiled = None
                self._share_engine()
        if self._compiled is None:
            if full:
                priorities = fast.full_stage(
                    *args, critic_adam, actor_adam, self.sums, self.taus, clip, sale
                )
            else:
                priorities = fast.critic_stage(*args, critic_adam, self.sums, clip, sale)
        self.priorities = priorities
        self.updates += 1
        self.target_updated = target_update_due(self.cfg, self.updates, full)
        for agent in self.agents:
            agent.updates += 1
            agent.stats.n_critic += 1
            if full:
                agent.actor_updates += 1
                agent.stats.n_actor += 1
            agent.target_updated = self.target_updated
        if self.target_updated:
            self._update_targets()

    def _update_targets(self) -> None:
        """`TD3Agent._update_targets` for all K, each with its own τ: the one place for it."""
        if self.cfg.target_update_every > 0:
            td3.update_targets(self.nets, self.scalars, self.taus)
        if self.encoders is not None:
            refresh_encoders(self.encoders)
        if self.value_clip is not None:
            self.value_clip.refresh()

    def _smoothing_noise(self, batch_size: int) -> torch.Tensor | None:
        """Each agent's draws from its own generator, as it would draw them alone."""
        if not self.smoothing:
            return None
        shape = (batch_size, self.act_dim)
        draws = [
            a.smoothing_noise(batch_size)
            if a.cfg.target_policy_noise > 0
            else torch.zeros(shape, device=self.device)
            for a in self.agents
        ]
        return torch.stack(draws)

    def _target_members(self) -> torch.Tensor | None:
        """Each agent's draw of its target critics, as it would draw them alone: `[N, K]`."""
        draws = [a.target_members() for a in self.agents]
        if all(d is None for d in draws):  # target_critics is shared: all or none draw
            return None
        return torch.stack(draws, dim=1)

    # ---------------------------------------------------------------- members
    def write_member(self, i: int) -> None:
        """Agent i's slice of every stacked tensor (networks and Adam moments) into agent i,
        so that its state_dict is the population's state of it."""
        self._copy(i, to_agent=True)

    def read_member(self, i: int) -> None:
        """Agent i's networks and Adam moments into its slice of the stacked tensors."""
        self._copy(i, to_agent=False)

    @torch.no_grad()
    def _copy(self, i: int, to_agent: bool) -> None:
        agent = self.agents[i]
        for name, net in self.networks().items():
            own = getattr(agent, name)
            mine = net.state_dict(keep_vars=True)
            for key, theirs in own.state_dict(keep_vars=True).items():
                _move(_agent_slice(net, mine[key], i), theirs, to_agent)
        adams = [
            (self.actor_adam, self.actor, agent.actor_optimizer, agent.actor_updates > 0),
            (self.critic_adam, self.critics, agent.critic_optimizer, agent.updates > 0),
        ]
        if self.encoder_adam is not None:
            adams.append(
                (self.encoder_adam, self.encoder, agent.encoder_optimizer, agent.updates > 0)
            )
        for moments, net, optimizer, stepped in adams:
            if not stepped:  # Adam has no moments before its first step
                continue
            state = fast.adam_state(optimizer)  # torch.optim.Adam's tensors, made if missing
            for j in range(len(moments.params)):
                _move(_agent_slice(net, moments.exp_avgs[j], i), state.exp_avgs[j], to_agent)
                _move(_agent_slice(net, moments.exp_avg_sqs[j], i), state.exp_avg_sqs[j], to_agent)
                _move(moments.steps[j], state.steps[j], to_agent)
        if self.value_clip is not None:
            for mine, theirs in zip(self.value_clip, agent.value_clip, strict=True):
                _move(mine[i], theirs, to_agent)


# Why a population refuses TD7's policy checkpoints (docs/td7.md, "Policy checkpoints").
POLICY_CHECKPOINTS_ALONE = (
    "policy_checkpoints trains each run alone: its members' episodes end at different "
    "steps, and each trains exactly then"
)


def _check_agents(agents: Sequence[TD3Agent]) -> None:
    """That `agents` can train as one population."""
    if len(agents) < 2:
        raise ValueError("a population has two agents or more (one trains as a TD3Agent)")
    if any(a.cfg.policy_checkpoints for a in agents):
        raise ValueError(POLICY_CHECKPOINTS_ALONE)
    if not can_share([a.cfg for a in agents]):
        raise ValueError("these agents' configs differ in more than per-agent scalars")
    if len({a.updates for a in agents}) != 1:
        raise ValueError("a population's agents must have made the same number of updates")


def _member_agents(net: nn.Module, p: torch.Tensor) -> torch.Tensor:
    """For each element of `net`'s parameter `p`, the agent that owns it, shaped to
    broadcast against `p` (member m of a K-agent ensemble belongs to agent m mod K)."""
    members, k = _members(net), net.agents
    owner = torch.arange(members, device=p.device) % k
    if p.dim() == 1:  # batch norm: member m owns features [m h, (m + 1) h)
        return owner.repeat_interleave(p.shape[0] // members)
    return owner.view(members, *[1] * (p.dim() - 1))


def _agent_slice(net: nn.Module, t: torch.Tensor, i: int) -> torch.Tensor:
    """The view of agent i's members of a stacked tensor of `net`: members i, i + K, ..."""
    if t.dim() == 0:
        return t
    members, k = _members(net), net.agents
    if t.dim() == 1:
        return t.view(members, -1)[i::k]
    return t[i::k]


def _members(net: nn.Module) -> int:
    """The members of `net`'s ensembles: an actor's or critics', or K for SALE's encoders."""
    return net.net.members if hasattr(net, "net") else net.agents


def _move(stacked: torch.Tensor, own: torch.Tensor, to_agent: bool) -> None:
    if to_agent:
        own.copy_(stacked.reshape(own.shape))
    else:
        stacked.copy_(own.reshape(stacked.shape))

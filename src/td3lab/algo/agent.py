"""The one TD3-family agent: its networks (built by `build`, as a population's are),
optimizers, noise generator and counters, the update that `td3` defines (run by `fast`
where it can), and the agent's state (its parts and their checks in `agent_state`).

Nothing here knows a preset's name: DDPG is the agent with one critic, policy delay 1 and
no target smoothing. Two config fields change how the update is computed, never what it
computes (docs/speed.md): `precision` (fp32, or bf16 autocast of the hidden layers; `auto`:
bf16 where the device multiplies bfloat16 natively) and `compile`.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch
from torch import nn

from td3lab.algo import build, fast, td3
from td3lab.algo.agent_state import (
    UpdateStats,
    check_module,
    check_optimizer,
    check_value_clip,
    load_optimizer,
    optimizer_state,
    value_clip_state,
)
from td3lab.algo.td3 import Batch
from td3lab.checks import check_generator, is_count, need
from td3lab.config import Config
from td3lab.text import warn_once

NETWORKS = ("actor", "critics", "actor_target", "critics_target")
OPTIMIZERS = ("actor_optimizer", "critic_optimizer")
# SALE's encoders (`build.Encoders`) and the trained one's optimizer, with `sale` on.
SALE_NETWORKS = ("encoder", "fixed_encoder", "fixed_encoder_target")
SALE_OPTIMIZERS = ("encoder_optimizer",)


def network_names(cfg: Config) -> tuple[str, ...]:
    """The agent's networks under `cfg`, as its state names them."""
    return NETWORKS + SALE_NETWORKS if cfg.sale else NETWORKS


def optimizer_names(cfg: Config) -> tuple[str, ...]:
    return OPTIMIZERS + SALE_OPTIMIZERS if cfg.sale else OPTIMIZERS


class TD3Agent:
    """Actor, N critics, their targets, their Adam optimizers and the update's counters."""

    def __init__(
        self,
        cfg: Config,
        obs_dim: int,
        act_dim: int,
        device: torch.device,
        precision: str | None = None,
        compile: bool | None = None,
    ) -> None:
        """`precision` and `compile` stand in for the config's where a resumed run keeps
        the arithmetic it trained with (`Trainer.open_run`), whatever `auto` picks here."""
        self.cfg = cfg
        self.device = torch.device(device)
        self.act_dim = act_dim
        nets = build.networks(cfg, obs_dim, act_dim, self.device)
        self.actor, self.critics, self.actor_target, self.critics_target = nets
        self.encoders = build.encoders(cfg, obs_dim, act_dim, self.device)
        if self.encoders is not None:
            self.encoder, self.fixed_encoder, self.fixed_encoder_target = self.encoders
            self.encoder_optimizer = torch.optim.Adam(
                self.encoder.parameters(), lr=cfg.encoder_lr, fused=True
            )
        # What the update and acting call: with SALE, wrappers on the fixed encoders.
        self.nets = build.update_networks(nets, self.encoders)
        self.network_names = network_names(cfg)
        self.optimizer_names = optimizer_names(cfg)
        self.actor_optimizer = torch.optim.Adam(
            self.actor.parameters(), lr=cfg.actor_lr, fused=True
        )
        self.critic_optimizer = torch.optim.Adam(
            self.critics.parameters(), lr=cfg.critic_lr, fused=True
        )
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(cfg.seed + 1)
        self.updates = 0
        self.actor_updates = 0
        # TD7's value clipping state (None when off), LAP's priorities of the last update's
        # batch (None when off), and whether the last update updated the targets.
        self.value_clip = build.value_clip(cfg, self.device)
        self.priorities: torch.Tensor | None = None
        self.target_updated = False
        self.has_critics = True  # False for an exported actor alone (no trained critics)
        self.stats = UpdateStats(self.device)
        # fp32 or bf16
        self.precision = fast.resolve_precision(precision or cfg.precision, self.device)
        self._act = build.acting(self.actor, cfg.network, self.device, self.acting_encoder)
        self._init_kept_policy()
        self._compiled = build.compiled(cfg.compile if compile is None else compile, self.device)
        self._minimize_critics = self._minimizer(self.critic_optimizer)
        self._minimize_actor = self._minimizer(self.actor_optimizer)
        if self.encoders is not None:
            self._minimize_encoder = self._minimizer(self.encoder_optimizer)

    def _init_kept_policy(self) -> None:
        """TD7's kept policy (policy checkpoints): copies of the modules the agent acts
        with, which `keep_policy` overwrites in place and evaluation acts with."""
        self.kept: dict[str, nn.Module] = {}
        self._act_kept = None
        if not self.cfg.policy_checkpoints:
            return
        self.kept = {name: copy.deepcopy(m) for name, m in self.policy_modules().items()}
        self.network_names += tuple(f"kept_{name}" for name in self.kept)
        encoder = self.kept.get("fixed_encoder")
        self._act_kept = build.acting(self.kept["actor"], self.cfg.network, self.device, encoder)

    def _minimizer(self, optimizer: torch.optim.Optimizer) -> td3.Minimize:
        """The eager reference's optimizer step, its backward in the forward's dtypes."""
        return fast.backward_in_forward_dtypes(td3.minimize_with(optimizer), self.precision)

    @property
    def acting_encoder(self) -> nn.Module | None:
        """The encoder the policy acts with: SALE's fixed encoder (None without SALE)."""
        return None if self.encoders is None else self.encoders.fixed_encoder

    @property
    def compiled(self) -> bool:
        """Whether the update runs as compiled graphs."""
        return self._compiled is not None

    @property
    def compile_seconds(self) -> float:
        """Wall time of the compiled stages' first calls."""
        return self._compiled.seconds if self._compiled is not None else 0.0

    @torch.no_grad()
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """Deterministic action μ(s) (with SALE μ(s, z_s(s)), the fixed encoder's z_s) for a
        batch of observations `[B, obs_dim]`."""
        return self.nets.actor(obs)

    def policy(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic action μ(s) for one observation, as a NumPy array: what acting in an
        environment asks for (through NumPy on a CPU)."""
        return self._act(obs)

    def policy_modules(self) -> dict[str, nn.Module]:
        """The modules the agent acts with: what the kept policy is a copy of (with SALE the
        fixed encoder too, as the reference keeps its checkpoint encoder)."""
        modules: dict[str, nn.Module] = {"actor": self.actor}
        if self.encoders is not None:
            modules["fixed_encoder"] = self.encoders.fixed_encoder
        return modules

    @torch.no_grad()
    def keep_policy(self) -> None:
        """Keep the current policy: the acting modules copied, in place, into the kept ones."""
        for name, module in self.policy_modules().items():
            kept = self.kept[name]
            for mine, theirs in zip(kept.state_dict().values(), module.state_dict().values(),
                                    strict=True):  # fmt: skip
                mine.copy_(theirs)

    def eval_modules(self) -> dict[str, nn.Module]:
        """The modules evaluation acts with, by their acting names: the kept policy's with
        policy checkpoints, else the acting modules themselves."""
        return dict(self.kept) if self.kept else self.policy_modules()

    def eval_policy(self, obs: np.ndarray) -> np.ndarray:
        """μ(s) of the evaluated policy, for one observation: the kept policy's with policy
        checkpoints, else `policy`'s."""
        return self._act_kept(obs) if self._act_kept is not None else self._act(obs)

    @torch.no_grad()
    def q_values(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Every critic's estimate, `[N, B]`, with batch norm in eval mode (with SALE, on
        the fixed encoder's embeddings)."""
        return self.nets.critics(obs, act)

    def actor_update_due(self) -> bool:
        """Whether the next update trains the actor and the targets (every policy_delay-th)."""
        return (self.updates + 1) % self.cfg.policy_delay == 0

    def update(self, batch: Batch) -> None:
        """One critic update and, every `policy_delay` updates, one actor update; then the
        targets' update where it is due (`target_update_due`). With LAP, `priorities` holds
        the batch's new priorities, for the buffer."""
        noise = self.smoothing_noise(batch.obs.shape[0])
        members = self.target_members()
        full = self.actor_update_due()
        priorities = None
        if self._compiled is not None:
            try:
                priorities = self._update_compiled(batch, noise, members, full)
            except fast.CompileFailed as e:
                warn_once(f"{e}; the update runs eagerly")
                self._compiled = None
        if self._compiled is None:
            priorities = self._update_eager(batch, noise, members, full)
        self.priorities = priorities
        self.updates += 1
        self.stats.n_critic += 1
        if full:
            self.actor_updates += 1
            self.stats.n_actor += 1
        self.target_updated = target_update_due(self.cfg, self.updates, full)
        if self.target_updated:
            self._update_targets()

    def _update_targets(self) -> None:
        """Everything a target update does, after the update that it follows: the one place
        for it. With `target_update_every` the targets' soft update (rate τ; τ = 1 copies)
        is made here; without, it is already made inside the actor update (the same graph).
        Then SALE's encoder refresh (`refresh_encoders`), and TD7's value clipping range
        becomes the running max and min of the targets."""
        if self.cfg.target_update_every > 0:
            td3.update_targets(self.nets, self.cfg)
        if self.encoders is not None:
            refresh_encoders(self.encoders)
        if self.value_clip is not None:
            self.value_clip.refresh()

    def _update_eager(
        self, batch: Batch, noise: torch.Tensor | None, members: torch.Tensor | None, full: bool
    ) -> torch.Tensor | None:
        sums = self.stats.sums
        with fast.autocast(self.precision, self.device):
            if self.encoders is not None:
                encoder_loss = td3.update_encoder(self.encoder, batch, self._minimize_encoder)
                with torch.no_grad():
                    sums[4] += encoder_loss
            stats, priorities = td3.update_critics(
                self.nets, self.cfg, batch, noise, self._minimize_critics, members,
                self.value_clip,
            )  # fmt: skip
            with torch.no_grad():
                sums[:3] += stats
            if full:
                loss = td3.update_actor_and_targets(
                    self.nets, self.cfg, batch.obs, self._minimize_actor
                )
                with torch.no_grad():
                    sums[3] += loss
        return priorities

    def _update_compiled(
        self, batch: Batch, noise: torch.Tensor | None, members: torch.Tensor | None, full: bool
    ) -> torch.Tensor | None:
        compiled, sums = self._compiled, self.stats.sums
        critic_adam = fast.adam_state(self.critic_optimizer)
        args = (self.nets, self.cfg, self.precision, batch, noise, members, critic_adam)
        sale = None
        if self.encoders is not None:
            sale = (self.encoder, fast.adam_state(self.encoder_optimizer))
        if full:
            actor_adam = fast.adam_state(self.actor_optimizer)
            return compiled.full(*args, actor_adam, sums, None, self.value_clip, sale)
        return compiled.critic(*args, sums, self.value_clip, sale)

    def smoothing_noise(self, batch_size: int) -> torch.Tensor | None:
        """Standard normal draws for the target smoothing, drawn eagerly from the agent's
        generator so that every mode consumes the same random stream."""
        if self.cfg.target_policy_noise <= 0:
            return None
        shape = (batch_size, self.act_dim)
        return torch.randn(shape, device=self.device, generator=self.generator)

    def target_members(self) -> torch.Tensor | None:
        """Which target critics this update's target takes the min over: `target_critics` of
        the N, drawn without replacement from the agent's generator after the smoothing
        noise (REDQ's in-target minimisation); None, drawing nothing, when it is all N."""
        n, m = self.cfg.n_critics, self.cfg.target_critics
        if m >= n:
            return None
        drawn = torch.randperm(n, device=self.device, generator=self.generator)[:m]
        return torch.zeros(n, dtype=torch.bool, device=self.device).index_fill_(0, drawn, True)

    def networks(self) -> dict[str, nn.Module]:
        """Every network of the agent's state, the kept policy's as `kept_NAME`."""
        nets = {name: getattr(self, name) for name in network_names(self.cfg)}
        return nets | {f"kept_{name}": m for name, m in self.kept.items()}

    # ---------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Any]:
        """Everything the agent needs to go on as if never stopped: tensors, and JSON values."""
        clip = {} if self.value_clip is None else {"value_clip": value_clip_state(self.value_clip)}
        return {
            **{name: dict(net.state_dict()) for name, net in self.networks().items()},
            **{name: optimizer_state(getattr(self, name)) for name in self.optimizer_names},
            "generator": self.generator.get_state(),
            "updates": self.updates,
            "actor_updates": self.actor_updates,
            "stats": self.stats.state_dict(),
            **clip,
        }

    def check_state_dict(
        self,
        state: Any,
        networks: tuple[str, ...] | None = None,
        updates: int | None = None,
    ) -> None:
        """`state` against this agent: names, shapes, dtypes, finite values, plain Adam with
        this config's settings, generator states it can take, counters that agree with each
        other and, given `updates`, with the loop's. A StateError names the first value
        that is wrong. `networks` alone: a policy file's (no optimizers or counters); None:
        every network (`network_names`, the kept policy's included)."""
        networks = self.network_names if networks is None else networks
        whole = networks == self.network_names
        expected = set(networks) | (
            {*self.optimizer_names, "generator", "updates", "actor_updates", "stats"}
            if whole
            else set()
        )
        if whole and self.value_clip is not None:
            expected.add("value_clip")
        need(isinstance(state, dict), "no agent state")
        wrong = sorted(set(state) ^ expected)
        need(not wrong, f"agent state has the parts {wrong} wrong")
        modules = self.networks()
        for name in networks:
            check_module(modules[name], state[name], name)
        if whole:
            expected_updates, updates = updates, state["updates"]
            actor_updates = state["actor_updates"]
            need(is_count(updates), f"updates {updates!r} is not a count")
            need(
                expected_updates is None or updates == expected_updates,
                f"updates {updates} should be {expected_updates} at this step",
            )
            need(
                is_count(actor_updates) and actor_updates == updates // self.cfg.policy_delay,
                f"actor_updates {actor_updates!r} should be {updates // self.cfg.policy_delay}"
                f" after {updates} updates",
            )
            check_generator(state["generator"], self.generator, "agent generator")
            # One optimizer step per critic update (and the encoder's, with SALE); per actor
            # update for the actor's.
            steps_of = {
                "actor_optimizer": actor_updates,
                "critic_optimizer": updates,
                "encoder_optimizer": updates,
            }
            for name in self.optimizer_names:
                steps = steps_of[name]
                check_optimizer(getattr(self, name), state[name], name, steps)
            self.stats.check(state["stats"], updates, actor_updates, self.cfg)
            if self.value_clip is not None:
                targets = target_updates(self.cfg, updates)
                check_value_clip(state["value_clip"], self.value_clip, targets, updates)

    def load_state_dict(
        self,
        state: dict[str, Any],
        networks: tuple[str, ...] | None = None,
        check: bool = True,
    ) -> None:
        """Load `state`, checked first (`check_state_dict`) unless the caller has."""
        networks = self.network_names if networks is None else networks
        if check:
            self.check_state_dict(state, networks)
        whole = networks == self.network_names
        modules = self.networks()
        for name in networks:
            modules[name].load_state_dict(state[name])
        if whole:
            for name in self.optimizer_names:
                load_optimizer(getattr(self, name), state[name])
            self.generator.set_state(state["generator"])
            self.updates, self.actor_updates = state["updates"], state["actor_updates"]
            self.stats.load_state_dict(state["stats"])
            if self.value_clip is not None:
                for name, t in state["value_clip"].items():
                    getattr(self.value_clip, name).copy_(t)


def target_update_due(cfg: Config, updates: int, full: bool) -> bool:
    """Whether the update that brought the count to `updates` (an actor update if `full`)
    updates the targets: every `target_update_every`-th update, or every actor update."""
    every = cfg.target_update_every
    return updates % every == 0 if every > 0 else full


def target_updates(cfg: Config, updates: int) -> int:
    """How many target updates `updates` updates have made."""
    every = cfg.target_update_every
    return updates // every if every > 0 else updates // cfg.policy_delay


def refresh_encoders(encs: build.Encoders) -> None:
    """SALE's encoder refresh at a target update, in the reference's order: the fixed target
    encoder takes the fixed encoder's weights, then the fixed encoder the trained one's. In
    place: acting's views and the compiled graphs read these tensors."""
    with torch.no_grad():
        for t, f, e in zip(
            encs.fixed_encoder_target.parameters(),
            encs.fixed_encoder.parameters(),
            encs.encoder.parameters(),
            strict=True,
        ):
            t.copy_(f)
            f.copy_(e)

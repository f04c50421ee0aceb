"""The one TD3-family agent: its networks, optimizers, noise generator and counters, the
update that `td3` defines (run by `fast` where it can), and the agent's state.

Nothing here knows a preset's name: DDPG is the agent with one critic, policy delay 1 and
no target smoothing. Two config fields change how the update is computed, never what it
computes (docs/speed.md): `precision` (fp32, or bf16 autocast of the hidden layers; `auto`:
bf16 where the device multiplies bfloat16 natively) and `compile`.
"""

from __future__ import annotations

import copy
import json
from typing import Any

import numpy as np
import torch
from torch import nn

from td3lab.algo import fast, td3
from td3lab.algo.networks import Actor, Critics, policy_layers
from td3lab.algo.td3 import Batch
from td3lab.checks import check_generator, is_count, need
from td3lab.config import Config
from td3lab.text import warn_once

NETWORKS = ("actor", "critics", "actor_target", "critics_target")
OPTIMIZERS = ("actor_optimizer", "critic_optimizer")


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
        self.actor = Actor(obs_dim, act_dim, cfg.network).to(device)
        self.critics = Critics(cfg.n_critics, obs_dim, act_dim, cfg.network).to(device)
        self.actor_target = copy.deepcopy(self.actor)
        self.critics_target = copy.deepcopy(self.critics)
        for net in (self.actor_target, self.critics_target):
            net.requires_grad_(False)
        # Every network stays in eval mode: the update asks for batch statistics explicitly.
        for net in self.networks().values():
            net.eval()
        self.nets = td3.Networks(self.actor, self.critics, self.actor_target, self.critics_target)
        self.actor_optimizer = torch.optim.Adam(
            self.actor.parameters(), lr=cfg.actor_lr, fused=True
        )
        self.critic_optimizer = torch.optim.Adam(
            self.critics.parameters(), lr=cfg.critic_lr, fused=True
        )
        self.generator = torch.Generator(device=device)
        self.generator.manual_seed(cfg.seed + 1)
        self.updates = 0
        self.actor_updates = 0
        self.has_critics = True  # False for an exported actor alone (no trained critics)
        self.stats = UpdateStats(self.device)
        # fp32 or bf16
        self.precision = fast.resolve_precision(precision or cfg.precision, self.device)
        self._layers = policy_layers(self.actor)
        self._act = fast.acting(self._layers, cfg.network, self.device)
        self._compiled: fast.Compiled | None = None
        compile = cfg.compile if compile is None else compile
        if compile:
            reason = fast.compiler_missing(self.device)
            if reason is None:
                self._compiled = fast.Compiled(self.device)
            else:
                warn_once(f"compile=true but {reason}; the update runs eagerly")
        self._minimize_critics = fast.backward_in_forward_dtypes(
            td3.minimize_with(self.critic_optimizer), self.precision
        )
        self._minimize_actor = fast.backward_in_forward_dtypes(
            td3.minimize_with(self.actor_optimizer), self.precision
        )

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
        """Deterministic action μ(s) for a batch of observations `[B, obs_dim]`."""
        return self.actor(obs)

    def policy(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic action μ(s) for one observation, as a NumPy array: what acting in an
        environment asks for (through NumPy on a CPU)."""
        return self._act(obs)

    @torch.no_grad()
    def q_values(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Every critic's estimate, `[N, B]`, with batch norm in eval mode."""
        return self.critics(obs, act)

    def actor_update_due(self) -> bool:
        """Whether the next update trains the actor and the targets (every policy_delay-th)."""
        return (self.updates + 1) % self.cfg.policy_delay == 0

    def update(self, batch: Batch) -> None:
        """One critic update and, every `policy_delay` updates, one actor and target update."""
        noise = self.smoothing_noise(batch.obs.shape[0])
        members = self.target_members()
        full = self.actor_update_due()
        if self._compiled is not None:
            try:
                self._update_compiled(batch, noise, members, full)
            except fast.CompileFailed as e:
                warn_once(f"{e}; the update runs eagerly")
                self._compiled = None
        if self._compiled is None:
            self._update_eager(batch, noise, members, full)
        self.updates += 1
        self.stats.n_critic += 1
        if full:
            self.actor_updates += 1
            self.stats.n_actor += 1

    def _update_eager(
        self, batch: Batch, noise: torch.Tensor | None, members: torch.Tensor | None, full: bool
    ) -> None:
        sums = self.stats.sums
        with fast.autocast(self.precision, self.device):
            stats = td3.update_critics(
                self.nets, self.cfg, batch, noise, self._minimize_critics, members
            )
            with torch.no_grad():
                sums[:3] += stats
            if full:
                loss = td3.update_actor_and_targets(
                    self.nets, self.cfg, batch.obs, self._minimize_actor
                )
                with torch.no_grad():
                    sums[3] += loss

    def _update_compiled(
        self, batch: Batch, noise: torch.Tensor | None, members: torch.Tensor | None, full: bool
    ) -> None:
        compiled, sums = self._compiled, self.stats.sums
        critic_adam = fast.adam_state(self.critic_optimizer)
        if full:
            actor_adam = fast.adam_state(self.actor_optimizer)
            compiled.full(
                self.nets,
                self.cfg,
                self.precision,
                batch,
                noise,
                members,
                critic_adam,
                actor_adam,
                sums,
            )
        else:
            compiled.critic(
                self.nets, self.cfg, self.precision, batch, noise, members, critic_adam, sums
            )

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
        return {name: getattr(self, name) for name in NETWORKS}

    # ---------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Any]:
        """Everything the agent needs to go on as if never stopped: tensors, and JSON values."""
        return {
            **{name: dict(net.state_dict()) for name, net in self.networks().items()},
            **{name: _optimizer_state(getattr(self, name)) for name in OPTIMIZERS},
            "generator": self.generator.get_state(),
            "updates": self.updates,
            "actor_updates": self.actor_updates,
            "stats": self.stats.state_dict(),
        }

    def check_state_dict(
        self,
        state: Any,
        networks: tuple[str, ...] = NETWORKS,
        updates: int | None = None,
    ) -> None:
        """`state` against this agent: names, shapes, dtypes, finite values, plain Adam with
        this config's settings, generator states it can take, counters that agree with each
        other and, given `updates`, with the loop's. A StateError names the first value
        that is wrong. `networks` alone: a policy file's (no optimizers or counters)."""
        whole = networks == NETWORKS
        expected = set(networks) | (
            {*OPTIMIZERS, "generator", "updates", "actor_updates", "stats"} if whole else set()
        )
        need(isinstance(state, dict), "no agent state")
        wrong = sorted(set(state) ^ expected)
        need(not wrong, f"agent state has the parts {wrong} wrong")
        for name in networks:
            check_module(getattr(self, name), state[name], name)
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
            # One optimizer step per critic update; per actor update for the actor's.
            for name, steps in (
                ("actor_optimizer", actor_updates),
                ("critic_optimizer", updates),
            ):
                _check_optimizer(getattr(self, name), state[name], name, steps)
            self.stats.check(state["stats"], updates, actor_updates, self.cfg)

    def load_state_dict(
        self,
        state: dict[str, Any],
        networks: tuple[str, ...] = NETWORKS,
        check: bool = True,
    ) -> None:
        """Load `state`, checked first (`check_state_dict`) unless the caller has."""
        if check:
            self.check_state_dict(state, networks)
        whole = networks == NETWORKS
        for name in networks:
            getattr(self, name).load_state_dict(state[name])
        if whole:
            for name in OPTIMIZERS:
                _load_optimizer(getattr(self, name), state[name])
            self.generator.set_state(state["generator"])
            self.updates, self.actor_updates = state["updates"], state["actor_updates"]
            self.stats.load_state_dict(state["stats"])


class UpdateStats:
    """Sums of update statistics kept on the device, read once per `log_every` updates,
    so that the update itself never waits for a `.item()`."""

    FIELDS = ("critic_loss", "q_mean", "critic_disagreement", "actor_loss")

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.sums = torch.zeros(len(self.FIELDS), device=self.device, dtype=torch.float64)
        self.reset()

    def reset(self) -> None:
        # In place: in a population, `sums` is the agent's row of the population's sums.
        self.sums.zero_()
        self.n_critic = 0
        self.n_actor = 0

    def read(self, n_critics: int) -> dict[str, float | None]:
        s = self.sums.tolist()
        nc, na = max(self.n_critic, 1), self.n_actor
        out = {
            "critic_loss": s[0] / nc,
            "actor_loss": s[3] / na if na else None,
            "q_mean": s[1] / nc,
            "critic_disagreement": s[2] / nc if n_critics > 1 else None,
        }
        self.reset()
        return out

    def state_dict(self) -> dict[str, Any]:
        return {"sums": self.sums, "n_critic": self.n_critic, "n_actor": self.n_actor}

    def check(self, state: Any, updates: int, actor_updates: int, cfg: Config) -> None:
        """The counts are those since the last train row, by the log_every schedule."""
        logged = updates // cfg.log_every * cfg.log_every
        want = (updates - logged, actor_updates - logged // cfg.policy_delay)
        need(isinstance(state, dict) and set(state) == {"sums", "n_critic", "n_actor"},
              "update statistics are not td3lab's")  # fmt: skip
        got = (state["n_critic"], state["n_actor"])
        need(all(is_count(x) for x in got) and got == want,
              f"update statistics count {list(got)}, not {list(want)}")  # fmt: skip
        _check_tensor(state["sums"], self.sums, "update statistics")

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.sums.copy_(state["sums"])
        self.n_critic, self.n_actor = state["n_critic"], state["n_actor"]


def _check_tensor(value: Any, like: torch.Tensor, what: str, shape: Any = None) -> None:
    shape = tuple(like.shape) if shape is None else tuple(shape)
    need(isinstance(value, torch.Tensor), f"{what} is not a tensor")
    need(
        tuple(value.shape) == shape and value.dtype == like.dtype,
        f"{what} has shape {tuple(value.shape)} {value.dtype}, not {shape} {like.dtype}",
    )
    need(
        not value.is_floating_point() or bool(torch.isfinite(value).all()),
        f"{what} holds NaN or infinite values",
    )


def check_module(module: nn.Module, state: Any, what: str) -> None:
    """A module's state dict against the module: the same names, shapes and dtypes, finite."""
    expected = module.state_dict()
    need(isinstance(state, dict), f"{what} holds no tensors")
    missing, unexpected = (
        sorted(set(expected) - set(state)),
        sorted(set(state) - set(expected)),
    )
    need(
        not missing and not unexpected,
        f"{what} does not match this network spec (missing {missing[:3]}, "
        f"unexpected {unexpected[:3]})",
    )
    for key, like in expected.items():
        _check_tensor(state[key], like, f"{what}.{key}")


def _optimizer_state(optimizer: torch.optim.Optimizer) -> dict[str, Any]:
    """torch's optimizer state dict with string keys: {"param_groups": [...], "0": {...}}."""
    sd = optimizer.state_dict()
    groups = json.loads(json.dumps(sd["param_groups"]))
    return {"param_groups": groups, **{str(i): dict(s) for i, s in sd["state"].items()}}


def _check_optimizer(optimizer: torch.optim.Adam, state: Any, what: str, steps: int) -> None:
    """Plain Adam with this config's lr, betas and eps, and, once it has taken its `steps`
    steps, a moment per parameter: every parameter's step count `steps`, second moments
    non-negative; keys a torch version adds or drops aside."""
    need(
        isinstance(state, dict) and "param_groups" in state,
        f"{what} is not Adam's state",
    )
    fresh = json.loads(json.dumps(optimizer.state_dict()["param_groups"]))
    saved = state["param_groups"]
    need(
        isinstance(saved, list)
        and len(saved) == len(fresh)
        and all(isinstance(g, dict) for g in saved),
        f"{what} groups are not Adam's",
    )
    plain = not any(g.get("amsgrad") or g.get("maximize") or g.get("weight_decay") for g in saved)
    need(plain, f"{what} is not plain Adam")
    for g, f in zip(saved, fresh, strict=True):
        for key in ("lr", "betas", "eps"):
            need(g.get(key) == f[key], f"{what} {key} does not match this config")
    params = [p for g in optimizer.param_groups for p in g["params"]]
    indices = {str(i) for i in range(len(params))} if steps > 0 else set()
    need(
        set(state) - {"param_groups"} == indices,
        f"{what} has the wrong parameters' moments",
    )
    step = torch.zeros((), dtype=torch.float32)
    # torch counts steps in a float32 tensor, one `+= 1` per step: exact up to 2**24, where
    # adding 1 rounds back and the count stays.
    count = float(min(steps, 2**24))
    for i in sorted(indices, key=int):
        moments = state[i]
        need(isinstance(moments, dict) and set(moments) == {"step", "exp_avg", "exp_avg_sq"},
              f"{what} parameter {i} is not Adam's")  # fmt: skip
        p = params[int(i)]
        _check_tensor(moments["step"], step, f"{what}.{i}.step")
        need(
            float(moments["step"]) == count,
            f"{what}.{i}.step is {float(moments['step'])!r}, not the {steps} steps taken",
        )
        for field in ("exp_avg", "exp_avg_sq"):
            _check_tensor(moments[field], p.detach().float(), f"{what}.{i}.{field}")
        need(
            bool((moments["exp_avg_sq"] >= 0).all()),
            f"{what}.{i}.exp_avg_sq holds negative values (a mean of squares)",
        )


def _load_optimizer(optimizer: torch.optim.Optimizer, state: dict[str, Any]) -> None:
    """The moments and step counts into `optimizer`, under the optimizer's own settings."""
    moments = {int(i): s for i, s in state.items() if i != "param_groups"}
    groups = optimizer.state_dict()["param_groups"]
    optimizer.load_state_dict({"state": moments, "param_groups": groups})

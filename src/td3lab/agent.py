"""The one TD3-family agent: N critics, policy delay, target smoothing, all config values.

DDPG is this agent with one critic, policy delay 1 and no target smoothing, as in
Stable-Baselines3. Nothing here knows a preset's name.

Two config fields change how the update is computed, never what it computes
(docs/speed.md has the measurements):

- `precision`: `fp32`, or `bf16`: the hidden layers' matrix products run under a bfloat16
  autocast; weights, gradients, Adam's state, the networks' output layers, the targets and
  the losses stay float32. `auto` (the default) is bf16 where the device multiplies
  bfloat16 matrices natively, else fp32: `TD3Agent.precision` says which.
- `compile`: the update has two forms, a critic step and a critic step followed by the
  actor and target step; each is one function, from the batch to the new weights (losses,
  gradients, Adam, soft update, logged statistics), that `torch.compile` turns into one
  graph. Where no compiler is found, or compiling fails, the update runs eagerly after one
  warning line.

The random target-smoothing noise is drawn eagerly from the agent's generator before each
stage, so every mode consumes the same random stream.
"""

from __future__ import annotations

import contextlib
import copy
import itertools
import sys
import time
import types
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn

from td3lab.buffer import Batch
from td3lab.config import Config
from td3lab.networks import Actor, Critics, NumpyPolicy


class TD3Agent:
    """Actor, N critics, their targets, and their Adam optimizers."""

    def __init__(self, cfg: Config, obs_dim: int, act_dim: int, device: torch.device) -> None:
        if torch.device(device).type == "cpu":
            # Flush denormals to zero. Adam's first moment of a weight whose gradient is
            # exactly zero (a dead ReLU unit) decays by β1 each step into the denormal
            # range, where x86 arithmetic is ~100x slower: measured in training, Adam's
            # step went from 0.13 ms to 1.4 ms. Set here, before the first parallel torch
            # operation of a run, so that PyTorch's worker threads inherit it.
            torch.set_flush_denormal(True)
        self.cfg = cfg
        self.device = device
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
        self.stats = UpdateStats(device)
        # Acting on a CPU goes through NumPy views of the actor (see `policy`).
        self._numpy_policy = NumpyPolicy(self.actor) if torch.device(device).type == "cpu" else None
        self.precision = resolve_precision(cfg.precision, device)  # fp32 or bf16
        self.compiled = False  # True once the update runs as compiled graphs
        self.compile_seconds = 0.0  # wall time of the compiled stages' first calls
        self._critic_step: Callable[..., Any] = self._critics_update
        self._full_step: Callable[..., Any] = self._full_update
        if cfg.compile:
            self._compile()

    @torch.no_grad()
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """Deterministic action μ(s) for a batch of observations `[B, obs_dim]`."""
        return self.actor(obs)

    def policy(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic action μ(s) for one observation, as a NumPy array: what acting in an
        environment asks for. On a CPU it is computed in NumPy (see `NumpyPolicy`: a third
        of the time of `act` for one observation); elsewhere it is `act`."""
        if self._numpy_policy is None:
            obs_t = torch.as_tensor(obs, dtype=torch.float32, device=self.device).unsqueeze(0)
            return self.act(obs_t)[0].cpu().numpy()
        return self._numpy_policy(obs)

    @torch.no_grad()
    def q_values(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Every critic's estimate, `[N, B]`, with batch norm in eval mode."""
        return self.critics(obs, act)

    @torch.no_grad()
    def target(
        self, rewards: torch.Tensor, next_obs: torch.Tensor, terminated: torch.Tensor
    ) -> torch.Tensor:
        """y = r + γ (1 − terminated) min_i Q'_i(s', clip(μ'(s') + clip(ε, −c, c), −1, 1)).

        In float32, like `act` and `q_values`; the update computes it at its precision."""
        noise = self._noise(next_obs.shape[0])
        return self._target(rewards, next_obs, terminated, noise, mixed=False)

    def update(self, batch: Batch) -> None:
        """One critic update and, every `policy_delay` updates, one actor and target update."""
        noise = self._noise(batch.obs.shape[0])
        critic_adam = adam_state(self.critic_optimizer, self.compiled)
        self.updates += 1
        if self.updates % self.cfg.policy_delay != 0:
            self._critic_step(batch, noise, critic_adam, self.stats.sums)
        else:
            actor_adam = adam_state(self.actor_optimizer, self.compiled)
            self._full_step(batch, noise, critic_adam, actor_adam, self.stats.sums)
            self.actor_updates += 1
            self.stats.n_actor += 1
        self.stats.n_critic += 1

    def networks(self) -> dict[str, nn.Module]:
        return {
            "actor": self.actor,
            "critics": self.critics,
            "actor_target": self.actor_target,
            "critics_target": self.critics_target,
        }

    # ------------------------------------------------------------ the update's two forms
    # A critic step, and a critic step followed by the actor and target step: each is one
    # function, from the batch to the new weights, that torch.compile makes one graph of.
    def _critics_update(
        self, batch: Batch, noise: torch.Tensor | None, adam: AdamState, sums: torch.Tensor
    ) -> None:
        grads, stats = self._critic_grads(*batch, noise)
        adam_step(adam, grads)
        with torch.no_grad():
            sums[:3] += stats

    def _full_update(
        self,
        batch: Batch,
        noise: torch.Tensor | None,
        critic_adam: AdamState,
        actor_adam: AdamState,
        sums: torch.Tensor,
    ) -> None:
        self._critics_update(batch, noise, critic_adam, sums)
        grads, actor_loss = self._actor_grads(batch.obs)
        adam_step(actor_adam, grads)
        with torch.no_grad():
            sums[3] += actor_loss
        # Targets: Polyak average of the weights, copy of the batch-norm statistics.
        soft_update(self.actor_target, self.actor, self.cfg.tau)
        soft_update(self.critics_target, self.critics, self.cfg.tau)

    def _critic_grads(
        self,
        obs: torch.Tensor,
        actions: torch.Tensor,
        rewards: torch.Tensor,
        next_obs: torch.Tensor,
        terminated: torch.Tensor,
        noise: torch.Tensor | None,
    ) -> tuple[tuple[torch.Tensor, ...], torch.Tensor]:
        """Gradients of the critic loss, and (loss, mean Q, critic disagreement)."""
        # Target: smoothed target action, min over all target critics, no bootstrap past a terminal.
        with torch.no_grad():
            y = self._target(rewards, next_obs, terminated, noise)

        # Critics: sum over critics of each one's mean squared error to y (batch norm trains).
        with self._autocast():
            q = self.critics(obs, actions, batch_stats=True)
        critic_loss = ((q - y) ** 2).mean(dim=1).sum()
        grads = torch.autograd.grad(critic_loss, list(self.critics.parameters()))

        q = q.detach()
        disagreement = q.std(dim=0).mean() if q.shape[0] > 1 else torch.zeros_like(q[0, 0])
        return grads, torch.stack([critic_loss.detach(), q.mean(), disagreement])

    def _actor_grads(self, obs: torch.Tensor) -> tuple[tuple[torch.Tensor, ...], torch.Tensor]:
        """Gradients of the actor loss, and the loss."""
        # Actor: maximise Q_1(s, μ(s)); the critic is only differentiated through, not trained.
        with self._autocast():
            action = self.actor(obs, batch_stats=True)
            q1 = self.critics.q1(obs, action, detach_params=True, batch_stats=False)
        actor_loss = -q1.mean()
        grads = torch.autograd.grad(actor_loss, list(self.actor.parameters()))
        return grads, actor_loss.detach()

    def _target(
        self,
        rewards: torch.Tensor,
        next_obs: torch.Tensor,
        terminated: torch.Tensor,
        noise: torch.Tensor | None,
        mixed: bool = True,
    ) -> torch.Tensor:
        cfg = self.cfg
        with self._autocast() if mixed else contextlib.nullcontext():
            next_actions = self.actor_target(next_obs)
            if noise is not None:
                noise = (noise * cfg.target_policy_noise).clamp(
                    -cfg.target_noise_clip, cfg.target_noise_clip
                )
                next_actions = (next_actions + noise).clamp(-1.0, 1.0)
            target_q = self.critics_target(next_obs, next_actions).min(dim=0).values
        return rewards + cfg.gamma * (1.0 - terminated) * target_q

    def _noise(self, batch_size: int) -> torch.Tensor | None:
        """Standard normal draws for the target smoothing (scaled and clipped in `_target`)."""
        if self.cfg.target_policy_noise <= 0:
            return None
        shape = (batch_size, self.act_dim)
        return torch.randn(shape, device=self.device, generator=self.generator)

    def _autocast(self) -> contextlib.AbstractContextManager:
        if self.precision == "bf16":
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    # ------------------------------------------------------------ torch.compile
    def _compile(self) -> None:
        reason = compiler_missing(self.device)
        if reason is not None:
            warn_once(f"compile=true but {reason}; the update runs eagerly")
            return
        # Trace torch.autograd.grad into the graph, so that each stage is one graph.
        if hasattr(torch._dynamo.config, "trace_autograd_ops"):
            torch._dynamo.config.trace_autograd_ops = True
        self.compiled = True
        self._critic_step = self._first_call("_critic_step", self._critics_update)
        self._full_step = self._first_call("_full_step", self._full_update)

    def _first_call(self, name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        """Compile `fn` on its first call, timing it into `compile_seconds`; if compiling
        fails, warn once and run the whole update eagerly from then on."""
        options = compile_options(self.device)
        compiled = torch.compile(own_code(fn), dynamic=False, options=options)

        def first(*args: Any) -> Any:
            start = time.perf_counter()
            try:
                out = compiled(*args)
            except Exception as e:  # noqa: BLE001 - any compiler failure means: run eagerly
                first_line = (str(e).strip().splitlines() or [type(e).__name__])[0][:200]
                warn_once(f"torch.compile failed ({first_line}); the update runs eagerly")
                self.compiled = False
                self._critic_step, self._full_step = self._critics_update, self._full_update
                return fn(*args)
            self.compile_seconds += time.perf_counter() - start
            setattr(self, name, compiled)
            return out

        return first


def compile_options(device: torch.device) -> dict[str, Any]:
    """torch.compile's options for the update's stages (a new dict each time: torch.compile
    pops `guard_filter_fn` out of the one it is given). docs/speed.md has the figures.

    - Dynamo's guards on the agent's own modules (~600 a stage: their attributes, dicts,
      hooks and parameters) are dropped: nothing changes them once an agent is built, and
      checking them took ~10% of an update. The guards on the rest (tensor shapes, config
      values, grad mode, autocast) stay, so a batch of another size still compiles anew.
      `own_code` keeps agents from sharing graphs without them. (Kept where this torch
      predates the filter.)
    - Inductor's size asserts on the graph's inputs go: they re-check on every call shapes
      that the guards check or that nothing changes.
    - On a CPU the graph's wrapper, which calls its ~40 kernels and products, is C++ rather
      than Python; measured on a CPU only, so a GPU keeps Inductor's default.
    """
    options: dict[str, Any] = {"size_asserts": False}
    skip_module_guards = getattr(torch.compiler, "skip_guard_on_all_nn_modules_unsafe", None)
    if skip_module_guards is not None:
        options["guard_filter_fn"] = skip_module_guards
    if device.type == "cpu":
        options["cpp_wrapper"] = True
    return options


_agents = itertools.count()


def own_code(method: types.MethodType) -> types.MethodType:
    """The bound method `method` with a code object of its own.

    torch.compile keeps compiled graphs, and the guards that choose between them, per code
    object: one per agent means that an agent's update never runs a graph compiled for
    another agent, whatever their networks, which is what lets `compile_options` drop the
    guards on the agent's own modules."""
    func = method.__func__
    code = func.__code__.replace(co_qualname=f"{func.__qualname__}[{next(_agents)}]")
    copied = types.FunctionType(
        code, func.__globals__, func.__name__, func.__defaults__, func.__closure__
    )
    return types.MethodType(copied, method.__self__)


def resolve_precision(precision: str, device: torch.device) -> str:
    """`auto` is bf16 where `device` has native bfloat16 matrix units, else fp32."""
    if precision != "auto":
        return precision
    return "bf16" if native_bf16(device) else "fp32"


def native_bf16(device: torch.device) -> bool:
    """Whether bfloat16 matrix products run in hardware here (not emulated, hence faster
    than float32): AMX or AVX512-BF16 on a CPU, compute capability 8.0+ on a GPU."""
    if device.type == "cuda":
        return torch.cuda.get_device_capability(device)[0] >= 8
    if device.type != "cpu":
        return False
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return bool({"amx_bf16", "avx512_bf16"} & set(line.split()))
    except OSError:
        pass
    return False


def compiler_missing(device: torch.device) -> str | None:
    """Why torch.compile cannot work on `device` here, or None if it should."""
    try:
        if device.type == "cuda":
            from torch.utils._triton import has_triton

            return None if has_triton() else "Triton is not installed"
        from torch._inductor.cpp_builder import get_cpp_compiler

        get_cpp_compiler()
    except Exception:  # noqa: BLE001 - no compiler, or no inductor at all
        return "no C++ compiler was found (set CXX or install g++)"
    return None


_warned: set[str] = set()


def warn_once(message: str) -> None:
    """One line on stderr, once per process and message."""
    if message not in _warned:
        _warned.add(message)
        print(f"td3lab: warning: {message}", file=sys.stderr, flush=True)


class AdamState(NamedTuple):
    """One Adam optimizer's tensors for one step, passed to the update as arguments."""

    params: list[torch.Tensor]
    exp_avgs: list[torch.Tensor]
    exp_avg_sqs: list[torch.Tensor]
    steps: list[torch.Tensor]
    lr: float
    betas: tuple[float, float]
    eps: float
    # For a compiled step: this step's lr / (1 − β1^t) and √(1 − β2^t), computed before the
    # step as a tensor, so that the graph neither recompiles for a new t nor recomputes powers
    # per element. None for an eager step, where torch's fused kernel computes them.
    corrections: torch.Tensor | None


def adam_state(optimizer: torch.optim.Adam, compiled: bool) -> AdamState:
    """The tensors of torch.optim.Adam's own state (created as Adam creates them where
    missing), so that checkpoints save and load the optimizer as before. Plain Adam only
    (no amsgrad, maximize or weight decay): `TD3Agent` builds it so, and
    `trainer.check_state` refuses a checkpoint that asks for anything else."""
    (group,) = optimizer.param_groups
    params = group["params"]
    for p in params:
        state = optimizer.state[p]
        if not state:
            state["step"] = torch.zeros((), dtype=torch.float32, device=p.device)
            state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
    states = [optimizer.state[p] for p in params]
    beta1, beta2 = group["betas"]
    corrections = None
    if compiled:
        t = float(states[0]["step"]) + 1
        corrections = torch.tensor(
            [group["lr"] / (1 - beta1**t), (1 - beta2**t) ** 0.5], device=params[0].device
        )
    return AdamState(
        params,
        [s["exp_avg"] for s in states],
        [s["exp_avg_sq"] for s in states],
        [s["step"] for s in states],
        group["lr"],
        (beta1, beta2),
        group["eps"],
        corrections,
    )


@torch.no_grad()
def adam_step(adam: AdamState, grads: tuple[torch.Tensor, ...]) -> None:
    """One step of torch.optim.Adam given the gradients instead of reading `.grad`.

    Eagerly it is torch's fused Adam kernel itself, without the ~130 µs of Python of
    `optimizer.step()`. Under torch.compile it is the same arithmetic written out, which
    Inductor fuses with the gradients' float32 casts, in the update's graph."""
    beta1, beta2 = adam.betas
    torch._foreach_add_(adam.steps, 1)
    if not torch.compiler.is_compiling():
        torch._fused_adam_(
            adam.params, list(grads), adam.exp_avgs, adam.exp_avg_sqs, [], adam.steps,
            amsgrad=False, lr=adam.lr, beta1=beta1, beta2=beta2, weight_decay=0.0,
            eps=adam.eps, maximize=False, grad_scale=None, found_inf=None,
        )  # fmt: skip
        return
    step_size, bias_correction2_sqrt = adam.corrections[0], adam.corrections[1]
    for p, g, m, v in zip(adam.params, grads, adam.exp_avgs, adam.exp_avg_sqs, strict=True):
        m.lerp_(g, 1 - beta1)
        v.mul_(beta2).addcmul_(g, g, value=1 - beta2)
        p.sub_(step_size * m / (v.sqrt() / bias_correction2_sqrt + adam.eps))


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """θ' ← τθ + (1 − τ)θ' for parameters; buffers (running statistics) are copied."""
    torch._foreach_lerp_(list(target.parameters()), list(source.parameters()), tau)
    for t, s in zip(target.buffers(), source.buffers(), strict=True):
        t.copy_(s)


class UpdateStats:
    """Sums of update statistics kept on the device, read once per `log_every` updates,
    so that the update itself never waits for a `.item()`."""

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.reset()

    def reset(self) -> None:
        z = torch.zeros(5, device=self.device, dtype=torch.float64)
        self.sums = z  # critic_loss, q_mean, disagreement, actor_loss, (unused)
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


def speed_modes() -> list[tuple[str, bool]]:
    """Every (precision, compile) mode td3lab offers (`auto` is one of the precisions)."""
    from td3lab.config import PRECISIONS

    precisions = [p for p in PRECISIONS if p != "auto"]
    return [(precision, compiled) for precision in precisions for compiled in (False, True)]

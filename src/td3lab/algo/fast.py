"""The speed machinery around the reference update (`td3`): bfloat16 autocast, torch.compile
with an Adam written into the graph, and acting through NumPy. Each changes how the update
is computed, never what it computes; tests check every mode against the reference on fixed
batches. docs/speed.md has the measurements and the reasons for each choice.
"""

from __future__ import annotations

import contextlib
import functools
import itertools
import time
import types
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
import torch

from td3lab.algo import td3
from td3lab.algo.inference import PolicyLayer, SaleLayers, policy_forward
from td3lab.algo.networks import Encoder
from td3lab.config import NetworkConfig


def prepare_process(device: torch.device) -> None:
    """Process-wide settings, made once before the first parallel torch operation of a
    process that trains or acts, so that PyTorch's worker threads inherit them.

    On a CPU, denormals flush to zero: Adam's first moment of a weight whose gradient is
    exactly zero (a dead ReLU unit) decays by β1 each step into the denormal range, where
    x86 arithmetic is about a hundred times slower."""
    if torch.device(device).type == "cpu":
        torch.set_flush_denormal(True)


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


def autocast(precision: str, device: torch.device) -> contextlib.AbstractContextManager:
    """bf16: the hidden layers' matrix products in bfloat16 (the networks keep their output
    layers in float32); fp32: nothing."""
    if precision == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def backward_in_forward_dtypes(minimize: td3.Minimize, precision: str) -> td3.Minimize:
    """`minimize` with autocast off, so that the gradients run in the dtypes the forward
    pass used: autocast covers the forward passes and the losses, not the backward (which
    runs on the calling thread on a CPU, and would otherwise cast the float32 output
    layers' gradient products to bfloat16)."""
    if precision != "bf16":
        return minimize

    def run(loss: torch.Tensor) -> None:
        with torch.autocast(loss.device.type, enabled=False):
            minimize(loss)

    return run


# ---------------------------------------------------------------- acting through NumPy
class NumpyPolicy:
    """The actor for one observation on a CPU, in NumPy, on views of the actor's memory:
    acting is one observation at a time, where PyTorch's per-operator dispatch is most of
    the cost. The same forward as every other acting path (`inference.policy_forward`)."""

    def __init__(
        self, layers: list[PolicyLayer], spec: NetworkConfig, sale: SaleLayers | None = None
    ) -> None:
        """`layers`: `inference.policy_layers` of an actor on the CPU; `sale`: its encoder's."""
        self.layers = _numpy_layers(layers)
        self.sale = None if sale is None else SaleLayers(_numpy_layers(sale.zs), sale.spec)
        self.spec = spec

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """μ(s) for one observation `[obs_dim]`, float32 `[act_dim]` in [-1, 1]."""
        obs = np.asarray(obs, dtype=np.float32)
        return policy_forward(self.layers, obs, self.spec, self.sale)


def _numpy_layers(layers: list[PolicyLayer]) -> list[PolicyLayer]:
    return [
        PolicyLayer(
            w.numpy(),
            b.numpy(),
            None if n is None else (*(t.numpy() for t in n[:4]), n[4]),
        )
        for w, b, n in layers
    ]


def acting(
    layers: list[PolicyLayer],
    spec: NetworkConfig,
    device: torch.device,
    sale: SaleLayers | None = None,
) -> Callable:
    """μ(s) of observations `[..., obs_dim]` as a NumPy array, for acting in environments:
    through NumPy on a CPU, else `policy_forward` on the device."""
    if device.type == "cpu":
        return NumpyPolicy(layers, spec, sale)

    def act(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            obs_t = torch.as_tensor(obs, dtype=torch.float32, device=device)
            return policy_forward(layers, obs_t, spec, sale).cpu().numpy()

    return act


# ---------------------------------------------------------------- Adam in the graph
class AdamState(NamedTuple):
    """One Adam optimizer's tensors for one step, passed to a compiled stage as arguments."""

    params: list[torch.Tensor]
    exp_avgs: list[torch.Tensor]
    exp_avg_sqs: list[torch.Tensor]
    steps: list[torch.Tensor]
    betas: tuple[float, float]
    eps: float
    # This step's lr / (1 − β1^t) and √(1 − β2^t), computed before the step as a tensor, so
    # that the graph neither recompiles for a new t nor computes powers per element.
    corrections: torch.Tensor
    # A population's learning rates, one tensor per parameter that broadcasts against it
    # (each agent's lr on its own members); then corrections[0] is 1 / (1 − β1^t) alone.
    lrs: list[torch.Tensor] | None = None


def adam_state(optimizer: torch.optim.Adam) -> AdamState:
    """The tensors of torch.optim.Adam's own state (created as Adam creates them where
    missing), so that checkpoints hold the optimizer as torch does. Plain Adam only (no
    amsgrad, maximize or weight decay): the agent builds it so and refuses any other."""
    (group,) = optimizer.param_groups
    params = group["params"]
    for p in params:
        state = optimizer.state[p]
        if not state:
            state["step"] = torch.zeros((), dtype=torch.float32, device=p.device)
            state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
    states = [optimizer.state[p] for p in params]
    betas = tuple(group["betas"])
    return AdamState(
        params,
        [s["exp_avg"] for s in states],
        [s["exp_avg_sq"] for s in states],
        [s["step"] for s in states],
        betas,
        group["eps"],
        adam_corrections(states[0]["step"], betas, group["lr"], params[0].device),
    )


def adam_corrections(
    step: torch.Tensor, betas: tuple[float, float], lr: float, device: torch.device
) -> torch.Tensor:
    """`AdamState.corrections` for the step after `step` steps: lr / (1 − β1^t), √(1 − β2^t)."""
    beta1, beta2 = betas
    t = float(step) + 1
    return torch.tensor([lr / (1 - beta1**t), (1 - beta2**t) ** 0.5], device=device)


def adam_minimize(adam: AdamState) -> td3.Minimize:
    """torch.optim.Adam's step written out, on the gradients of the loss: what Inductor
    fuses, with the casts of bfloat16 gradients to float32, into the update's graph."""

    @torch.no_grad()
    def step(grads: tuple[torch.Tensor, ...]) -> None:
        beta1, beta2 = adam.betas
        step_size, bias_correction2_sqrt = adam.corrections[0], adam.corrections[1]
        for s in adam.steps:
            s.add_(1)
        lrs = adam.lrs or [None] * len(adam.params)
        for p, g, m, v, lr in zip(
            adam.params, grads, adam.exp_avgs, adam.exp_avg_sqs, lrs, strict=True
        ):
            m.lerp_(g, 1 - beta1)
            v.mul_(beta2).addcmul_(g, g, value=1 - beta2)
            size = step_size if lr is None else lr * step_size
            p.sub_(size * m / (v.sqrt() / bias_correction2_sqrt + adam.eps))

    def minimize(loss: torch.Tensor) -> None:
        step(torch.autograd.grad(loss, adam.params))

    return minimize


# ---------------------------------------------------------------- the stages, compiled
def critic_stage(
    nets: td3.Networks,
    cfg: Any,
    precision: str,
    batch: td3.Batch,
    noise: torch.Tensor | None,
    members: torch.Tensor | None,
    critic_adam: AdamState,
    sums: torch.Tensor,
    clip: td3.ValueClip | None = None,
    sale: tuple[Encoder, AdamState] | None = None,
) -> torch.Tensor | None:
    """A critic-only update, from the batch to the new weights and the logged sums (`[5]`,
    or `[K, 5]` for K agents: `UpdateStats.FIELDS`); with `sale` (the trained encoder and
    its Adam), the encoder's step first. Returns LAP's priorities (`td3.update_critics`)."""
    if sale is not None:
        encoder, encoder_adam = sale
        minimize = backward_in_forward_dtypes(adam_minimize(encoder_adam), precision)
        with autocast(precision, batch.obs.device):
            encoder_loss = td3.update_encoder(encoder, batch, minimize)
        with torch.no_grad():
            sums[..., 4] += encoder_loss
    minimize = backward_in_forward_dtypes(adam_minimize(critic_adam), precision)
    with autocast(precision, batch.obs.device):
        stats, priority = td3.update_critics(nets, cfg, batch, noise, minimize, members, clip)
    with torch.no_grad():
        sums[..., :3] += stats
    return priority


def full_stage(
    nets: td3.Networks,
    cfg: Any,
    precision: str,
    batch: td3.Batch,
    noise: torch.Tensor | None,
    members: torch.Tensor | None,
    critic_adam: AdamState,
    actor_adam: AdamState,
    sums: torch.Tensor,
    taus: tuple[td3.Tau, td3.Tau] | None = None,
    clip: td3.ValueClip | None = None,
    sale: tuple[Encoder, AdamState] | None = None,
) -> torch.Tensor | None:
    """A critic update (after the encoder's, with `sale`), then the actor update and the
    soft update of the targets (unless `cfg.target_update_every` leaves that to the
    agent); returns LAP's priorities."""
    priority = critic_stage(
        nets, cfg, precision, batch, noise, members, critic_adam, sums, clip, sale
    )
    minimize = backward_in_forward_dtypes(adam_minimize(actor_adam), precision)
    with autocast(precision, batch.obs.device):
        actor_loss = td3.update_actor_and_targets(nets, cfg, batch.obs, minimize, taus)
    with torch.no_grad():
        sums[..., 3] += actor_loss
    return priority


class Compiled:
    """The two stages as torch.compile graphs, one pair per agent or population (see
    `own_code`), each compiled on its first call. If compiling fails, `failed` says why and
    the caller runs eagerly from then on."""

    def __init__(self, device: torch.device) -> None:
        # Trace torch.autograd.grad into the graph, so that each stage is one graph.
        if hasattr(torch._dynamo.config, "trace_autograd_ops"):
            torch._dynamo.config.trace_autograd_ops = True
        options = compile_options(device)
        self.critic = self._first_call(own_code(critic_stage), options)
        self.full = self._first_call(own_code(full_stage), options)
        self.seconds = 0.0  # wall time of the first calls, which compile
        self.failed: str | None = None

    def _first_call(self, fn: Callable[..., Any], options: dict[str, Any]) -> Callable[..., Any]:
        compiled = torch.compile(fn, dynamic=False, options=dict(options))
        state = {"first": True}

        @functools.wraps(fn)
        def call(*args: Any) -> Any:
            if not state["first"]:
                return compiled(*args)
            start = time.perf_counter()
            try:
                out = compiled(*args)
            except Exception as e:  # noqa: BLE001 - any compiler failure means: run eagerly
                first_line = (str(e).strip().splitlines() or [type(e).__name__])[0][:200]
                self.failed = f"torch.compile failed ({first_line})"
                raise CompileFailed(self.failed) from None
            self.seconds += time.perf_counter() - start
            state["first"] = False
            return out

        return call


class CompileFailed(Exception):
    """The first call of a compiled stage failed, before it changed any weight."""


def compile_options(device: torch.device) -> dict[str, Any]:
    """torch.compile's options for the update's stages (docs/speed.md):

    - Dynamo's guards on the agent's own modules go: nothing changes them once an agent
      is built. The guards on the rest (tensor shapes, config values, grad mode, autocast)
      stay, so a batch of another size still compiles anew. `own_code` keeps agents from
      sharing graphs without them. (Kept where this torch predates the filter.)
    - Inductor's size asserts on the graph's inputs go: they re-check on every call shapes
      that the guards check or that nothing changes.
    - On a CPU the graph's wrapper is C++ rather than Python (measured on a CPU only, so a
      GPU keeps Inductor's default).
    """
    options: dict[str, Any] = {"size_asserts": False}
    skip_module_guards = getattr(torch.compiler, "skip_guard_on_all_nn_modules_unsafe", None)
    if skip_module_guards is not None:
        options["guard_filter_fn"] = skip_module_guards
    if device.type == "cpu":
        options["cpp_wrapper"] = True
    return options


_copies = itertools.count()


def own_code(fn: types.FunctionType) -> types.FunctionType:
    """`fn` with a code object of its own. torch.compile keeps graphs, and the guards that
    choose between them, per code object: one per agent means that an agent's update never
    runs a graph compiled for another agent's networks, which is what lets
    `compile_options` drop the guards on the agent's own modules."""
    code = fn.__code__.replace(co_qualname=f"{fn.__qualname__}[{next(_copies)}]")
    return types.FunctionType(code, fn.__globals__, fn.__name__, fn.__defaults__, fn.__closure__)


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

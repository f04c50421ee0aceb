"""Actor and critics as ensembles of MLPs computed with batched matrix products.

Every network is an `EnsembleMLP` with M members whose weights are stacked along a leading
dimension: the N critics are one module with M = N, the actor one with M = 1. So one, two,
three or ten critics run the same code, as a handful of batched matrix products rather than N
separate forward passes.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from td3lab.config import NetworkConfig


def avg_l1_norm(x: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """x / max(mean |x| over the last dimension, eps): SALE's AvgL1Norm. The mean is taken
    in float32, also under a bfloat16 autocast (the result is then float32)."""
    return x / x.float().abs().mean(-1, keepdim=True).clamp(min=eps)


class EnsembleMLP(nn.Module):
    """M independent MLPs `in_dim -> hidden... -> out_dim`, evaluated together.

    Input `[M, B, in_dim]` (or `[B, in_dim]`, shared by all members); output
    `[M, B, out_dim]`. With batch norm, each hidden linear layer is followed by a
    per-member BatchNorm1d over the batch, then the activation.

    With `extra_in` E > 0 (SALE's actor and critics), layer 0 is linear and AvgL1Norm, with
    no activation, and its output is concatenated with the extra input `[M, B, E]` (or
    `[B, E]`) before layer 1, whose fan-in is then `hidden[0] + E`.
    """

    def __init__(
        self, members: int, in_dim: int, out_dim: int, spec: NetworkConfig, extra_in: int = 0
    ) -> None:
        super().__init__()
        self.members = members
        self.spec = spec
        self.extra_in = extra_in
        sizes = [in_dim, *spec.hidden, out_dim]
        fan_ins = [in_dim, *spec.hidden]
        if extra_in:
            fan_ins[1] += extra_in
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(fan_ins, sizes[1:], strict=True):
            # nn.Linear's default init, drawn per member, as the TD3 reference code uses.
            bound = 1.0 / math.sqrt(fan_in)
            self.weights.append(
                nn.Parameter(torch.empty(members, fan_in, fan_out).uniform_(-bound, bound))
            )
            self.biases.append(
                nn.Parameter(torch.empty(members, 1, fan_out).uniform_(-bound, bound))
            )
        self.norms = nn.ModuleList(
            [nn.BatchNorm1d(members * h) for h in spec.hidden] if spec.batch_norm else []
        )

    def _activation(self, x: torch.Tensor) -> torch.Tensor:
        if self.spec.activation == "leaky_relu":
            return F.leaky_relu(x, self.spec.leaky_relu_slope)
        if self.spec.activation == "elu":
            return F.elu(x)
        return F.relu(x)

    def _norm(
        self, i: int, x: torch.Tensor, members: slice, detach: bool, batch_stats: bool
    ) -> torch.Tensor:
        # Member m owns features [m*h, (m+1)*h) of a BatchNorm1d over M*h features, so a
        # contiguous slice of members is a contiguous slice of its parameters and statistics.
        bn = self.norms[i]
        m, b, h = x.shape
        lo, hi = members.start * h, members.stop * h
        flat = x.transpose(0, 1).reshape(b, m * h)
        weight, bias = bn.weight[lo:hi], bn.bias[lo:hi]
        if detach:
            weight, bias = weight.detach(), bias.detach()
        if batch_stats:
            bn.num_batches_tracked.add_(1)
        out = F.batch_norm(
            flat,
            bn.running_mean[lo:hi],
            bn.running_var[lo:hi],
            weight,
            bias,
            training=batch_stats,
            momentum=bn.momentum,
            eps=bn.eps,
        )
        return out.reshape(b, m, h).transpose(0, 1)

    def forward(
        self,
        x: torch.Tensor,
        members: slice | None = None,
        detach_params: bool = False,
        batch_stats: bool | None = None,
        extra: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Evaluate `members` (default all) on `x` (and `extra`, with `extra_in`);
        `detach_params` blocks gradients to the weights,
        for the actor loss, which differentiates through a critic without training it.

        `batch_stats` says whether batch norm normalises with the batch's statistics (and
        moves the running ones) or with the running statistics; None follows `self.training`.
        Under a bfloat16 autocast the hidden layers run in bfloat16 and the output layer in
        float32, so that Q-values and actions are not rounded to bfloat16's 8 bits.
        """
        if batch_stats is None:
            batch_stats = self.training
        weights, biases = list(self.weights), list(self.biases)
        if members is None:
            members = slice(0, self.members)
        else:  # slicing only when needed: the backward of a slice scatters into zeros
            weights, biases = (
                [w[members] for w in weights],
                [b[members] for b in biases],
            )
        if detach_params:
            weights, biases = (
                [w.detach() for w in weights],
                [b.detach() for b in biases],
            )
        m = members.stop - members.start
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(m, *x.shape)
        if self.extra_in:
            if extra is None:
                raise ValueError("this network takes an extra input (SALE's embeddings)")
            if extra.dim() == 2:
                extra = extra.unsqueeze(0).expand(m, *extra.shape)
        last = len(weights) - 1
        for i, (w, b) in enumerate(zip(weights, biases, strict=True)):
            if i == last:  # the output layer in float32, also under a bfloat16 autocast
                with torch.autocast(x.device.type, enabled=False):
                    return _affine(x.float(), w, b)
            x = _affine(x, w, b)
            if i == 0 and self.extra_in:  # SALE: AvgL1Norm, then [norm, extra]
                x = avg_l1_norm(x)
                x = torch.cat([x, extra.to(x.dtype)], dim=-1)
                continue
            if self.norms:
                x = self._norm(i, x, members, detach_params, batch_stats)
            x = self._activation(x)
        raise AssertionError("unreachable: the loop returns at the output layer")


def _affine(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """x w + b for every member. Eagerly one `baddbmm` (the bias is the product's initial
    value); under torch.compile a `bmm` and an add, which Inductor fuses with what follows
    (activation, casts) instead of copying the bias into the product's output first."""
    if torch.compiler.is_compiling():
        h = torch.bmm(x, w)
        return h + b.to(h.dtype)
    return torch.baddbmm(b, x, w)


class Actor(nn.Module):
    """Deterministic policy μ(s) in [-1, 1]^act_dim (the environment rescales).

    With `agents` K > 1, the actors of a population as one ensemble: observations
    `[K, B, obs_dim]`, actions `[K, B, act_dim]`. With `zs_dim` > 0 (SALE), the policy is
    μ(s, z_s) = tanh(MLP([AvgL1Norm(s W0 + b0), z_s])), given z_s `[B, zs_dim]`."""

    def __init__(
        self, obs_dim: int, act_dim: int, spec: NetworkConfig, agents: int = 1, zs_dim: int = 0
    ) -> None:
        super().__init__()
        self.agents = agents
        self.net = EnsembleMLP(agents, obs_dim, act_dim, spec, extra_in=zs_dim)

    def forward(
        self,
        obs: torch.Tensor,
        zs: torch.Tensor | None = None,
        batch_stats: bool | None = None,
    ) -> torch.Tensor:
        out = torch.tanh(self.net(obs, batch_stats=batch_stats, extra=zs))
        return out[0] if self.agents == 1 else out


class Critics(nn.Module):
    """N critics Q_i(s, a) held as one ensemble; returns `[N, B]`.

    With `agents` K > 1, the N critics of each of K agents: inputs `[K, B, ·]`, output
    `[N, K, B]`. Member i*K + k is critic i of agent k, so that the first critics of all
    agents (what their actors maximise) are the contiguous members [0, K).

    With `emb_dim` > 0 (SALE), Q_i(s, a, e) = MLP_i([AvgL1Norm([s, a] W0 + b0), e]), given
    the embeddings e = [z_sa, z_s] `[B, emb_dim]`, the same for every critic."""

    def __init__(
        self,
        n: int,
        obs_dim: int,
        act_dim: int,
        spec: NetworkConfig,
        agents: int = 1,
        emb_dim: int = 0,
    ) -> None:
        super().__init__()
        self.n = n
        self.agents = agents
        if spec.critic_activation:
            spec = dataclasses.replace(spec, activation=spec.critic_activation)
        self.net = EnsembleMLP(n * agents, obs_dim + act_dim, 1, spec, extra_in=emb_dim)

    def _inputs(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        x = torch.cat([obs, act], dim=-1)
        return x if self.agents == 1 else x.repeat(self.n, 1, 1)

    def forward(
        self,
        obs: torch.Tensor,
        act: torch.Tensor,
        batch_stats: bool | None = None,
        detach_params: bool = False,
        emb: torch.Tensor | None = None,
    ) -> torch.Tensor:
        if emb is not None and self.agents > 1:
            emb = emb.repeat(self.n, 1, 1)
        x = self._inputs(obs, act)
        out = self.net(x, batch_stats=batch_stats, detach_params=detach_params, extra=emb)
        out = out.squeeze(-1)
        return out if self.agents == 1 else out.view(self.n, self.agents, -1)

    def q1(
        self,
        obs: torch.Tensor,
        act: torch.Tensor,
        detach_params: bool = False,
        batch_stats: bool | None = None,
        emb: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The first critic alone, `[B]` (`[K, B]` for K agents): what the actor maximises."""
        x = torch.cat([obs, act], dim=-1)
        members = slice(0, self.agents)
        out = self.net(
            x, members=members, detach_params=detach_params, batch_stats=batch_stats, extra=emb
        )
        return out[0, :, 0] if self.agents == 1 else out[..., 0]


class Encoder(nn.Module):
    """SALE's encoders (Fujimoto et al., 2023): z_s = AvgL1Norm(MLP_zs(s)) and
    z_sa = MLP_zsa([z_s, a]), each `obs/zs_dim+act -> hidden... -> zs_dim`. With `agents`
    K > 1, K agents' encoders stacked: inputs `[K, B, ·]`."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        zs_dim: int,
        hidden: list[int],
        activation: str,
        agents: int = 1,
    ) -> None:
        super().__init__()
        self.agents = agents
        self.zs_dim = zs_dim
        spec = NetworkConfig(hidden=list(hidden), activation=activation, batch_norm=False)
        self.zs_net = EnsembleMLP(agents, obs_dim, zs_dim, spec)
        self.zsa_net = EnsembleMLP(agents, zs_dim + act_dim, zs_dim, spec)

    def zs(self, obs: torch.Tensor, detach_params: bool = False) -> torch.Tensor:
        out = avg_l1_norm(self.zs_net(obs, detach_params=detach_params))
        return out[0] if self.agents == 1 else out

    def zsa(self, zs: torch.Tensor, act: torch.Tensor, detach_params: bool = False) -> torch.Tensor:
        x = torch.cat([zs, act.to(zs.dtype)], dim=-1)
        out = self.zsa_net(x, detach_params=detach_params)
        return out[0] if self.agents == 1 else out

    def embeddings(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """(z_s, [z_sa, z_s]): what the actor and the critics take."""
        zs = self.zs(obs)
        return zs, torch.cat([self.zsa(zs, act), zs], dim=-1)


class SaleActor:
    """A SALE actor with the (fixed) encoder it acts on, called as a plain actor is:
    μ(s) = actor(s, E.zs(s)). `parameters` and `buffers` are the actor's alone, so that
    `td3.soft_update` moves the actor and never the encoder."""

    def __init__(self, actor: Actor, encoder: Encoder) -> None:
        self.actor, self.encoder = actor, encoder

    def __call__(self, obs: torch.Tensor, batch_stats: bool | None = None) -> torch.Tensor:
        return self.actor(obs, self.encoder.zs(obs), batch_stats=batch_stats)

    def parameters(self) -> Any:
        return self.actor.parameters()

    def buffers(self) -> Any:
        return self.actor.buffers()


class SaleCritics:
    """SALE critics with the (fixed) encoder they read, called as plain critics are:
    Q_i(s, a) = critics(s, a, [E.zsa(E.zs(s), a), E.zs(s)]). The encoder's weights are
    frozen; gradients reach `a` through z_sa (the actor loss). `parameters` and `buffers`
    are the critics' alone."""

    def __init__(self, critics: Critics, encoder: Encoder) -> None:
        self.critics, self.encoder = critics, encoder
        self.n, self.agents = critics.n, critics.agents

    def __call__(
        self,
        obs: torch.Tensor,
        act: torch.Tensor,
        batch_stats: bool | None = None,
        detach_params: bool = False,
    ) -> torch.Tensor:
        _, emb = self.encoder.embeddings(obs, act)
        return self.critics(obs, act, batch_stats, detach_params, emb=emb)

    def q1(
        self,
        obs: torch.Tensor,
        act: torch.Tensor,
        detach_params: bool = False,
        batch_stats: bool | None = None,
    ) -> torch.Tensor:
        _, emb = self.encoder.embeddings(obs, act)
        return self.critics.q1(obs, act, detach_params, batch_stats, emb=emb)

    def parameters(self) -> Any:
        return self.critics.parameters()

    def buffers(self) -> Any:
        return self.critics.buffers()

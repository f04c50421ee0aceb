"""The policy's one inference forward, on views of its own tensors: μ(s) with batch norm in
eval mode (and SALE's z_s encoder where on), for NumPy arrays or torch tensors. Acting, the
NumPy path, export and loading an exported policy all read the layers through here.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch

from td3lab.algo.networks import Actor, Encoder
from td3lab.config import NetworkConfig


class PolicyLayer(NamedTuple):
    """One layer of the policy as acting reads it: `x @ weight + bias`, then batch norm with
    the running statistics (`norm`: mean, var, weight, bias, eps) on a hidden layer that has it."""

    weight: Any  # [in, out]
    bias: Any  # [out]
    norm: tuple[Any, Any, Any, Any, float] | None


def policy_layers(actor: Actor) -> list[PolicyLayer]:
    """The actor's layers as views of its own tensors: what acting, the NumPy path and
    export read, and what loading an exported policy writes into. The views stay valid
    because the update, the soft update and checkpoint loading all write in place.

    For K agents the views keep the agent dimension (`[K, in, out]`, `[K, 1, out]`), so
    that `policy_forward` acts for all K on observations `[K, E, obs_dim]`."""
    net, k = actor.net, actor.agents
    layers = []
    for i, (w, b) in enumerate(zip(net.weights, net.biases, strict=True)):
        norm = None
        if net.norms and i < len(net.norms):
            bn = net.norms[i]
            parts = (bn.running_mean, bn.running_var, bn.weight.detach(), bn.bias.detach())
            if k > 1:
                parts = tuple(t.view(k, 1, -1) for t in parts)
            norm = (*parts, bn.eps)
        if k == 1:
            w, b = w[0], b[0, 0]
        layers.append(PolicyLayer(w.detach(), b.detach(), norm))
    return layers


def encoder_layers(encoder: Encoder) -> list[PolicyLayer]:
    """The z_s encoder's layers as views (`policy_layers`), for a SALE policy's forward."""
    k = encoder.agents
    layers = []
    for w, b in zip(encoder.zs_net.weights, encoder.zs_net.biases, strict=True):
        if k == 1:
            w, b = w[0], b[0, 0]
        layers.append(PolicyLayer(w.detach(), b.detach(), None))
    return layers


class SaleLayers(NamedTuple):
    """A SALE policy's z_s encoder, as `policy_forward` reads it."""

    zs: list[PolicyLayer]
    spec: NetworkConfig  # the encoder's activation


def sale_layers(encoder: Encoder | None) -> SaleLayers | None:
    """`SaleLayers` on views of `encoder`'s z_s weights; None without an encoder."""
    if encoder is None:
        return None
    return SaleLayers(encoder_layers(encoder), encoder.zs_net.spec)


def _activate(x: Any, activation: str, slope: float, xp: Any) -> Any:
    if activation == "leaky_relu":
        return xp.where(x > 0, x, x * slope)
    if activation == "elu":
        return xp.where(x > 0, x, xp.expm1(x.clip(max=0)))
    return np.maximum(x, 0) if xp is np else torch.relu(x)


def _avg_l1_norm(x: Any, xp: Any) -> Any:
    if xp is np:
        return x / np.maximum(np.abs(x).mean(axis=-1, keepdims=True), 1e-8)
    return x / x.abs().mean(-1, keepdim=True).clamp(min=1e-8)


def policy_forward(
    layers: list[PolicyLayer], x: Any, spec: NetworkConfig, sale: SaleLayers | None = None
) -> Any:
    """μ(s) in [-1, 1] with batch norm in eval mode, for NumPy arrays or torch tensors of
    observations `[..., obs_dim]`: the policy's one inference forward. Equal to `Actor` in
    eval mode up to float32 rounding. With `sale`, μ(s, z_s) with z_s from its encoder."""
    xp = np if isinstance(x, np.ndarray) else torch
    zs = None
    if sale is not None:
        *zs_hidden, (zw, zb, _) = sale.zs
        z = x
        for w, b, _ in zs_hidden:
            z = _activate(z @ w + b, sale.spec.activation, sale.spec.leaky_relu_slope, xp)
        zs = _avg_l1_norm(z @ zw + zb, xp)
    *hidden, (w_out, b_out, _) = layers
    for i, (w, b, norm) in enumerate(hidden):
        x = x @ w + b
        if i == 0 and zs is not None:  # SALE: [AvgL1Norm(s W0 + b0), z_s], no activation
            x = _avg_l1_norm(x, xp)
            x = np.concatenate([x, zs], axis=-1) if xp is np else torch.cat([x, zs], dim=-1)
            continue
        if norm is not None:
            mean, var, weight, bias, eps = norm
            x = (x - mean) / xp.sqrt(var + eps) * weight + bias
        x = _activate(x, spec.activation, spec.leaky_relu_slope, xp)
    return xp.tanh(x @ w_out + b_out)

"""The agent's state besides its networks' weights, as checkpoints hold it and as it is
checked before anything is loaded: the update statistics, Adam's state with string keys,
and the checks of a module's and an optimizer's state dicts against the module and the
optimizer they are for.
"""

from __future__ import annotations

import json
from typing import Any

import torch
from torch import nn

from td3lab.checks import is_count, need
from td3lab.config import Config


class UpdateStats:
    """Sums of update statistics kept on the device, read once per `log_every` updates,
    so that the update itself never waits for a `.item()`."""

    FIELDS = ("critic_loss", "q_mean", "critic_disagreement", "actor_loss", "encoder_loss")

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.sums = torch.zeros(len(self.FIELDS), device=self.device, dtype=torch.float64)
        self.reset()

    def reset(self) -> None:
        # In place: in a population, `sums` is the agent's row of the population's sums.
        self.sums.zero_()
        self.n_critic = 0
        self.n_actor = 0
        # A checkpoint from before encoder_loss was kept lacks its sum since the last row.
        self.encoder_unknown = False

    def read(self, n_critics: int, sale: bool = False) -> dict[str, float | None]:
        s = self.sums.tolist()
        nc, na = max(self.n_critic, 1), self.n_actor
        out = {
            "critic_loss": s[0] / nc,
            "actor_loss": s[3] / na if na else None,
            "q_mean": s[1] / nc,
            "critic_disagreement": s[2] / nc if n_critics > 1 else None,
            "encoder_loss": s[4] / nc if sale and not self.encoder_unknown else None,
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
        check_tensor(self._current(state["sums"])[0], self.sums, "update statistics")

    def load_state_dict(self, state: dict[str, Any]) -> None:
        sums, old = self._current(state["sums"])
        self.sums.copy_(sums)
        self.n_critic, self.n_actor = state["n_critic"], state["n_actor"]
        self.encoder_unknown = old and self.n_critic > 0

    def _current(self, sums: Any) -> tuple[Any, bool]:
        """Sums written before encoder_loss existed, with its sum as 0; and whether they were."""
        old = isinstance(sums, torch.Tensor) and tuple(sums.shape) == (len(self.FIELDS) - 1,)
        return (torch.cat([sums, sums.new_zeros(1)]) if old else sums), old


VALUE_CLIP = ("lo", "hi", "vmax", "vmin")


def value_clip_state(clip: Any) -> dict[str, torch.Tensor]:
    return {name: getattr(clip, name) for name in VALUE_CLIP}


def check_value_clip(state: Any, like: Any, target_updates: int, updates: int) -> None:
    """TD7's value clipping state against `like` (the agent's `td3.ValueClip`): finite
    tensors of its shape, lo ≤ hi; the range [0, 0] before the first target update and
    within the running min and max after it; the running min and max as they start before
    the first update."""
    need(isinstance(state, dict) and set(state) == set(VALUE_CLIP),
          "value clipping state is not td3lab's")  # fmt: skip
    for name in VALUE_CLIP:
        check_tensor(state[name], getattr(like, name), f"value_clip.{name}")
    lo, hi, vmax, vmin = (state[name] for name in VALUE_CLIP)
    need(bool((lo <= hi).all()), "value_clip.lo is above value_clip.hi")
    if target_updates == 0:
        need(bool((lo == 0).all() and (hi == 0).all()),
              "value_clip's range should be [0, 0] before the first target update")  # fmt: skip
    else:
        need(bool((vmin <= lo).all() and (hi <= vmax).all()),
              "value_clip's range is outside the targets' running min and max")  # fmt: skip
    if updates == 0:
        fresh = bool((vmax == -1e8).all() and (vmin == 1e8).all())
        need(fresh, "value_clip's running max and min should be -1e8 and 1e8 before any update")
    else:
        need(bool((vmin <= vmax).all()), "value_clip.vmin is above value_clip.vmax")


def check_tensor(value: Any, like: torch.Tensor, what: str, shape: Any = None) -> None:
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
        check_tensor(state[key], like, f"{what}.{key}")


def optimizer_state(optimizer: torch.optim.Optimizer) -> dict[str, Any]:
    """torch's optimizer state dict with string keys: {"param_groups": [...], "0": {...}}."""
    sd = optimizer.state_dict()
    groups = json.loads(json.dumps(sd["param_groups"]))
    return {"param_groups": groups, **{str(i): dict(s) for i, s in sd["state"].items()}}


def check_optimizer(optimizer: torch.optim.Adam, state: Any, what: str, steps: int) -> None:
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
        check_tensor(moments["step"], step, f"{what}.{i}.step")
        need(
            float(moments["step"]) == count,
            f"{what}.{i}.step is {float(moments['step'])!r}, not the {steps} steps taken",
        )
        for field in ("exp_avg", "exp_avg_sq"):
            check_tensor(moments[field], p.detach().float(), f"{what}.{i}.{field}")
        need(
            bool((moments["exp_avg_sq"] >= 0).all()),
            f"{what}.{i}.exp_avg_sq holds negative values (a mean of squares)",
        )


def load_optimizer(optimizer: torch.optim.Optimizer, state: dict[str, Any]) -> None:
    """The moments and step counts into `optimizer`, under the optimizer's own settings."""
    moments = {int(i): s for i, s in state.items() if i != "param_groups"}
    groups = optimizer.state_dict()["param_groups"]
    optimizer.load_state_dict({"state": moments, "param_groups": groups})

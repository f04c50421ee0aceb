"""Divergence: the first NaN or infinite value a run would act on or write stops it.

The loop checks what it already holds on the host: each row before it is written (a few
floats), each action before the environment takes it (NaN actions make Box2D assert),
and every tensor of a state before it is saved (only at checkpoint and evaluation time).
A failed check raises `Diverged`, which names the quantity and the step; the trainer
then writes run.json `diverged` and nothing else. A checkpoint on disk was checked when
it was written, so the last one is finite by construction.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np
import torch

from td3lab.errors import Diverged


def _name(value: float) -> str:
    return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")


def check_row(row: Mapping[str, Any], step: int) -> None:
    """Every value of a CSV row is finite (None is an empty cell)."""
    for key, value in row.items():
        if value is not None and not math.isfinite(value):
            raise Diverged(f"{key} is {_name(value)} at step {step:,}", step)


def check_action(action: np.ndarray, step: int) -> None:
    """The action about to be taken at `step` is finite."""
    if not np.isfinite(action).all():
        bad = action[~np.isfinite(action)][0]
        raise Diverged(f"the action is {_name(float(bad))} at step {step:,}", step)


def check_state(state: Any, step: int, what: str) -> None:
    """Every floating tensor and float of a (nested) state dict is finite; `what` names the
    state in the message (`the checkpoint`, `the networks`)."""
    tensors: list[tuple[str, torch.Tensor]] = []
    for path, value in _values(state):
        if isinstance(value, float):
            if not math.isfinite(value):
                raise Diverged(f"{what}'s {path} is {_name(value)} at step {step:,}", step)
        else:
            tensors.append((path, value))
    # A sum is NaN or infinite when any element is, and costs one pass with no mask the
    # size of the tensor (a full replay buffer: ~100 times faster than `isfinite().all()`
    # on a CPU); one synchronisation per device, not one per tensor.
    finite = np.ones(len(tensors), dtype=bool)
    by_device: dict[torch.device, list[int]] = {}
    for i, (_, t) in enumerate(tensors):
        by_device.setdefault(t.device, []).append(i)
    for at in by_device.values():
        flags = torch.stack([torch.isfinite(tensors[i][1].sum()) for i in at])
        finite[at] = flags.cpu().numpy()
    for i in np.flatnonzero(~finite):  # or a sum of finite values that overflowed: look
        path, t = tensors[i]
        bad = t[~torch.isfinite(t)]
        if bad.numel():
            value = float(bad.flatten()[0])
            raise Diverged(f"{what}'s {path} is {_name(value)} at step {step:,}", step)


def _values(state: Any, path: str = "") -> Iterator[tuple[str, torch.Tensor | float]]:
    """(dotted path, value) of every floating tensor and float of a nested state."""
    if isinstance(state, torch.Tensor):
        if state.is_floating_point():
            yield path, state.detach()
    elif isinstance(state, float):
        yield path, state
    elif isinstance(state, Mapping):
        for key, value in state.items():
            yield from _values(value, f"{path}.{key}" if path else str(key))
    elif isinstance(state, list | tuple):
        for i, value in enumerate(state):
            yield from _values(value, f"{path}.{i}" if path else str(i))

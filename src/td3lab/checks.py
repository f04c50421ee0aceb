"""The value checks that every part's `check_state_dict` makes before anything is loaded."""

from __future__ import annotations

import math
from typing import Any

from td3lab.errors import StateError

INT64_MAX = 2**63 - 1


def need(ok: bool, what: str) -> None:
    """A StateError saying `what` unless `ok`."""
    if not ok:
        raise StateError(what)


def is_count(v: Any, lo: int = 0, hi: int = INT64_MAX) -> bool:
    """An int in [lo, hi], not a bool (True == 1 in Python) nor a float (2.0 == 2)."""
    return isinstance(v, int) and not isinstance(v, bool) and lo <= v <= hi


def is_finite(v: Any) -> bool:
    """A finite int or float, not a bool."""
    try:
        return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
    except OverflowError:  # an int too large for a float
        return False


def check_generator(value: Any, generator: Any, what: str) -> None:
    """A state that `generator` (a torch.Generator) can take: a uint8 tensor of its state's
    shape, tried on a scratch generator of the same device."""
    import torch  # here, not above: config imports this module and must not import torch

    like = generator.get_state()
    need(
        isinstance(value, torch.Tensor) and value.shape == like.shape and value.dtype == like.dtype,
        f"{what} is not a state of a generator",
    )
    try:
        torch.Generator(device=generator.device).set_state(value)
    except (RuntimeError, ValueError) as e:
        raise StateError(f"{what} is not a state of a generator ({str(e)[:80]})") from None

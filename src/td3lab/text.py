"""Numbers to text and back, and warnings: shared by every layer (no numpy or torch here)."""

from __future__ import annotations

import math
import sys
from typing import Any


def duration(seconds: float | None) -> str:
    """`41.2 s`, `7 min 05 s`, `3 h 20 min`; `—` for a missing or non-finite value."""
    if seconds is None or not math.isfinite(seconds):
        return "—"
    if seconds < 120:
        return f"{seconds:.1f} s"
    minutes, s = divmod(int(round(seconds)), 60)
    if minutes < 120:
        return f"{minutes} min {s:02d} s"
    hours, m = divmod(minutes, 60)
    return f"{hours} h {m:02d} min"


def number(value: Any) -> float | None:
    """A finite number, or None."""
    try:
        x = float(value)
    except (TypeError, ValueError, OverflowError):
        return None
    return x if math.isfinite(x) else None


_warned: set[str] = set()


def warn_once(message: str) -> None:
    """One line on stderr, once per process and message."""
    if message not in _warned:
        _warned.add(message)
        print(f"td3lab: warning: {message}", file=sys.stderr, flush=True)

"""Stopping a run: SIGINT and SIGTERM ask the loop to stop at its next step, which it does
after writing a checkpoint (`Interrupted`)."""

from __future__ import annotations

import signal
from typing import Any


class Interrupted(Exception):
    """Training stopped by SIGINT/SIGTERM after writing a checkpoint."""

    def __init__(self, signum: int, step: int) -> None:
        super().__init__(f"stopped by signal {signum} at step {step}")
        self.signum = signum
        self.step = step


def catch_signals(owner: Any) -> dict[int, Any]:
    """SIGINT and SIGTERM set `owner.stop_signal`, which the loop checks at every step;
    the handlers they replace, to put back."""

    def stop(signum: int, frame: Any) -> None:
        owner.stop_signal = signum

    old = {}
    for signum in (signal.SIGINT, signal.SIGTERM):
        try:
            old[signum] = signal.signal(signum, stop)
        except ValueError:  # not the main thread: signals stay with the caller
            pass
    return old

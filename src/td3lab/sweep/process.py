"""How a sweep starts a training, from whichever executor: the program, its environment
(one thread limit for every pool, the same td3lab), a launcher that makes it die with its
parent, and what its log says last."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

# How a run is trained: `td3lab train` in a fresh interpreter, its arguments after these
# (`TrainJob`, made into arguments by cli). Tests point this elsewhere.
TRAIN_MODULE = ["-m", "td3lab", "train"]
TRAIN_COMMAND = [sys.executable, *TRAIN_MODULE]


def child_env(threads: int) -> dict[str, str]:
    env = dict(os.environ)
    # Every thread pool of the child, not only PyTorch's intra-op one, gets the same limit.
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        env[var] = str(threads)
    # The child must import the same td3lab as this process, installed or not.
    src = str(Path(__file__).resolve().parents[2])  # the folder that holds td3lab/
    env["PYTHONPATH"] = os.pathsep.join([src, *filter(None, [env.get("PYTHONPATH")])])
    return env


# Starts a training the way a shell would, from whichever executor runs it:
# - with the signal mask cleared and SIGINT/SIGTERM at their defaults: a Ray worker runs
#   with SIGINT blocked, and a blocked mask survives exec, so the training would never see
#   the SIGINT that asks it to checkpoint and stop;
# - dying with its parent (Linux's PR_SET_PDEATHSIG survives exec), so that a killed
#   compare or Ray worker leaves no orphan training behind, still holding its run's lock.
# After the exec the process is exactly the argv it was given.
_LAUNCH = """\
import ctypes, os, signal, sys
signal.pthread_sigmask(signal.SIG_SETMASK, [])
for signum in (signal.SIGINT, signal.SIGTERM):
    signal.signal(signum, signal.SIG_DFL)
try:
    ctypes.CDLL(None).prctl(1, signal.SIGKILL)
except (OSError, AttributeError):
    pass
if os.getppid() != int(sys.argv[1]):
    sys.exit(1)
os.execv(sys.argv[2], sys.argv[2:])
"""


def launch_argv(argv: list[str]) -> list[str]:
    """`argv` (a program's path and its arguments) started through `_LAUNCH`, as a child
    of this process that dies with it. Popen this from the thread that waits for it: the
    death signal follows the thread that forked."""
    return [sys.executable, "-c", _LAUNCH, str(os.getpid()), *argv]


def last_line(path: Path) -> str:
    try:
        lines = [ln.strip() for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    return lines[-1][:200] if lines else ""


def raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt

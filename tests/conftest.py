import csv
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

# Tests should not fight over the 2 cores with PyTorch's own thread pool.
os.environ.setdefault("OMP_NUM_THREADS", "1")

# A test suite started as a background job (`make test &`) inherits SIGINT ignored, and so
# would every process it starts: the Ray cluster and the drivers that the Ctrl-C tests
# interrupt. A handler here instead puts SIGINT back to its default in each of them.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

ROOT = Path(__file__).resolve().parents[1]


def pytest_configure(config: pytest.Config) -> None:
    # What a trainer sets for its process (denormals flushed), for the agents that tests
    # build directly too, so that none computes differently for running after a trainer.
    import torch

    from td3lab.algo import fast

    fast.prepare_process(torch.device("cpu"))


# A tiny run: small networks and short phases, so that a real run takes seconds. Eager:
# a compile costs a tiny run more than it saves (the tests of compile ask for it).
SMALL = [
    "--set",
    "compile=false",
    "--set",
    "network.hidden=[32,32]",
    "--set",
    "learning_starts=100",
    "--set",
    "buffer_size=5000",
    "--set",
    "batch_size=32",
    "--set",
    "log_every=50",
]


# Real learning on Pendulum-v1 with small networks (tests/test_learning.py and the same
# test in every speed mode, tests/test_speed_modes.py).
PENDULUM_SMALL = [
    "network.hidden=[64,64]",
    "learning_starts=1000",
    "buffer_size=20000",
    "eval_every=5000",
    "eval_episodes=5",
]


def speed_modes() -> list[tuple[str, bool]]:
    """Every (precision, compile) mode td3lab offers (`auto` resolves to one of them)."""
    from td3lab.config import PRECISIONS

    precisions = [p for p in PRECISIONS if p != "auto"]
    return [(precision, compiled) for precision in precisions for compiled in (False, True)]


def evals(out: Path) -> list[float]:
    """The mean return of every evaluation in a run folder's evals.csv."""
    with open(out / "evals.csv") as f:
        return [float(r["return_mean"]) for r in csv.DictReader(f)]


def run_cli(
    *args: str, cwd: Path | None = None, timeout: float = 300
) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "td3lab", *args, "--no-progress"]
        if args and args[0] == "train"
        else [sys.executable, "-m", "td3lab", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=timeout,
    )


@pytest.fixture
def small_args() -> list[str]:
    return list(SMALL)


# The run that the checkpoint and hardening tests resume, damage and compare against: td3 on
# Pendulum-v1 for 2,000 steps, checkpoints at steps that fall mid-episode.
RESUME_SETS = [
    "compile=false",
    "network.hidden=[32,32]",
    "learning_starts=300",
    "buffer_size=5000",
    "batch_size=32",
    "log_every=100",
    "eval_every=500",
    "eval_episodes=2",
    "checkpoint_every=330",  # not a multiple of the 200-step episodes: mid-episode checkpoints
    "keep_checkpoints=3",
]
RESUME_TOTAL = 2000
RESUME_TRAIN = [
    "train",
    "--algo",
    "td3",
    "--env",
    "Pendulum-v1",
    "--seed",
    "5",
    "--total-steps",
    str(RESUME_TOTAL),
] + [a for s in RESUME_SETS for a in ("--set", s)]


@pytest.fixture(scope="session")
def reference(tmp_path_factory):
    """RESUME_TRAIN run once for the session; tests copy it before they change anything."""
    out = tmp_path_factory.mktemp("ref") / "run"
    r = run_cli(*RESUME_TRAIN, "--out", str(out))
    assert r.returncode == 0, r.stderr
    return out


def drop_column(path: Path, column: str) -> None:
    """Rewrite a run-folder CSV without `column`, as a td3lab from before it wrote it."""
    with open(path) as f:
        rows = [{k: v for k, v in r.items() if k != column} for r in csv.DictReader(f)]
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, list(rows[0]), lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)


def diverging_compare(out: Path, population: str) -> list[str]:
    """`compare` argv of two tiny Pendulum runs, one with a critic learning rate of 1e12
    that diverges, the other healthy: td3__critic_lr=1e12__seed0, td3__critic_lr=3e-4__seed0."""
    argv = ["compare", "--algos", "td3", "--seeds", "0", "--env", "Pendulum-v1",
            "--total-steps", "600", "--grid", "critic_lr=1e12,3e-4", "--population", population,
            "--out", str(out), "--progress-every", "0"]  # fmt: skip
    for item in ("learning_starts=300", "network.hidden=[32,32]", "compile=false",
                 "buffer_size=5000", "batch_size=32", "log_every=100", "eval_every=200",
                 "eval_episodes=2", "checkpoint_every=200"):  # fmt: skip
        argv += ["--set", item]
    return argv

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


@pytest.hookimpl(trylast=True)
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The `slow` tests first, in their order: xdist hands out tests in this order, and a
    minute-long test that starts last keeps one worker busy while the other waits (the
    longest first: the classic remedy). A group's first test moves the whole group.
    `-m "not slow"` leaves them out.

    `--dist loadgroup` (`make test`) keeps an `xdist_group` on one worker by an `@group`
    suffix to each test's node id, which pytest-xdist 3.8 writes where pytest 9.2 no longer
    reads it (its node ids are structured: pytest-dev/pytest-xdist#1386). Unfixed, the
    groups spread over both workers, and each starts test_ray.py's Ray cluster and trains
    test_population.py's reference. So each xdist worker writes the suffix here, where
    pytest reads it, unless it is there already."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)
    if not os.environ.get("PYTEST_XDIST_WORKER") or not getattr(config.option, "loadgroup", 0):
        return
    try:
        from _pytest.nodeid import NodeId
    except ImportError:  # a pytest whose node ids are plain strings: xdist's suffix works
        return
    for item in items:
        groups = {
            str(mark.args[0] if mark.args else mark.kwargs.get("name", "default"))
            for mark in item.iter_markers("xdist_group")
        }
        if groups and "@" not in item.nodeid.rsplit("]", 1)[-1]:
            item._id = NodeId.parse(f"{item.nodeid}@{'_'.join(sorted(groups))}")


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
    *args: str, cwd: Path | None = None, timeout: float = 300, fresh: bool = False
) -> subprocess.CompletedProcess:
    """`td3lab ARGS` (train without its progress bar): its exit code, stdout and stderr.

    In this process (`main(argv)`, the test's td3lab: no interpreter and no torch to start,
    seconds a call); `fresh=True` starts `python -m td3lab` instead, for what only a new
    process shows: what its start imports or prints, the current folder on its path, the
    jemalloc re-exec (`timeout` applies to it alone). Trainings that a command starts
    (compare) are processes either way."""
    argv = [*args, "--no-progress"] if args and args[0] == "train" else list(args)
    if fresh:
        return subprocess.run(
            [sys.executable, "-m", "td3lab", *argv],
            capture_output=True,
            text=True,
            cwd=cwd,
            timeout=timeout,
        )
    return _in_process(argv, cwd)


def _in_process(argv: list[str], cwd: Path | None) -> subprocess.CompletedProcess:
    """`main(argv)` as a fresh process would run it: stdout and stderr captured, Python's
    warnings shown on that stderr under a new process's filters, td3lab's warn-once lines
    not yet said; the process-wide state a command changes (torch threads, the global RNGs,
    signal handlers, environment variables, the current folder) put back afterwards."""
    import contextlib
    import io
    import random
    import warnings

    import numpy as np
    import torch

    from td3lab import text
    from td3lab.cli import main

    out, err = io.StringIO(), io.StringIO()
    saved = (
        torch.get_num_threads(),
        torch.get_rng_state(),
        np.random.get_state(),
        random.getstate(),
        {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)},
        dict(os.environ),
        os.getcwd(),
        text._warned,
    )

    def show(message, category, filename, lineno, file=None, line=None):
        sys.stderr.write(warnings.formatwarning(message, category, filename, lineno, line))

    text._warned = set()
    try:
        if cwd is not None:
            os.chdir(cwd)
        with (
            contextlib.redirect_stdout(out),
            contextlib.redirect_stderr(err),
            warnings.catch_warnings(),
        ):
            warnings.resetwarnings()  # a new process's filters (python -W none), not pytest's
            for category in (DeprecationWarning, PendingDeprecationWarning, ImportWarning,
                             ResourceWarning):  # fmt: skip
                warnings.simplefilter("ignore", category)
            warnings.filterwarnings("default", category=DeprecationWarning, module="__main__")
            warnings.showwarning = show
            try:
                code = main(list(argv))
            except SystemExit as e:  # argparse's --help and --version, and exits
                if isinstance(e.code, str):
                    print(e.code, file=sys.stderr)
                code = e.code if isinstance(e.code, int) else 0 if e.code is None else 1
    finally:
        threads, torch_rng, np_rng, py_rng, handlers, environ, folder, warned = saved
        os.chdir(folder)
        torch.set_num_threads(threads)
        torch.set_rng_state(torch_rng)
        np.random.set_state(np_rng)
        random.setstate(py_rng)
        for signum, handler in handlers.items():
            signal.signal(signum, handler)
        os.environ.clear()
        os.environ.update(environ)
        text._warned = warned
    return subprocess.CompletedProcess(["td3lab", *argv], code, out.getvalue(), err.getvalue())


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
    """RESUME_TRAIN run once for the session, and once for all of its xdist workers (the
    first to ask trains it into their shared folder, the others wait for it); tests copy it
    before they change anything."""
    from filelock import FileLock

    shared = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):  # a worker's basetemp is in the session's
        shared = shared.parent
    out = shared / "reference" / "run"
    with FileLock(str(shared / "reference.lock")):
        if not (out / "run.json").is_file() or '"finished"' not in (out / "run.json").read_text():
            out.parent.mkdir(exist_ok=True)
            r = run_cli(*RESUME_TRAIN, "--out", str(out), "--force")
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

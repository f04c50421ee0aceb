"""From compare's options to a sweep on the cluster: the Ray options, the plan's first lines,
the connection to Ray (refused in one line before anything is written) and the sweep lock."""

from __future__ import annotations

import contextlib
import logging
import signal
import socket
import sys
import threading
from pathlib import Path
from typing import Any

import ray

from td3lab.errors import UsageError
from td3lab.runfolder import layout
from td3lab.sweep.jobs import populations
from td3lab.sweep.options import CompareOptions
from td3lab.sweep.plan import Planned, plan
from td3lab.sweep.progress import Tally, plan_line, population_line, print_plan, print_warnings
from td3lab.sweep.ray.driver import Options, Sweep, task_gpus
from td3lab.sweep.ray.protocol import DEFAULT_RETRIES
from td3lab.sweep.schedule import progress_every
from td3lab.sweep.trainjob import Command

CONNECT_TIMEOUT_S = 5.0  # the TCP check of --address
INIT_TIMEOUT_S = 60.0  # ray.init after the TCP check answered


def ray_options(options: CompareOptions) -> Options:
    """compare's Ray options, checked (one line for the first that is wrong)."""
    threads = 1 if options.threads is None else options.threads
    if threads < 1:
        raise UsageError("--threads must be at least 1")
    if options.max_concurrent is not None and options.max_concurrent < 1:
        raise UsageError("--max-concurrent must be at least 1")
    retries = DEFAULT_RETRIES if options.max_retries is None else options.max_retries
    if retries < 0:
        raise UsageError("--max-retries must be 0 or more")
    every = progress_every(options)
    return Options(
        threads=threads,
        max_concurrent=options.max_concurrent,
        retries=retries,
        progress_every=every,
        transfer=options.transfer or "auto",
    )


def run(options: CompareOptions, command: Command) -> int:
    """Train the sweep's runs on the cluster; the exit status: 0 when every run finished.
    `command` makes each job's `td3lab train` arguments (cli's `job_arguments`); the nodes
    call it, in their own folders."""
    opts = ray_options(options)
    runs = plan(options)
    print_warnings(runs)
    for p in runs:
        device = str(p.config.get("device", "cpu"))
        if device.startswith("cuda:"):
            raise UsageError(
                f"{p.label}: device {device}: with --backend ray use --device cuda "
                "(Ray gives each run its own GPU)"
            )
    out = Path(options.out)
    todo = [p for p in runs if p.to_train]
    jobs = populations(todo, options, local=False)
    head = plan_line(runs, out)
    per_run = f"each task {opts.threads} CPU(s) × {opts.threads} thread(s)"
    if any(task_gpus(p) for p in todo):
        per_run += " + 1 GPU"
    if any(len(job) > 1 for job in jobs):
        head += f"\n  {population_line(jobs)}; one Ray task each"
    if options.dry_run or not todo:
        print(f"{head}; " + (f"Ray: {per_run}" if todo else "nothing to run"), flush=True)
        if options.dry_run:
            print_plan(runs, jobs)
            return 0
        tally = Tally(runs, out)
        tally.skip_finished(runs)
        return tally.summary()

    where = connect(options.address)  # refused here: nothing written yet
    try:
        _describe_cluster(head, where, per_run, opts, todo)
        layout.sweep_logs(out).mkdir(parents=True, exist_ok=True)
        lock = layout.lock_sweep(out)
        layout.record_command(out, list(options.argv))
        try:
            return Sweep(options, runs, jobs, out, opts, command).run()
        finally:
            if lock is not None:
                lock.close()
    finally:
        with contextlib.suppress(Exception):
            ray.shutdown()


def _describe_cluster(
    head: str, where: str, per_run: str, opts: Options, todo: list[Planned]
) -> None:
    """The plan's line with the cluster's nodes, and a warning if no node can run a task."""
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    cpus = sum(n.get("Resources", {}).get("CPU", 0) for n in nodes)
    gpus = sum(n.get("Resources", {}).get("GPU", 0) for n in nodes)
    cap = f", at most {opts.max_concurrent} at once" if opts.max_concurrent else ""
    print(
        f"{head}; {where}: {len(nodes)} node(s), {cpus:g} CPU(s), {gpus:g} GPU(s); {per_run}{cap}",
        flush=True,
    )
    need_gpu = max(task_gpus(p) for p in todo)
    if not any(
        n.get("Resources", {}).get("CPU", 0) >= opts.threads
        and n.get("Resources", {}).get("GPU", 0) >= need_gpu
        for n in nodes
    ):
        print(
            f"td3lab compare: warning: no node of the cluster has {opts.threads} CPU(s)"
            + (" and a GPU" if need_gpu else "")
            + "; the runs wait until such a node joins",
            file=sys.stderr,
            flush=True,
        )


# ---------------------------------------------------------------------------------- connect


def connect(address: str | None) -> str:
    """ray.init on --address, or a UsageError in one line: before anything is written, and
    in seconds rather than the minutes ray.init spends retrying an address that is dead."""
    target = _bootstrap_target(address)
    if target is not None:
        _check_answers(address, target)
    _init(address)
    return f"Ray at {address or target}" if address or target else "a new Ray instance here"


def _bootstrap_target(address: str | None) -> str | None:
    """The HOST:PORT that `address` stands for (None: Ray starts a new instance)."""
    if address is not None and address.startswith("ray://"):
        raise UsageError(
            "Ray Client addresses (ray://) are not supported: run td3lab compare on a node of "
            "the cluster (the head, say) with --address auto or HOST:PORT"
        )
    try:
        from ray._private.services import canonicalize_bootstrap_address

        return canonicalize_bootstrap_address(address)
    except ImportError:  # pragma: no cover - a Ray without this private helper
        return address
    except ConnectionError:
        raise UsageError(
            f"--address {address}: no running Ray cluster found on this machine; start one "
            "with `ray start --head`, or give HOST:PORT of its head node"
        ) from None
    except ValueError:
        raise UsageError(f"--address must be auto or HOST:PORT, got '{address}'") from None


def _check_answers(address: str | None, target: str) -> None:
    """A TCP connection to the target: an address where nothing listens is refused at once."""
    hostport = _parse_host_port(target)
    if hostport is None:
        raise UsageError(f"--address must be auto or HOST:PORT, got '{address}'")
    try:
        socket.create_connection(hostport, timeout=CONNECT_TIMEOUT_S).close()
    except OSError as e:
        reason = e.strerror or type(e).__name__
        raise UsageError(
            f"no Ray cluster answers at {address or target} ({reason.lower()}); start "
            "one with `ray start --head`, or fix --address"
        ) from None


def _init(address: str | None) -> None:
    shown = address or "the default address"
    try:
        with _time_limit(INIT_TIMEOUT_S):
            ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
    except _InitTimeout:
        with contextlib.suppress(Exception):
            ray.shutdown()
        raise UsageError(
            f"{shown} accepts connections but no Ray cluster answered within "
            f"{INIT_TIMEOUT_S:.0f} s; check --address"
        ) from None
    except (ConnectionError, RuntimeError, ValueError) as e:
        with contextlib.suppress(Exception):
            ray.shutdown()
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise UsageError(f"cannot connect to Ray at {shown}: {first}") from None


def _parse_host_port(address: str) -> tuple[str, int] | None:
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit():
        return None
    return host.strip("[]"), int(port)


class _InitTimeout(Exception):
    pass


@contextlib.contextmanager
def _time_limit(seconds: float):
    """Raise _InitTimeout in the main thread after `seconds` (no limit elsewhere)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def expire(signum: int, frame: Any) -> None:
        raise _InitTimeout

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)

"""`td3lab compare --backend local`: the sweep's jobs as `td3lab train` processes here,
`--workers` at a time. A job is one run, or a population of runs trained as one
computation (`plan.populations`). Each limits its PyTorch threads so that workers × threads never
exceeds the cores: oversubscribed trainings slow each other down far more than they gain
(docs/speed.md)."""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any

from td3lab.runfolder import layout
from td3lab.sweep.plan import (
    Planned,
    auto_workers,
    child_env,
    cpu_cores,
    job_argv,
    job_name,
    last_line,
    launch_argv,
    plan,
    plan_line,
    population_line,
    populations,
    print_plan,
    print_warnings,
    progress_every,
    raise_interrupt,
    threads_per_run,
)
from td3lab.sweep.progress import JobProgress, Tally
from td3lab.text import duration

POLL_S = 0.2
INTERRUPT_GRACE_S = 30.0


def run(args: argparse.Namespace) -> int:
    """Train the sweep's runs here; the exit status: 0 when every run finished."""
    if args.workers is None:
        args.workers = 1
    cores = cpu_cores()
    threads_per_run(args, cores, 1)  # refuse an impossible split before planning
    every = progress_every(args)
    runs = plan(args)
    out = Path(args.out)
    todo = [p for p in runs if p.to_train]
    jobs = populations(todo, args)
    wanted = auto_workers(jobs, cores, args.threads) if args.workers == "auto" else args.workers
    workers = max(1, min(wanted, len(jobs)))
    threads = threads_per_run(args, cores, workers)
    plan_text = f"{workers} worker(s) × {threads} thread(s) on {cores} core(s)"
    print(f"{plan_line(runs, out)}; {plan_text if todo else 'nothing to run'}", flush=True)
    print_warnings(runs)
    if any(len(job) > 1 for job in jobs):
        print(f"  {population_line(jobs)}", flush=True)
    if args.dry_run:
        print_plan(runs, jobs)
        return 0

    env = child_env(threads)
    logs = layout.sweep_logs(out)
    logs.mkdir(parents=True, exist_ok=True)
    lock = layout.lock_sweep(out)  # held until this process exits
    layout.record_command(out, getattr(args, "argv", ["compare"]))
    if todo:
        shown = f"progress every {every:g} s" if every else "no progress lines"
        print(f"  each run's log: {logs}/RUN.log; {shown}", flush=True)

    tally = Tally(runs, out)
    progress = JobProgress(runs, every)
    tally.say = progress.say
    tally.skip_finished(runs)

    pending = deque(jobs)
    running: dict[subprocess.Popen, tuple[list[Planned], float, Path]] = {}
    previous = signal.signal(signal.SIGTERM, raise_interrupt)
    try:
        while pending or running:
            while pending and len(running) < workers:
                job = pending.popleft()
                log = layout.sweep_log(out, job_name(job))
                argv = job_argv(job, args, threads)
                with open(log, "a", encoding="utf-8") as f:
                    f.write(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(argv)}\n")
                    f.flush()
                    # Dying with this process: a killed compare leaves no training behind.
                    proc = subprocess.Popen(
                        launch_argv(argv),
                        stdout=f,
                        stderr=subprocess.STDOUT,
                        stdin=subprocess.DEVNULL,
                        env=env,
                    )
                running[proc] = (job, time.monotonic(), log)
            time.sleep(POLL_S)
            progress.tick([p for job, _, _ in running.values() for p in job])
            for proc in [q for q in running if q.poll() is not None]:
                job, started, log = running.pop(proc)
                elapsed = duration(time.monotonic() - started)
                for p in job:
                    if tally.resumes_alone(job, p, f"exit {proc.returncode}"):
                        pending.append([p])  # its population is gone
                        continue
                    tally.ended(
                        p,
                        proc.returncode == 0,
                        elapsed,
                        last_line(log),
                        f"exit {proc.returncode}",
                        log=log,
                    )
    except KeyboardInterrupt:
        _stop(running)
        print(
            f"td3lab compare: interrupted; {sum(len(j) for j, _, _ in running.values())} "
            "run(s) stopped. "
            "Rerun the same command to continue.",
            file=sys.stderr,
        )
        return 130
    finally:
        progress.close()
        signal.signal(signal.SIGTERM, previous)
        if lock is not None:
            lock.close()
    return tally.summary()


def _stop(running: dict[subprocess.Popen, Any]) -> None:
    """Let the trainings stop themselves (they record their status on SIGINT), then kill."""
    deadline = time.monotonic() + 2.0
    # A Ctrl-C in the terminal has reached the children already; give them a moment first.
    while time.monotonic() < deadline and any(p.poll() is None for p in running):
        time.sleep(POLL_S)
    for proc in running:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
    deadline = time.monotonic() + INTERRUPT_GRACE_S
    for proc in running:
        try:
            proc.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()

"""`td3lab compare --backend local`: the sweep's jobs as `td3lab train` processes here,
`--workers` at a time. A job is one run, or a population of runs trained as one
computation (`jobs.populations`). Each limits its PyTorch threads so that workers × threads
never exceeds the cores: oversubscribed trainings slow each other down far more than they
gain (docs/speed.md)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

from td3lab.runfolder import layout
from td3lab.sweep import process
from td3lab.sweep.jobs import job_name, populations
from td3lab.sweep.options import CompareOptions
from td3lab.sweep.plan import Planned, plan
from td3lab.sweep.process import child_env, last_line, launch_argv, raise_interrupt
from td3lab.sweep.progress import (
    JobProgress,
    Tally,
    plan_line,
    population_line,
    print_plan,
    print_warnings,
    stopped_text,
)
from td3lab.sweep.schedule import auto_workers, cpu_cores, progress_every, threads_per_run
from td3lab.sweep.trainjob import Command, prepare_population, train_job
from td3lab.text import duration

POLL_S = 0.2
INTERRUPT_GRACE_S = 30.0

Arguments = Callable[[list[Planned]], list[str]]  # a job's `td3lab train` arguments


def run(options: CompareOptions, command: Command) -> int:
    """Train the sweep's runs here; the exit status: 0 when every run finished. `command`
    makes each job's `td3lab train` arguments (cli's `job_arguments`)."""
    if options.workers is None:
        options = replace(options, workers=1)
    cores = cpu_cores()
    threads_per_run(options, cores, 1)  # refuse an impossible split before planning
    every = progress_every(options)
    runs = plan(options)
    out = Path(options.out)
    todo = [p for p in runs if p.to_train]
    jobs = populations(todo, options)
    auto = options.workers == "auto"
    wanted = auto_workers(jobs, cores, options.threads) if auto else options.workers
    workers = max(1, min(wanted, len(jobs)))
    threads = threads_per_run(options, cores, workers)
    plan_text = f"{workers} worker(s) × {threads} thread(s) on {cores} core(s)"
    print(f"{plan_line(runs, out)}; {plan_text if todo else 'nothing to run'}", flush=True)
    print_warnings(runs)
    if any(len(job) > 1 for job in jobs):
        print(f"  {population_line(jobs)}", flush=True)
    if options.dry_run:
        print_plan(runs, jobs)
        return 0

    logs = layout.sweep_logs(out)
    logs.mkdir(parents=True, exist_ok=True)
    lock = layout.lock_sweep(out)  # held until this process exits
    layout.record_command(out, list(options.argv))
    if todo:
        print(f"  each run's log: {logs}/RUN.log; {progress_shown(every)}", flush=True)
    pool = Pool(runs, jobs, out, every, workers)
    try:
        stopped = pool.train(lambda job: command(train_job(job, options, threads)), threads)
    finally:
        if lock is not None:
            lock.close()
    return pool.tally.summary() if stopped is None else stopped


def progress_shown(every: float) -> str:
    """How the sweep's progress will show (`JobProgress`): a bar on a terminal, else lines."""
    if not every:
        return "no progress lines"
    return "a progress bar below" if sys.stdout.isatty() else f"progress every {every:g} s"


class Pool:
    """The jobs as processes here, `workers` at a time, each ending judged by its run.json."""

    def __init__(
        self, runs: list[Planned], jobs: list[list[Planned]], out: Path, every: float, workers: int
    ) -> None:
        self.out, self.workers = out, workers
        self.tally = Tally(runs, out)
        self.progress = JobProgress(runs, every)
        self.tally.say = self.progress.say
        self.tally.skip_finished(runs)
        self.pending = deque(jobs)
        self.running: dict[subprocess.Popen, tuple[list[Planned], float, Path]] = {}

    def train(self, arguments: Arguments, threads: int) -> int | None:
        """Run every job, `arguments(job)` its `td3lab train` arguments; None once all have
        ended, 130 when interrupted."""
        env = child_env(threads)
        previous = signal.signal(signal.SIGTERM, raise_interrupt)
        try:
            while self.pending or self.running:
                while self.pending and len(self.running) < self.workers:
                    self._start(self.pending.popleft(), arguments, env)
                time.sleep(POLL_S)
                self.progress.tick([p for job, _, _ in self.running.values() for p in job])
                self._reap()
        except KeyboardInterrupt:
            _stop(self.running)
            runs = [p for job, _, _ in self.running.values() for p in job]
            print(
                f"td3lab compare: interrupted; {stopped_text(runs)}. Rerun the same command "
                "to continue.",
                file=sys.stderr,
            )
            return 130
        finally:
            self.progress.close()
            signal.signal(signal.SIGTERM, previous)
        return None

    def _start(self, job: list[Planned], arguments: Arguments, env: dict[str, str]) -> None:
        log = layout.sweep_log(self.out, job_name(job))
        prepare_population(job)
        argv = [*process.TRAIN_COMMAND, *arguments(job)]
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
        self.running[proc] = (job, time.monotonic(), log)

    def _reap(self) -> None:
        """Judge the jobs that have ended; a member whose population is gone trains on alone."""
        for proc in [q for q in self.running if q.poll() is not None]:
            job, started, log = self.running.pop(proc)
            elapsed = duration(time.monotonic() - started)
            exit_text = f"exit {proc.returncode}"
            for p in job:
                if self.tally.resumes_alone(job, p, exit_text):
                    self.pending.append([p])  # its population is gone
                    continue
                self.tally.ended(
                    p, proc.returncode == 0, elapsed, last_line(log), exit_text, log=log
                )


def _stop(running: dict[subprocess.Popen, Any]) -> None:
    """Let the trainings stop themselves (they record their status on SIGINT), then kill.
    A second Ctrl-C or SIGTERM meanwhile is ignored: this process ending would kill the
    trainings (they die with it) while they write their checkpoints, and the stop takes
    at most INTERRUPT_GRACE_S."""
    shielded = (signal.SIGINT, signal.SIGTERM)
    previous = {sig: signal.signal(sig, signal.SIG_IGN) for sig in shielded}
    try:
        _stop_trainings(running)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _stop_trainings(running: dict[subprocess.Popen, Any]) -> None:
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

"""The driver's loop: submit the tasks, write what they send into --out, report, and stop
them on Ctrl-C. The driver is the only writer of --out."""

from __future__ import annotations

import contextlib
import signal
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import ray
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

import td3lab
from td3lab.runfolder import layout
from td3lab.runfolder.files import atomic_write_bytes
from td3lab.runfolder.transfer import checkpoint_names, folder_snapshot, write_files
from td3lab.sweep.jobs import job_name
from td3lab.sweep.options import CompareOptions
from td3lab.sweep.plan import Planned
from td3lab.sweep.process import last_line, raise_interrupt
from td3lab.sweep.progress import Tally, job_line, projection_line, stopped_text
from td3lab.sweep.ray.hub import Hub
from td3lab.sweep.ray.node import TrainingDied, train_task
from td3lab.sweep.ray.protocol import (
    CALL_TIMEOUT_S,
    INTERRUPT_GRACE_S,
    POLL_S,
    PUSH_TIMEOUT_S,
    Hello,
    Progress,
    Push,
    TaskSpec,
)
from td3lab.sweep.ray.runs import (
    AttemptRecord,
    RunState,
    ended_suffix,
    progress_line,
    retry_note,
    started_line,
)
from td3lab.sweep.trainjob import Command, prepare_population, train_job
from td3lab.text import duration


@dataclass(frozen=True)
class Options:
    """The Ray options of compare, checked."""

    threads: int  # per run, and the CPUs each task declares
    max_concurrent: int | None  # None: as many as the cluster has room for
    retries: int
    progress_every: float
    transfer: str  # auto, stream or shared


def task_gpus(p: Planned) -> int:
    """The GPUs a run's task declares."""
    device = str(p.config.get("device", "cpu"))
    return 1 if device.startswith("cuda") else 0


def append_bytes(path: Path, data: bytes) -> None:
    """Append to a log atomically: the old content and the new, written and renamed."""
    try:
        old = path.read_bytes()
    except FileNotFoundError:
        old = b""
    atomic_write_bytes(path, old + data)


@contextlib.contextmanager
def interrupts_held() -> Iterator[None]:
    """Ctrl-C or SIGTERM waits for the end of the block, then raises KeyboardInterrupt; a
    second one raises at once. The driver takes messages off the hub inside it: an
    interrupt between the take and the writes would lose files that no task sends again
    (a task counts a file as sent once the hub has it), leaving a checkpoint in --out that
    has seen more CSV rows than --out holds."""
    held: list[int] = []

    def hold(signum: int, frame: Any) -> None:
        if held:
            raise KeyboardInterrupt
        held.append(signum)

    previous = {s: signal.signal(s, hold) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    if held:
        raise KeyboardInterrupt


class Sweep:
    """The driver's loop: submit tasks, write what they send, report, stop on Ctrl-C."""

    def __init__(
        self,
        options: CompareOptions,
        runs: list[Planned],
        jobs: list[list[Planned]],
        out: Path,
        opts: Options,
        command: Command,
    ) -> None:
        self.options, self.runs, self.out, self.opts = options, runs, out, opts
        self.command = command
        self.tally = Tally(runs, out)
        self.pending = list(jobs)
        todo = [p for job in jobs for p in job]
        self.states = {p.folder.name: RunState(p) for p in todo}
        self.running: dict[str, RunState] = {}
        self.token = uuid.uuid4().hex
        self.marker = layout.shared_marker(self.token)
        config = options.config
        self.config_toml = Path(config).read_bytes() if config is not None else None
        self.last_progress = time.monotonic()
        self.start = {p.folder.name: layout.resume_step(p.folder) for p in todo}
        self.projected = False
        self.total = sum(p.total_steps - self.start[p.folder.name] for p in todo)

    # ---------------------------------------------------------------- setup
    def _spec(self, job: list[Planned]) -> TaskSpec:
        """The task of a job. Which of its trainings runs, the new or the resumed, only the
        node knows (a retry finds what the last attempt sent back)."""
        options, threads = self.options, self.opts.threads
        if len(job) == 1:
            new = train_job(job, options, threads, resume=False)
            resume = train_job(job, options, threads, resume=True)
        else:  # a population: every member's folder holds its config.json from here on
            prepare_population(job)
            new = resume = train_job(job, options, threads)
        return TaskSpec(
            name=job_name(job),
            members=[p.folder.name for p in job],
            new=new,
            resume=resume,
            command=self.command,
            threads=threads,
            config_toml=self.config_toml,
            out=str(self.out.resolve()),
            transfer=self.opts.transfer,
            marker=self.marker,
            token=self.token,
            version=td3lab.__version__,
        )

    def _submit(self, job: list[Planned]) -> None:
        spec = self._spec(job)
        ref = train_task.options(
            num_cpus=self.opts.threads,
            num_gpus=task_gpus(job[0]),
            max_retries=self.opts.retries,
            retry_exceptions=[TrainingDied],
            name=f"td3lab:{spec.name}",
        ).remote(spec, self.hub)
        for p in job:
            st = self.states[p.folder.name]
            st.ref, st.log = ref, spec.name
            self.running[st.name] = st

    # ---------------------------------------------------------------- events
    def _on_hello(self, st: RunState, attempt: str, hello: Hello) -> None:
        folder = st.p.folder
        ckpts = checkpoint_names(folder)
        from_step = layout.checkpoint_step(ckpts[-1]) if ckpts else 0
        if st.attempts and not st.attempts[-1].ended:
            st.attempts[-1].ended = "its worker process or node was lost"
        st.attempts.append(AttemptRecord(attempt, hello.node, from_step, hello.mode))
        st.progress = Progress(steps=from_step)
        if st.started is None:
            st.started = time.monotonic()
        if hello.mode == "stream":
            st.snapshot = ray.put(folder_snapshot(folder))
        else:
            st.snapshot = None
        ray.get(
            self.hub.fulfil.remote(st.name, attempt, [st.snapshot]),
            timeout=CALL_TIMEOUT_S,
        )
        print(started_line(st), flush=True)

    def _on_push(self, st: RunState, attempt: str, push: Push) -> None:
        if not st.attempts or st.attempts[-1].id != attempt:
            return
        st.snapshot = None  # the task has its folder: the driver's copy may go
        if push.files is not None:
            write_files(st.p.folder, push.files, push.kept)
        if push.log:
            append_bytes(layout.sweep_log(self.out, st.log), push.log)
        st.progress = push.progress or st.progress
        if push.died:
            st.attempts[-1].ended = push.died

    def _drain(self) -> int:
        """Write everything the tasks have sent so far; how many messages that was."""
        total = 0
        while True:
            with interrupts_held():
                events = ray.get(self.hub.take.remote(), timeout=PUSH_TIMEOUT_S)
                for kind, name, attempt, message in events:
                    st = self.states.get(name)
                    if st is None:
                        continue
                    if kind == "hello":
                        self._on_hello(st, attempt, message)
                    else:
                        self._on_push(st, attempt, message)
            total += len(events)
            if not events:
                return total

    # ---------------------------------------------------------------- outcomes
    def _collect(self, timeout: float = 0.0) -> list[RunState]:
        """The running tasks that have ended, each with its outcome."""
        refs: dict[Any, list[RunState]] = {}
        for st in self.running.values():
            refs.setdefault(st.ref, []).append(st)
        if not refs:
            return []
        ready, _ = ray.wait(list(refs), num_returns=len(refs), timeout=timeout)
        ended = []
        for ref in ready:
            members = refs[ref]
            outcome = self._outcome(ref, members[0])
            for st in members:
                st.outcome = outcome
            ended += members
        return ended

    def _outcome(self, ref: Any, st: RunState) -> tuple[bool, str, str]:
        """An ended task's outcome: ok, why, exit text."""
        try:
            result = ray.get(ref, timeout=CALL_TIMEOUT_S)
            rc = result.returncode
            why = last_line(layout.sweep_log(self.out, st.log))
            return (rc == 0, why, f"exit {rc}")
        except ray.exceptions.TaskCancelledError:
            return (False, "cancelled", "cancelled")
        except ray.exceptions.RayTaskError as e:
            cause = getattr(e, "cause", None) or e
            text = str(cause).strip().splitlines()
            # Retries spent on a training that died: its own exit says whether a signal
            # stopped it, as the local backend's does.
            rc = getattr(cause, "returncode", None) if isinstance(cause, TrainingDied) else None
            return (
                False,
                text[-1] if text else type(cause).__name__,
                f"exit {rc}" if isinstance(rc, int) else "task failed",
            )
        except ray.exceptions.RayError as e:
            text = str(e).strip().splitlines()
            first = text[0][:200] if text else ""
            return (False, f"{type(e).__name__}: {first}", "lost")

    def _finish(self, ended: list[RunState]) -> None:
        for st in ended:
            self.running.pop(st.name, None)
            st.snapshot = None
            ok, why, exit_text = st.outcome or (False, "", "?")
            elapsed = duration(time.monotonic() - st.started) if st.started else "—"
            if len(st.attempts) > 1:
                self.tally.notes.append(retry_note(st))
            log = layout.sweep_log(self.out, st.log or st.name)
            self.tally.ended(st.p, ok, elapsed, why, exit_text, ended_suffix(st), log=log)

    def _print_progress(self) -> None:
        every = self.opts.progress_every
        now = time.monotonic()
        if not every or now - self.last_progress < every:
            return
        self.last_progress = now
        done = sum(
            max(0, (st.progress.steps if st.progress else self.start[name]) - self.start[name])
            for name, st in self.states.items()
        )
        rate = sum(st.rate for st in self.running.values()) or None
        if rate and not self.projected:
            self.projected = True
            print(projection_line(done, self.total, rate), flush=True)
        print(job_line(done, self.total, rate), flush=True)
        waiting = 0
        for st in sorted(self.running.values(), key=lambda s: s.p.label):
            if not st.attempts:
                waiting += 1
                continue
            print(progress_line(st), flush=True)
        if waiting or self.pending:
            print(
                f"  {waiting + sum(len(job) for job in self.pending)} run(s) waiting for a "
                "free node",
                flush=True,
            )

    # ---------------------------------------------------------------- the loop
    def run(self) -> int:
        marker = self._start()
        previous = signal.signal(signal.SIGTERM, raise_interrupt)
        try:
            self._loop()
        except KeyboardInterrupt:
            return self._interrupted()
        except ray.exceptions.RayError as e:
            first = (str(e).strip().splitlines() or [type(e).__name__])[0][:200]
            print(
                f"td3lab compare: lost the Ray cluster ({type(e).__name__}: {first}); "
                "rerun the same command to resume from the checkpoints in --out",
                file=sys.stderr,
            )
            self._cancel(force=True)
            return 1
        finally:
            signal.signal(signal.SIGTERM, previous)
            marker.unlink(missing_ok=True)
        return self.tally.summary()

    def _start(self) -> Path:
        """Start the hub next to the driver, write the shared marker, report the runs
        already finished; the marker's path, to remove at the end."""
        driver_node = ray.get_runtime_context().get_node_id()
        strategy = NodeAffinitySchedulingStrategy(node_id=driver_node, soft=True)
        self.hub = Hub.options(scheduling_strategy=strategy).remote()
        # Markers of a compare killed before its end.
        for old in layout.shared_markers(self.out):
            old.unlink(missing_ok=True)
        marker = layout.sweep_logs(self.out) / self.marker
        if self.opts.transfer != "stream":
            atomic_write_bytes(marker, self.token.encode())
        self.tally.skip_finished(self.runs)
        return marker

    def _loop(self) -> None:
        while self.pending or self.running:
            tasks = len({id(st.ref) for st in self.running.values()})
            cap = self.opts.max_concurrent or len(self.pending) + tasks
            while self.pending and tasks < cap:
                self._submit(self.pending.pop(0))
                tasks += 1
            got = self._drain()
            ended = self._collect()
            if ended:
                self._drain()  # what the ended tasks sent last
                self._finish(ended)
            self._print_progress()
            if not got and not ended:
                time.sleep(POLL_S)

    def _cancel(self, force: bool) -> None:
        # Not recursive: that would also cancel the task's own calls to the hub, the one
        # sending its last checkpoint included.
        # One cancel per task: a population's members share theirs, and a second cancel
        # would interrupt the training's own checkpoint on the way out.
        for ref in {id(st.ref): st.ref for st in self.running.values()}.values():
            with contextlib.suppress(Exception):
                ray.cancel(ref, force=force, recursive=False)

    def _interrupted(self) -> int:
        print(
            f"td3lab compare: interrupted; stopping {len(self.running)} run(s): each saves a "
            "checkpoint and sends it back first (Ctrl-C again to stop at once)",
            file=sys.stderr,
            flush=True,
        )
        self.pending.clear()
        self._cancel(force=False)
        deadline = time.monotonic() + INTERRUPT_GRACE_S + 15
        runs = [st.p for st in self.running.values()]
        try:
            while self.running and time.monotonic() < deadline:
                self._drain()
                ended = self._collect(timeout=POLL_S)
                if ended:
                    self._drain()
                    for st in ended:
                        self.running.pop(st.name, None)
            self._drain()
        except KeyboardInterrupt:
            pass
        except ray.exceptions.RayError:
            pass
        self._cancel(force=True)
        print(
            f"td3lab compare: interrupted; {stopped_text(runs)}. Rerun the same command "
            "to continue.",
            file=sys.stderr,
        )
        return 130

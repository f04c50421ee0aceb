"""What a sweep shows, for either executor: its plan before it starts (the runs, the jobs,
the config warnings), the job's and each run's progress while it runs, one line per run as
it ends, and the summary."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

from td3lab.runfolder import layout
from td3lab.sweep.plan import Planned, diverged_text
from td3lab.text import duration


def _steps(p: Planned) -> str:
    done = layout.read_status(p.folder).get("steps_done", 0)
    total = p.config.get("total_steps", "?")
    return f"{done:,}/{total:,}" if isinstance(done, int) and isinstance(total, int) else "?"


def config_warnings(runs: list[Planned]) -> list[str]:
    """Each config warning (`config.warnings_for`) once, with how many runs it concerns."""
    from td3lab.config import from_dict, warnings_for

    found: dict[str, int] = {}
    for p in runs:
        for w in warnings_for(from_dict(p.config)):
            found[w] = found.get(w, 0) + 1
    return [f"{w} ({n} of {len(runs)} runs)" for w, n in found.items()]


def plan_line(runs: list[Planned], out: Path) -> str:
    """`td3lab compare: 15 run(s) into OUT: 3 finished, 1 unfinished, 11 new`."""
    counts = {s: sum(p.state == s for p in runs) for s in ("finished", "unfinished", "new")}
    diverged = sum(p.state == "diverged" for p in runs)
    extends = extension_line(runs)
    return (
        f"td3lab compare: {len(runs)} run(s) into {out}: {counts['finished']} finished, "
        f"{counts['unfinished']} unfinished, {counts['new']} new"
        + (f", {diverged} diverged (skipped)" if diverged else "")
        + (f"; {extends}" if extends else "")
    )


def extension_line(runs: list[Planned]) -> str | None:
    """`extends 15 runs from 300,000 to 1,000,000 steps`, by the totals they had; None when
    no run is extended."""
    groups: dict[tuple[int, int], int] = {}
    for p in runs:
        if p.extends_from is not None:
            key = (p.extends_from, p.total_steps)
            groups[key] = groups.get(key, 0) + 1
    parts = [
        f"{n} run{'s' if n > 1 else ''} from {old:,} to {new:,} steps"
        for (old, new), n in sorted(groups.items())
    ]
    return f"extends {', '.join(parts)}" if parts else None


def print_plan(runs: list[Planned], jobs: list[list[Planned]]) -> None:
    """What --dry-run prints: the finished runs, then the jobs in the order they start,
    each run with its state, its steps so far, the time it has left at its own rate
    (`time_left`) and its folder."""
    for p in runs:
        if p.state == "finished":
            print(f"  {p.label}: finished -> {p.folder}")
        elif p.state == "diverged":
            print(f"  {p.label}: {diverged_text(p)}")
    for i, job in enumerate(jobs, 1):
        together = f" (population of {len(job)})" if len(job) > 1 else ""
        for p in job:
            done = layout.resume_step(p.folder) if p.state == "unfinished" else 0
            steps = f", resumes at {done:,}/{p.total_steps:,} steps" if done else ""
            if p.extends_from is not None:
                steps += f", extends from {p.extends_from:,}"
            if p.state == "unfinished":
                steps += time_left(p.folder, p.total_steps - done)
            print(f"  {i}. {p.label}: {p.state}{steps}{together} -> {p.folder}")


def time_left(run: Path, steps: int) -> str:
    """`, 2 h 10 min left at its 20.1 steps/s over its last 50,000 steps`: at the rate of
    its recent evaluations where it has some past learning_starts; else at run.json's rate
    over the whole run (`so far`), random steps and starts included."""
    recent = layout.recent_rate(run)
    if recent is not None:
        rate, over = recent
        span = f"over its last {over:,} steps"
        return f", {duration(steps / rate)} left at its {rate:,.1f} steps/s {span}"
    rate = layout.read_status(run).number("steps_per_s")
    return f", {duration(steps / rate)} left at its {rate:,.1f} steps/s so far" if rate else ""


def print_warnings(runs: list[Planned]) -> None:
    for warning in config_warnings(runs):
        print(f"td3lab compare: warning: {warning}", file=sys.stderr, flush=True)


def population_line(jobs: list[list[Planned]]) -> str:
    """`populations: 5 jobs (3, 3, 3, 3, 3 runs); each trains its runs as one computation`."""
    sizes = ", ".join(str(len(job)) for job in jobs)
    return (
        f"populations: {len(jobs)} job(s) of {sizes} run(s); each trains its runs as one "
        "batched computation (--population off: one training per run)"
    )


class JobProgress:
    """What a long comparison shows while it runs: for each running run its steps, steps/s,
    last evaluation and ETA, and for the whole job the steps done, the rate and the ETA.
    A bar on a terminal; otherwise (a log, `make train > job.log`) one block of lines
    every `every` seconds. Rates are measured from what each run has written so far."""

    def __init__(self, runs: list[Planned], every: float) -> None:
        self.every = every
        self.todo = [p for p in runs if p.to_train]
        self.start = {p.folder: layout.resume_step(p.folder) for p in self.todo}
        self.total = sum(p.total_steps - self.start[p.folder] for p in self.todo)
        # (time, steps) of each run when first seen and when first seen to have moved on
        self.seen: dict[Path, tuple[float, int]] = {}
        self.moving: dict[Path, tuple[float, int]] = {}
        self.job_first: tuple[float, int] | None = None  # (time, steps) of the job's first step
        self.last = time.monotonic()
        self.projected = False
        self.bar = None
        if every > 0 and sys.stdout.isatty():
            from tqdm import tqdm

            self.bar = tqdm(
                total=self.total,
                unit="step",
                dynamic_ncols=True,
                smoothing=0.1,
                file=sys.stdout,
            )

    def _run(self, p: Planned, now: float) -> dict[str, Any]:
        """A run's progress; its rate from the first step it was seen to take (so that the
        start of a process, its imports and compiling, do not count as training)."""
        progress = layout.read_progress(p.folder)
        first = self.seen.setdefault(p.folder, (now, progress["steps"]))
        if progress["steps"] != first[1] and p.folder not in self.moving:
            self.moving[p.folder] = (now, progress["steps"])
        since, base = self.moving.get(p.folder, (now, progress["steps"]))
        done = progress["steps"] - base
        progress["steps_per_s"] = done / (now - since) if done > 0 and now > since else None
        return progress

    def tick(self, running: list[Planned]) -> None:
        """Called from the loop; draws when the interval has passed (a bar: every second).
        What the runs write is read as it is being written: nothing it holds may stop the
        job, so a row that cannot be read shows as no progress."""
        try:
            self._tick(running)
        except Exception:  # noqa: BLE001 - a display, never a reason to abandon trainings
            pass

    def _tick(self, running: list[Planned]) -> None:
        """The job's rate is over the whole job so far, starts and evaluations included."""
        now = time.monotonic()
        interval = 1.0 if self.bar is not None else self.every
        if not self.every or now - self.last < interval:
            return
        self.last = now
        states = {p.folder: self._run(p, now) for p in running}
        steps = {
            p.folder: (states.get(p.folder) or layout.read_progress(p.folder))["steps"]
            for p in self.todo
        }
        done = sum(max(0, steps[p.folder] - self.start[p.folder]) for p in self.todo)
        if done and self.job_first is None:
            self.job_first = (now, done)
        rate = None
        if self.job_first is not None and now > self.job_first[0] and done > self.job_first[1]:
            rate = (done - self.job_first[1]) / (now - self.job_first[0])
        measured = now - self.job_first[0] if self.job_first else 0.0
        if rate and not self.projected and measured >= min(30.0, 2 * self.every):
            self.projected = True
            self.say(projection_line(done, self.total, rate))
        runs = [self._line(p, states[p.folder]) for p in running]
        if self.bar is not None:
            self.bar.n = min(done, self.total)
            self.bar.set_postfix_str(" | ".join(runs), refresh=False)
            self.bar.refresh()
            return
        print(job_line(done, self.total, rate), flush=True)
        for line in runs:
            print(f"  {line}", flush=True)

    @staticmethod
    def _line(p: Planned, s: dict[str, Any]) -> str:
        total, rate = p.total_steps, s["steps_per_s"]
        line = f"{p.label}: {s['steps']:,}/{total:,} steps"
        line += f", {rate:,.0f} steps/s" if rate else ", — steps/s"
        if s["eval"] is not None:
            line += f", last eval {s['eval']:.1f} at step {s['eval_step']:,}"
        else:
            line += ", no evaluation yet"
        eta = (total - s["steps"]) / rate if rate else None
        return f"{line}, ETA {duration(eta)}"

    def say(self, text: str) -> None:
        """A line that must not be drawn over by the bar."""
        if self.bar is not None:
            self.bar.write(text, file=sys.stdout)
        else:
            print(text, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def job_line(done: int, total: int, rate: float | None) -> str:
    """`progress: 12,000/3,000,000 steps (0.4%), 395 steps/s, ETA 2 h 06 min`."""
    share = f"{100 * done / total:.1f}%" if total else "—"
    line = f"progress: {done:,}/{total:,} steps ({share})"
    line += f", {rate:,.0f} steps/s" if rate else ", — steps/s"
    eta = (total - done) / rate if rate else None
    return f"{line}, ETA {duration(eta)}"


def projection_line(done: int, total: int, rate: float) -> str:
    """Said once, at the job's first measured rate: how long the whole job will take."""
    return (
        f"td3lab compare: projected total {duration(total / rate)} for {total:,} steps at "
        f"the first measured {rate:,.0f} steps/s; ETA now {duration((total - done) / rate)}"
    )


# How a training ends when it is stopped: its own exit on SIGINT or SIGTERM, death by one
# of them before its handler is set, or a cancelled Ray task. A SIGKILL (the OOM killer) or
# a crash is no stop, though the run.json of an earlier stop may still say "interrupted".
STOP_EXITS = ("exit 130", "exit 143", "exit -2", "exit -15", "cancelled")
DIVERGED_EXIT = "exit 3"  # a run diverged (a population: one of its members)


class Tally:
    """What became of each run: one line as each ends, then the summary and exit status."""

    def __init__(self, runs: list[Planned], out: Path) -> None:
        self.total = len(runs)
        self.out = out
        self.done = 0
        self.results: dict[str, list[Planned]] = {
            "finished": [],
            "skipped": [],
            "stopped": [],
            "failed": [],
            "diverged": [],
        }
        self.notes: list[str] = []  # extra summary lines (the Ray backend's retries)
        self.say = lambda text: print(text, flush=True)  # a progress bar's, while there is one

    def report(self, p: Planned, text: str) -> None:
        self.done += 1
        self.say(f"[{self.done}/{self.total}] {p.label}: {text}")

    def skip_finished(self, runs: list[Planned]) -> None:
        for p in runs:
            if p.state == "finished":
                self.results["skipped"].append(p)
                self.report(p, f"already finished ({_steps(p)} steps), skipped")
            elif p.state == "diverged":
                self.results["diverged"].append(p)
                self.report(p, diverged_text(p))

    def resumes_alone(self, job: list[Planned], p: Planned, exit_text: str) -> bool:
        """Whether `p` was checkpointed and stopped because another member of its
        population diverged (then said here): the executor trains it on, alone."""
        stopped = (
            len(job) > 1
            and exit_text == DIVERGED_EXIT
            and layout.read_status(p.folder).state == "interrupted"
        )
        if stopped:
            self.say(
                f"  {p.label}: stopped at {_steps(p)} steps, a member of its population "
                "diverged; it goes on alone"
            )
        return stopped

    def ended(
        self,
        p: Planned,
        ok: bool,
        elapsed: str,
        why: str,
        exit_text: str,
        suffix: str = "",
        log: Path | None = None,
    ) -> None:
        """Judge a run that ended by its run.json, as `td3lab train` left it. `log`: its
        job's log (a population's is shared), by default the run's own."""
        status = layout.read_status(p.folder)
        if ok and status.get("status") == "finished":
            self.results["finished"].append(p)
            self.report(p, f"finished ({_steps(p)} steps) in {elapsed}{suffix}")
        elif status.state == "diverged":
            self.results["diverged"].append(p)
            log = log or layout.sweep_log(self.out, p.folder.name)
            self.report(
                p, f"DIVERGED after {elapsed}{suffix}: {status.text('reason')} [log: {log}]"
            )
        elif status.get("status") == "interrupted" and exit_text in STOP_EXITS:
            # Stopped by a signal after a checkpoint: the next compare resumes it. A run.json
            # left "interrupted" by an earlier stop says nothing of an attempt that failed.
            self.results["stopped"].append(p)
            self.report(p, f"stopped by a signal at {_steps(p)} steps after {elapsed}{suffix}")
        elif status.state == "interrupted" and exit_text == DIVERGED_EXIT:
            # Its population stopped when another member diverged; it is checkpointed.
            self.results["stopped"].append(p)
            self.report(
                p,
                f"stopped at {_steps(p)} steps after {elapsed}{suffix}: a member of its "
                "population diverged; the next compare resumes it alone",
            )
        else:
            self.results["failed"].append(p)
            log = log or layout.sweep_log(self.out, p.folder.name)
            self.report(
                p,
                f"FAILED ({exit_text}, {status.get('status', 'no run.json')}, "
                f"{_steps(p)} steps) after {elapsed}{suffix}: {why} [log: {log}]",
            )

    def summary(self) -> int:
        r = self.results
        print(
            f"td3lab compare: {len(r['finished'])} trained, {len(r['skipped'])} skipped "
            f"(already finished), {len(r['stopped'])} stopped, {len(r['failed'])} failed"
            + (f", {len(r['diverged'])} diverged" if r["diverged"] else ""),
            flush=True,
        )
        for line in self.notes:
            print(f"  {line}")
        for p in r["failed"]:
            log = layout.sweep_log(self.out, p.folder.name)
            print(f"  failed: {p.label} -> {p.folder} (log: {log})")
        for p in r["diverged"]:
            print(f"  diverged: {p.label} -> {p.folder} (a rerun skips it)")
        if r["stopped"] or r["failed"]:
            print("  rerun the same command to resume unfinished runs")
        print(f"  report: td3lab report {self.out}", flush=True)
        return 1 if r["stopped"] or r["failed"] or r["diverged"] else 0


def stopped_text(runs: list[Planned]) -> str:
    """What a stop of `runs`, the ones training when it came, did: "2 run(s) stopped", and
    those that finished before they could be stopped."""
    done = sum(layout.read_status(p.folder).finished(p.total_steps) for p in runs)
    return f"{len(runs) - done} run(s) stopped" + (f", {done} finished meanwhile" if done else "")

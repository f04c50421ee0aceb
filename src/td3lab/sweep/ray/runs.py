"""What the driver knows of each run it trains, and the lines it prints about one."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from td3lab.runfolder import layout
from td3lab.sweep.plan import Planned
from td3lab.sweep.ray.protocol import Progress


@dataclass
class AttemptRecord:
    """One attempt of a run, as its hello told the driver."""

    id: str
    node: str
    from_step: int  # the newest checkpoint in --out when it started
    mode: str  # stream or shared
    ended: str | None = None  # why it ended, when its training died or its worker was lost


@dataclass
class RunState:
    p: Planned
    ref: Any = None  # its task's ObjectRef (a population's members share one)
    started: float | None = None  # when its first attempt said hello
    attempts: list[AttemptRecord] = field(default_factory=list)
    progress: Progress | None = None  # None until its first attempt says hello
    snapshot: Any = None  # the ObjectRef of the folder sent to the current attempt
    log: str = ""  # the name of its job's log (the run's own, or its population's)
    outcome: tuple[bool, str, str] | None = None  # ok, why, exit text

    @property
    def name(self) -> str:
        return self.p.folder.name

    @property
    def rate(self) -> float:
        """The current attempt's steps/s, 0 while unknown."""
        return (self.progress.steps_per_s if self.progress else None) or 0


def started_line(st: RunState) -> str:
    """`  started RUN on NODE: new`, or what it resumes from."""
    n, last = len(st.attempts), st.attempts[-1]
    if n > 1:
        what = f"retry {n - 1}: resuming from step {last.from_step:,}"
    elif last.from_step or layout.is_run_folder(st.p.folder):
        what = f"resuming from step {last.from_step:,}"
    else:
        what = "new"
    mode = " (shared --out)" if last.mode == "shared" else ""
    return f"  started {st.p.label} on {last.node}{mode}: {what}"


def ended_suffix(st: RunState) -> str:
    """Where the run ended, and its retries: the end of its line as it ends."""
    if not st.attempts:
        return ""
    suffix = f" on {st.attempts[-1].node}"
    retries = len(st.attempts) - 1
    if retries:
        steps = ", ".join(f"{a.from_step:,}" for a in st.attempts[1:])
        suffix += f", retried {retries}× (resumed from step {steps})"
    return suffix


def retry_note(st: RunState) -> str:
    """The summary's line for a retried run: each attempt, where and from which step."""
    parts = []
    for i, a in enumerate(st.attempts, 1):
        start = f"from step {a.from_step:,}" if a.from_step else "from step 0"
        text = f"attempt {i} on {a.node} {start}"
        if a.ended and i < len(st.attempts):
            text += f", ended: {a.ended}"
        parts.append(text)
    return f"retried: {st.p.label}: " + "; ".join(parts)


def progress_line(st: RunState) -> str:
    """A running run's progress line: steps, rate, last evaluation, node."""
    pr, total = st.progress or Progress(steps=0), st.p.config.get("total_steps", 0)
    rate = pr.steps_per_s
    line = f"  {st.p.label}: {pr.steps:,}/{total:,} steps"
    line += f", {rate:,.0f} steps/s" if rate else ", — steps/s"
    if pr.eval is not None:
        line += f", last eval {pr.eval:.1f} at step {pr.eval_step:,}"
    else:
        line += ", no evaluation yet"
    n = len(st.attempts)
    line += f" [{st.attempts[-1].node}" + (f", attempt {n}]" if n > 1 else "]")
    return line

"""The run folder's format (docs/run-folder.md): every file name, the CSV headers, run.json,
the finished rule, the locks. The trainer, compare's executors and the report all reach a
run folder through this module; no other module spells a file name.

No torch here: compare and its progress lines import this module, and must start fast.
"""

from __future__ import annotations

import errno
import fcntl
import json
import math
import os
import re
import shlex
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from td3lab.errors import UsageError
from td3lab.runfolder.files import atomic_write_text, last_row, read_csv, write_json
from td3lab.text import number

CONFIG = "config.json"
STATUS = "run.json"
LOCK = ".lock"
TENSORBOARD = "tb"
CHECKPOINTS = "checkpoints"
BEST = "best.safetensors"
DAMAGED_SUFFIX = ".damaged"  # a checkpoint set aside by resume (docs/checkpoints.md)
CHECKPOINT_NAME = re.compile(r"^step-(\d+)\.safetensors$")

# The three metric logs, `NAME.csv`, and their headers.
LOGS: dict[str, list[str]] = {
    "episodes": ["step", "episode", "return", "length", "exploration_sigma", "wall_time"],
    "evals": [
        "step", "return_mean", "return_std", "return_min", "return_max", "length_mean",
        "truncated_fraction", "q_estimate", "q_min_estimate", "discounted_return", "wall_time",
    ],
    "train": [
        "step", "updates", "critic_loss", "actor_loss", "q_mean", "critic_disagreement",
        "encoder_loss", "updates_per_s", "wall_time",
    ],
}  # fmt: skip
# What training writes into a run folder, and nothing else may (`runfolder.paths`): its
# files, and the folders whose whole content is its own.
OWN_NAMES = frozenset(
    {CONFIG, STATUS, LOCK, TENSORBOARD, CHECKPOINTS, BEST, *(f"{name}.csv" for name in LOGS)}
)
# What a published result keeps of each run (docs/results/): all that `td3lab report`
# reads. Checkpoints, the best policy and TensorBoard files stay behind.
METRIC_FILES = frozenset({CONFIG, STATUS, *(f"{name}.csv" for name in LOGS)})
STATUSES = ("running", "finished", "interrupted", "failed", "diverged")

# What compare keeps beside the run folders under --out.
SWEEP_LOGS = "logs"
SWEEP_LOCK = "compare.lock"
COMMANDS = "commands.txt"  # every compare command started on --out, one line each


def log_path(run: Path, name: str) -> Path:
    """`episodes`, `evals` or `train`: the CSV's path."""
    return Path(run) / f"{name}.csv"


def checkpoint_name(step: int) -> str:
    return f"step-{step:09d}.safetensors"


def checkpoint_step(name: str) -> int | None:
    """The step in a checkpoint's file name, None for any other name."""
    m = CHECKPOINT_NAME.match(name)
    return int(m.group(1)) if m else None


def checkpoint_dir(run: Path) -> Path:
    return Path(run) / CHECKPOINTS


def list_checkpoints(run: Path) -> list[Path]:
    """Complete checkpoints of a run, oldest first (temporary files are never listed)."""
    folder = checkpoint_dir(run)
    if not folder.is_dir():
        return []
    found = [(s, p) for p in folder.iterdir() if (s := checkpoint_step(p.name)) is not None]
    return [p for _, p in sorted(found)]


def resume_step(run: Path) -> int:
    """The step a run carries on from: its latest checkpoint's (0 without one). Read from
    the file names alone: the rows after it are written again."""
    found = list_checkpoints(run)
    return checkpoint_step(found[-1].name) if found else 0  # type: ignore[return-value]


def set_aside(path: Path) -> str:
    """Rename a damaged checkpoint out of the way; its new name."""
    target = path.with_name(path.name + DAMAGED_SUFFIX)
    path.rename(target)
    return target.name


def is_set_aside(name: str) -> bool:
    return name.endswith(DAMAGED_SUFFIX)


def stale_temporaries(run: Path) -> Iterator[Path]:
    """Temporary files of writes a kill interrupted (`files.atomic_path` names them)."""
    for folder in (Path(run), checkpoint_dir(run)):
        if folder.is_dir():
            yield from folder.glob(".*.tmp")


def is_run_folder(path: Path) -> bool:
    return (Path(path) / CONFIG).is_file()


def find_run_folders(root: Path) -> list[Path]:
    """Run folders at any depth under `root`, but not inside another run folder nor in a
    hidden folder (the `.NAME.*.new` a killed atomic copy may leave)."""
    root = Path(root)
    runs = sorted(
        p.parent
        for p in root.rglob(CONFIG)
        if p.is_file()
        and not any(part.startswith(".") for part in p.parent.relative_to(root).parts)
    )
    return [r for r in runs if not any(o in r.parents for o in runs)]


def read_config(run: Path) -> dict[str, Any]:
    """config.json as a dict: one UsageError for a missing, unreadable or foreign file."""
    path = Path(run) / CONFIG
    try:
        values = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UsageError(f"{run} is not a td3lab run folder (no {CONFIG})") from None
    except IsADirectoryError:
        raise UsageError(f"{path} is a folder, not a config file") from None
    except (
        ValueError,
        RecursionError,
    ) as e:  # JSONDecodeError and UnicodeDecodeError too
        raise UsageError(f"{path} is not valid JSON ({str(e)[:80]})") from None
    except OSError as e:
        raise UsageError(f"{path} cannot be read ({e.strerror})") from None
    if not isinstance(values, dict):
        raise UsageError(f"{path} is not a JSON object, so it holds no config")
    return values


def write_config(run: Path, values: dict[str, Any]) -> None:
    write_json(Path(run) / CONFIG, values)


@dataclass
class Status:
    """run.json as read: its values, or why there are none (`problem`)."""

    values: dict[str, Any] | None
    problem: str | None = None

    def get(self, key: str, default: Any = None) -> Any:
        return (self.values or {}).get(key, default)

    # Typed reads: run.json may have been edited by hand, so a value of the wrong type (or
    # an infinite or negative count) reads as unknown, None, rather than failing later.
    def text(self, key: str) -> str | None:
        value = self.get(key)
        return value if isinstance(value, str) else None

    def number(self, key: str) -> float | None:
        """A finite number, not negative (times, rates, durations)."""
        value = self.get(key)
        if isinstance(value, bool) or not isinstance(value, int | float):
            return None
        return float(value) if math.isfinite(value) and value >= 0 else None

    def count(self, key: str) -> int | None:
        value = self.get(key)
        ok = isinstance(value, int) and not isinstance(value, bool) and value >= 0
        return value if ok else None

    def flag(self, key: str) -> bool | None:
        value = self.get(key)
        return value if isinstance(value, bool) else None

    def names(self, key: str) -> list[str] | None:
        """A list of folder names (`population`)."""
        value = self.get(key)
        ok = isinstance(value, list) and all(isinstance(v, str) for v in value)
        return value if ok else None

    @property
    def population(self) -> list[str] | None:
        """The one reader of a run's population: the folder names of the members it trained
        with, itself included, in their order; None for a run that trained alone (no list,
        a list of one, or a value of the wrong type)."""
        names = self.names("population")
        return names if names is not None and len(names) > 1 else None

    @property
    def state(self) -> str:
        """running, finished, interrupted, failed or diverged; else why not: `no run.json`,
        `run.json is not valid JSON`, ..., or `unknown`."""
        if self.values is None:
            return self.problem or f"no {STATUS}"
        return self.text("status") or "unknown"

    @property
    def steps_done(self) -> int | None:
        return self.count("steps_done")

    def finished(self, total_steps: Any) -> bool:
        """The one rule: run.json says finished, at exactly the config's total_steps."""
        return (
            self.state == "finished"
            and isinstance(total_steps, int)
            and self.steps_done == total_steps
        )


def read_status(run: Path) -> Status:
    path = Path(run) / STATUS
    try:
        values = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return Status(None, f"no {STATUS}")
    except (OSError, ValueError, RecursionError):
        return Status(None, f"{STATUS} is not valid JSON")
    if not isinstance(values, dict):
        return Status(None, f"{STATUS} is not a JSON object")
    return Status(values)


def write_status(run: Path, values: dict[str, Any]) -> None:
    if values.get("status") not in STATUSES:
        raise ValueError(f"run.json status {values.get('status')!r} is not one of {STATUSES}")
    write_json(Path(run) / STATUS, values)


def read_progress(run: Path) -> dict[str, Any]:
    """Steps done, and the last evaluation, from what a training has written so far (it
    may be writing still)."""
    steps = 0
    for name in ("episodes", "train"):
        row = last_row(log_path(run, name))
        if row and number(row.get("step")) is not None:
            steps = max(steps, int(number(row["step"]) or 0))
    done = read_status(run).steps_done
    if done is not None:
        steps = max(steps, done)
    row = last_row(log_path(run, "evals"))
    return {
        "steps": steps,
        "eval": number(row.get("return_mean")) if row else None,
        "eval_step": int(number(row.get("step")) or 0) if row else None,
    }


def recent_rate(run: Path, intervals: int = 10) -> tuple[float, int] | None:
    """Steps per second of training as it goes now, and the steps that measured it: over
    the run's last `intervals` evaluation intervals past `learning_starts` (the random steps
    before it make no update and go several times faster, and a run's rate changes as its
    buffer fills). None where its evaluations hold no such interval, or cannot be read: a
    time left is a display, and a file edited by hand gives none rather than an error."""
    try:
        start = read_config(run).get("learning_starts")
        rows = read_csv(log_path(run, "evals"))
    except (UsageError, OSError, ValueError):
        return None
    start = start if isinstance(start, int) and not isinstance(start, bool) else 0
    points = [(number(r.get("step")), number(r.get("wall_time"))) for r in rows]
    points = [(s, w) for s, w in points if s is not None and w is not None and s >= start]
    if len(points) < 2:
        return None
    (s0, w0), (s1, w1) = points[-intervals - 1 :][0], points[-1]
    return ((s1 - s0) / (w1 - w0), int(s1 - s0)) if s1 > s0 and w1 > w0 else None


def _exclusive(path: Path, busy: str) -> IO[str]:
    """The lock file `path`, made if missing, opened without truncating it nor following
    a link (a planted link must not empty its target), and locked exclusively."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND | os.O_NOFOLLOW, 0o644)
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise UsageError(f"{path} is a symbolic link; a lock file is never one") from None
        raise
    handle = os.fdopen(fd, "a")  # kept open: the lock lives as long as the file
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.close()
        raise UsageError(busy) from None
    return handle


def lock_run(run: Path) -> IO[str]:
    """An exclusive lock on a run folder, held while it trains: a second trainer would
    interleave rows and checkpoints."""
    return _exclusive(Path(run) / LOCK, f"{run} is being trained by another process")


def sweep_logs(out: Path) -> Path:
    """The folder of compare's per-run logs under --out."""
    return Path(out) / SWEEP_LOGS


def sweep_log(out: Path, run_name: str) -> Path:
    return sweep_logs(out) / f"{run_name}.log"


def shared_marker(token: str) -> str:
    """The name of the file by which a Ray task tells that its node sees --out (in the
    sweep's logs folder)."""
    return f".ray-shared-{token[:12]}"


def shared_markers(out: Path) -> Iterator[Path]:
    """Markers that an earlier compare, killed before its end, left behind."""
    return sweep_logs(out).glob(".ray-shared-*")


def record_command(out: Path, argv: list[str]) -> None:
    """Append `DATE TIME td3lab compare ...` to --out's command list (the report's
    summary.json quotes it), atomically: the old lines and the new, written and renamed."""
    path = sweep_logs(out) / COMMANDS
    try:
        old = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        old = ""
    line = f"{time.strftime('%Y-%m-%d %H:%M:%S')} td3lab {shlex.join(argv)}\n"
    atomic_write_text(path, old + line)


def lock_sweep(out: Path) -> IO[str]:
    """An exclusive lock on compare's --out: two compares resuming the same run would both
    write it. The logs folder must exist."""
    return _exclusive(sweep_logs(out) / SWEEP_LOCK, f"another td3lab compare is running on {out}")

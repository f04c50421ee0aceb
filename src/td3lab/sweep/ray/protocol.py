"""The messages between a task, the hub and the driver, and the clock they keep.

Ray moves them with pickle, so they hold only plain values: strings, numbers, bytes, lists
and dicts of those, and the dataclasses below (a `TrainJob` among them). The one function,
a task's `command`, travels by reference: its module's name and its own, imported on the
node from the same td3lab. A run file travels as its raw bytes and is never unpickled:
checkpoints stay safetensors files, read by safetensors.

A task says `Hello` once for each of its runs, receives the run's folder (a `Folder`, through
Ray's object store), then sends `Push`es; the hub hands both to the driver as `Event`s. The
task's return value is a `TaskResult`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

from td3lab.sweep.trainjob import Command, TrainJob

POLL_S = 0.5  # driver: how often it takes what the tasks sent
SCAN_S = 1.0  # task: how often it looks for a new checkpoint
HEARTBEAT_S = 5.0  # task: progress (steps, last evaluation) at least this often
SYNC_S = 30.0  # task: the small files (CSVs, run.json, TensorBoard) at least this often
CALL_TIMEOUT_S = 120.0  # one call to the hub
PUSH_TIMEOUT_S = 900.0  # one push of files (a checkpoint may be hundreds of MB)
RESTORE_TIMEOUT_S = 900.0  # a task waiting for its run folder from the driver
INTERRUPT_GRACE_S = 30.0  # a cancelled training's time to checkpoint and send it
TAKE_BYTES = 256 * 2**20  # the driver takes about this much of the files at a time
DEFAULT_RETRIES = 3

# A run folder's files, by their path relative to the folder (`/`-separated).
Folder = dict[str, bytes]


@dataclass
class TaskSpec:
    """What a task trains: one job, a run or a population of runs."""

    name: str  # the job's: its log and its temporary folder on the node
    members: list[str]  # each run's folder name, in the order of the jobs' runs
    # The training as the driver's --out holds the folders: when they hold no run yet, and
    # when every one holds one. The node trains one of them in its own folders.
    new: TrainJob
    resume: TrainJob
    command: Command  # a TrainJob's `td3lab train` arguments (cli's)
    threads: int
    config_toml: bytes | None  # the --config file, which the node writes for the job
    out: str  # --out, resolved on the driver
    transfer: str  # --transfer: auto, stream or shared
    marker: str  # the name of the marker file in the sweep's logs...
    token: str  # ...and what it holds, for a node that sees --out
    version: str  # the driver's td3lab


@dataclass
class Hello:
    """An attempt's first message for each of its runs: where it trains, and how."""

    node: str  # `IP (node 1a2b3c4d)`
    pid: int  # the Ray worker's
    mode: str  # stream or shared


@dataclass
class Progress:
    """How far a run is: its steps, its last evaluation, the current attempt's rate."""

    steps: int
    eval: float | None = None
    eval_step: int | None = None
    steps_per_s: float | None = None


@dataclass
class Push:
    """What an attempt sends for one run: progress, and in stream mode the files that
    changed since it last sent them."""

    files: Folder | None = None  # None: a progress message alone
    kept: list[str] | None = None  # the checkpoints the node keeps; None: no change
    progress: Progress | None = None
    final: bool = False  # the training has ended
    died: str | None = None  # the training was killed, and how
    log: bytes = b""  # what the job's log gained, with its first member's files
    log_name: str | None = None

    def nbytes(self) -> int:
        return sum(len(b) for b in (self.files or {}).values()) + len(self.log)


class Event(NamedTuple):
    """A message as the driver takes it off the hub."""

    kind: str  # hello or push
    name: str  # the run's
    attempt: str
    message: Hello | Push


@dataclass
class TaskResult:
    """What a task returns once its training has exited on its own."""

    returncode: int
    node: str

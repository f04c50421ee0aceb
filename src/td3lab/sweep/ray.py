"""`td3lab compare --backend ray`: every run is one Ray task; its folder ends up under --out.

The driver (the machine that ran `compare`) plans the runs exactly as the local backend does
and is the only writer of `--out`. Each run becomes one Ray task that declares its resources
(`--threads` CPUs, one GPU for a cuda run) and runs the same `td3lab train` argv as the local
backend, in a subprocess on whichever node Ray picks. Files travel in one of two ways:

- stream: the task trains into a temporary folder on its node. Whenever a new checkpoint
  appears, every 30 s for the small files, and when the training ends, it sends the files
  that changed, as bytes, to a small actor (the hub) next to the driver; the driver takes
  them from there and writes them into `--out`, each file atomically. Every attempt of a
  task, the first and every retry, starts by asking the driver for the run folder as `--out`
  holds it (the newest checkpoint and the files beside it), so a retried task resumes from
  the last checkpoint that reached the driver, never from step 0.
- shared: where the node sees `--out` at the same path (a marker file the driver writes
  proves it), the task trains in place, as the local backend does.

Ray's own retry handles a dead task: a worker process or node that dies is a system failure
Ray retries (`max_retries`), and a training subprocess killed by a signal raises
`TrainingDied`, which Ray retries through `retry_exceptions`. A hub fences every attempt, so
files from a superseded attempt are never written.

Ray moves its messages with pickle; td3lab only ever puts plain values into them (strings,
numbers, and run files as raw bytes). No run file is ever unpickled: checkpoints stay
safetensors files, read by safetensors.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import ray
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

import td3lab
from td3lab.errors import UsageError
from td3lab.runfolder import layout
from td3lab.runfolder.files import atomic_write_bytes
from td3lab.runfolder.transfer import (
    checkpoint_names,
    folder_snapshot,
    inside,
    travelling_files,
    write_files,
)
from td3lab.sweep import plan as planning
from td3lab.sweep.plan import Planned
from td3lab.sweep.progress import Tally, job_line, projection_line
from td3lab.text import duration

# Placeholders in the train arguments for what only the node knows.
RUN = "@RUN@"
CONFIG = "@CONFIG@"

POLL_S = 0.5  # driver: how often it takes what the tasks sent
SCAN_S = 1.0  # task: how often it looks for a new checkpoint
HEARTBEAT_S = 5.0  # task: progress (steps, last evaluation) at least this often
SYNC_S = 30.0  # task: the small files (CSVs, run.json, TensorBoard) at least this often
CONNECT_TIMEOUT_S = 5.0  # the TCP check of --address
INIT_TIMEOUT_S = 60.0  # ray.init after the TCP check answered
CALL_TIMEOUT_S = 120.0  # one call to the hub
PUSH_TIMEOUT_S = 900.0  # one push of files (a checkpoint may be hundreds of MB)
RESTORE_TIMEOUT_S = 900.0  # a task waiting for its run folder from the driver
INTERRUPT_GRACE_S = 30.0  # a cancelled training's time to checkpoint and send it
TAKE_BYTES = 256 * 2**20  # the driver takes about this much of the files at a time
DEFAULT_RETRIES = 3


class TrainingDied(Exception):
    """The training subprocess was killed (a signal, the OOM killer): Ray retries the task.
    Its return code travels with it (as an argument, so that it survives pickling)."""

    def __init__(self, message: str, returncode: int) -> None:
        super().__init__(message, returncode)
        self.message, self.returncode = message, returncode

    def __str__(self) -> str:
        return self.message


# ---------------------------------------------------------------------------------- hub


@ray.remote(num_cpus=0, max_restarts=0)
class Hub:
    """The mailbox between the tasks and the driver; it lives next to the driver.

    Tasks call it (Ray tasks cannot call their driver); the driver takes what arrived every
    half second. It holds messages only until then, and it fences attempts: once an attempt
    of a run says hello, anything an earlier attempt of that run still sends is dropped.
    """

    def __init__(self) -> None:
        self.events: list[tuple[str, str, str, Any]] = []
        self.current: dict[str, str] = {}
        self.restores: dict[tuple[str, str], list[Any]] = {}

    def hello(self, name: str, attempt: str, info: dict[str, Any]) -> bool:
        self.current[name] = attempt
        self.events.append(("hello", name, attempt, info))
        return True

    def fulfil(self, name: str, attempt: str, refs: list[Any]) -> None:
        self.restores[(name, attempt)] = refs  # [ObjectRef of the folder] or [None]

    def restore(self, name: str, attempt: str) -> list[Any] | None:
        return self.restores.pop((name, attempt), None)

    def push(self, name: str, attempt: str, bundle: dict[str, Any]) -> bool:
        if self.current.get(name) != attempt:
            return False
        self.events.append(("push", name, attempt, bundle))
        return True

    def take(self, max_bytes: int = TAKE_BYTES) -> list[tuple[str, str, str, Any]]:
        """What arrived, oldest first, up to about max_bytes of files (at least one)."""
        n, size = 0, 0
        while n < len(self.events) and (n == 0 or size < max_bytes):
            size += _bundle_bytes(self.events[n][3])
            n += 1
        events, self.events = self.events[:n], self.events[n:]
        return events


def _bundle_bytes(payload: Any) -> int:
    if not isinstance(payload, dict):
        return 0
    return sum(len(b) for b in (payload.get("files") or {}).values()) + len(
        payload.get("log") or b""
    )


# ---------------------------------------------------------------------------------- files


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


# ---------------------------------------------------------------------------------- task


def _node_name() -> str:
    """`IP (node 1a2b3c4d)`: the IP alone does not tell apart two nodes on one host."""
    try:
        ip = ray.util.get_node_ip_address()
    except Exception:  # pragma: no cover - only outside a Ray worker
        ip = socket.gethostname()
    try:
        return f"{ip} (node {ray.get_runtime_context().get_node_id()[:8]})"
    except Exception:  # pragma: no cover
        return ip


def _alive(pid: int) -> bool:
    """Whether the process runs; a zombie (dead, not yet reaped by its raylet) does not."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return True  # no /proc (not Linux): kill(0) is all there is
    return state not in ("Z", "X")


@dataclass
class MemberFolder:
    """One run folder of an attempt (a population's attempt has one per member), and
    what of it has been sent to the driver."""

    name: str
    folder: Path = Path()
    sent: dict[str, tuple[int, int, int]] = field(default_factory=dict)
    sent_checkpoints: set[str] = field(default_factory=set)
    base_steps: int = 0


class Attempt:
    """One attempt of one job (a run, or a population of runs) on a node: fetch the
    folders, train, send files back. Each member folder says hello and sends under its
    own run's name; the training's log travels with the first member's files."""

    def __init__(self, spec: dict[str, Any], hub: Any) -> None:
        self.spec = spec
        self.hub = hub
        self.name: str = spec["name"]  # the job's: its log and its temporary folder
        self.members = [MemberFolder(n) for n in spec["members"]]
        self.id = uuid.uuid4().hex[:12]
        self.node = _node_name()
        self.log_sent = 0
        self.last_sync = self.last_beat = self.last_scan = time.monotonic()
        self.started = time.monotonic()
        self.proc: subprocess.Popen | None = None
        self.tmp: Path | None = None
        self.courier = ThreadPoolExecutor(max_workers=1, thread_name_prefix="td3lab-courier")

    # The whole attempt -----------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        spec = self.spec
        if spec["version"] != td3lab.__version__:
            raise RuntimeError(
                f"node {self.node} has td3lab {td3lab.__version__}, the driver "
                f"{spec['version']}: install the same td3lab on every node"
            )
        self.mode = self._mode()
        try:
            for m in self.members:
                self._call(lambda m=m: self.hub.hello.remote(m.name, self.id, self._info()))
            files = [self._fetch_folder(m.name) for m in self.members]
            self._prepare(files)
            del files
            return self._train()
        finally:
            self._kill_child()
            if self.tmp is not None:
                shutil.rmtree(self.tmp, ignore_errors=True)
            self.courier.shutdown(wait=False)

    def _info(self) -> dict[str, Any]:
        return {"node": self.node, "pid": os.getpid(), "mode": self.mode}

    def _call(self, make: Any, timeout: float = CALL_TIMEOUT_S) -> Any:
        """Run `ray.get(make())` on the courier thread. A task blocked in ray.get on its
        main thread lends its CPUs back to Ray, which then starts another training on
        them: two trainings on one core, each many times slower. From another thread
        the task keeps its CPUs."""
        return self.courier.submit(lambda: ray.get(make(), timeout=timeout)).result()

    def _mode(self) -> str:
        wanted = self.spec["transfer"]
        if wanted == "stream":
            return "stream"
        marker = layout.sweep_logs(self.spec["out"]) / self.spec["marker"]
        try:
            sees = marker.read_text() == self.spec["token"]
        except OSError:
            sees = False
        if wanted == "shared" and not sees:
            raise RuntimeError(
                f"--transfer shared, but node {self.node} does not see {self.spec['out']}: "
                "mount it at the same path on every node, or use --transfer stream"
            )
        return "shared" if sees else "stream"

    def _fetch_folder(self, name: str) -> dict[str, bytes] | None:
        """A run folder as the driver holds it now (None in shared mode)."""
        deadline = time.monotonic() + RESTORE_TIMEOUT_S
        while True:
            got = self._call(lambda: self.hub.restore.remote(name, self.id))
            if got is not None:
                if got[0] is None:
                    return None
                return self._call(lambda ref=got[0]: ref, RESTORE_TIMEOUT_S)
            if time.monotonic() > deadline:
                raise RuntimeError(f"the driver did not send {name} within the time limit")
            time.sleep(0.2)

    def _prepare(self, files: list[dict[str, bytes] | None]) -> None:
        spec = self.spec
        root = Path(tempfile.gettempdir()) / "td3lab-ray"
        root.mkdir(parents=True, exist_ok=True)
        self._remove_stale(root)
        self.tmp = Path(tempfile.mkdtemp(prefix=f"{self.name}.", dir=root))
        (self.tmp / "owner").write_text(str(os.getpid()))
        if self.mode == "shared":
            self.log = layout.sweep_log(spec["out"], self.name)
        else:
            self.log = self.tmp / "train.log"
        for m, held in zip(self.members, files, strict=True):
            if self.mode == "shared":
                m.folder = Path(spec["out"]) / m.name
            else:
                m.folder = self.tmp / m.name
                m.folder.mkdir()
                for rel, data in (held or {}).items():
                    path = inside(m.folder, rel)
                    path.parent.mkdir(parents=True, exist_ok=True)
                    path.write_bytes(data)
                # The driver holds these already: only what changes from here on travels.
                for rel in travelling_files(m.folder):
                    m.sent[rel.as_posix()] = self._signature(m.folder / rel)
                m.sent_checkpoints = set(checkpoint_names(m.folder))
            m.base_steps = layout.read_progress(m.folder)["steps"]
        self.config_file = None
        if spec["config_toml"] is not None:
            self.config_file = self.tmp / "config.toml"
            self.config_file.write_bytes(spec["config_toml"])

    def _remove_stale(self, root: Path) -> None:
        """Folders that attempts of this job left behind when their worker was killed."""
        for old in root.glob(f"{self.name}.*"):
            try:
                pid = int((old / "owner").read_text())
            except (OSError, ValueError):
                continue
            if not _alive(pid):
                shutil.rmtree(old, ignore_errors=True)

    def _argv(self) -> list[str]:
        resume = all(layout.is_run_folder(m.folder) for m in self.members)
        args = self.spec["resume_args" if resume else "new_args"]
        swap = {run_placeholder(i): str(m.folder) for i, m in enumerate(self.members)}
        swap[CONFIG] = str(self.config_file)
        return ["-m", "td3lab", "train", *(swap.get(a, a) for a in args)]

    def _train(self) -> dict[str, Any]:
        argv = self._argv()
        env = planning.child_env(self.spec["threads"])
        header = (
            f"=== {time.strftime('%Y-%m-%d %H:%M:%S')} [ray: node {self.node}, "
            f"attempt {self.id}] {' '.join([sys.executable, *argv])}\n"
        )
        cancelled = False
        with open(self.log, "a", encoding="utf-8") as log:
            log.write(header)
            log.flush()
            self.started = time.monotonic()
            # Through the launcher: a Ray worker runs with SIGINT blocked, and the training
            # must see the SIGINT that asks it to checkpoint, and die with the worker.
            self.proc = subprocess.Popen(
                planning.launch_argv([sys.executable, *argv]),
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=env,
            )
            try:
                while self.proc.poll() is None:
                    time.sleep(0.2)
                    self._tick()
            except KeyboardInterrupt:  # ray.cancel: let the training checkpoint, send it
                cancelled = True
                self._stop_child()
        rc = self.proc.returncode
        died = None
        if not cancelled and (rc < 0 or rc in (130, 143)):
            how = signal.Signals(-rc).name if rc < 0 else f"exit {rc}"
            died = f"training process killed ({how})"
        self._tick(final=True, died=died)
        if cancelled:
            raise KeyboardInterrupt
        if died:
            raise TrainingDied(f"{self.name} on {self.node}: {died}", rc)
        return {"returncode": rc, "node": self.node}

    def _stop_child(self) -> None:
        proc = self.proc
        if proc is None or proc.poll() is not None:
            return
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=INTERRUPT_GRACE_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()

    def _kill_child(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

    # Sending files back -----------------------------------------------------------------
    @staticmethod
    def _ckpt_keys(names: list[str]) -> set[str]:
        return {f"{layout.CHECKPOINTS}/{n}" for n in names}

    @staticmethod
    def _signature(path: Path) -> tuple[int, int, int]:
        st = path.stat()
        return (st.st_ino, st.st_size, st.st_mtime_ns)

    def _progress(self, m: MemberFolder) -> dict[str, Any]:
        progress = layout.read_progress(m.folder)
        elapsed = time.monotonic() - self.started
        done = progress["steps"] - m.base_steps
        progress["steps_per_s"] = done / elapsed if elapsed > 0 and done > 0 else None
        return progress

    def _tick(self, final: bool = False, died: str | None = None) -> None:
        now = time.monotonic()
        if not final and now - self.last_scan < SCAN_S:
            return
        self.last_scan = now
        stream = self.mode == "stream"
        found = {m.name: checkpoint_names(m.folder) if stream else [] for m in self.members}
        new = {
            m.name: [c for c in found[m.name] if c not in m.sent_checkpoints] for m in self.members
        }
        sync = stream and (final or any(new.values()) or now - self.last_sync >= SYNC_S)
        if not (sync or final or now - self.last_beat >= HEARTBEAT_S):
            return
        log = self.log.read_bytes() if sync else b""
        bundles, sigs = [], []
        for i, m in enumerate(self.members):
            bundle: dict[str, Any] = {"progress": self._progress(m), "final": final, "died": died}
            sigs.append(self._files(m, bundle, found[m.name], new[m.name], final) if sync else {})
            if sync and i == 0 and len(log) > self.log_sent:
                bundle["log"] = log[self.log_sent :]
                bundle["log_name"] = self.name
            bundles.append(bundle)
        if sync and len(self.members) > 1:
            # A population's new checkpoints and rows reach every member's folder before
            # any member's old checkpoints go or its run.json changes: then the driver
            # holds at every moment a step all members have, and statuses that agree.
            later = []
            for bundle in bundles:
                files = bundle["files"]
                status = {layout.STATUS: files.pop(layout.STATUS)} if layout.STATUS in files else {}
                later.append({"files": status, "kept": bundle.pop("kept", None)})
            bundles += later
        for i, bundle in enumerate(bundles):
            name = self.members[i % len(self.members)].name
            self._push(name, bundle)
        for m, sent in zip(self.members, sigs, strict=True):
            m.sent.update(sent)
            keys = self._ckpt_keys(found[m.name])
            m.sent_checkpoints.update(Path(k).name for k in sent if k in keys)
        self.last_beat = now
        if sync:
            self.last_sync = now
            self.log_sent += len(bundles[0].get("log", b""))

    def _push(self, name: str, bundle: dict[str, Any]) -> None:
        send = self.hub.push.remote
        if not self._call(lambda: send(name, self.id, bundle), PUSH_TIMEOUT_S):
            self._kill_child()
            raise RuntimeError(f"attempt {self.id} of {name} was superseded")

    def _files(
        self,
        m: MemberFolder,
        bundle: dict[str, Any],
        ckpts: list[str],
        new_ckpts: list[str],
        final: bool,
    ) -> dict[str, tuple[int, int, int]]:
        """The member's changed files into `bundle`; their signatures once sent."""
        files: dict[str, bytes] = {}
        sigs: dict[str, tuple[int, int, int]] = {}
        # The checkpoints are listed before the CSVs are read: the CSVs sent then hold
        # at least the rows every checkpoint sent has seen.
        for rel in travelling_files(m.folder):
            key = rel.as_posix()
            if key.startswith(f"{layout.CHECKPOINTS}/") and Path(key).name not in new_ckpts:
                continue
            try:
                sig = self._signature(m.folder / rel)
                if m.sent.get(key) == sig:
                    continue
                files[key] = (m.folder / rel).read_bytes()
            except FileNotFoundError:  # an old checkpoint removed meanwhile
                continue
            sigs[key] = sig
        bundle["files"] = files
        if new_ckpts or final:
            bundle["kept"] = ckpts
        return sigs


def run_placeholder(i: int) -> str:
    """The train argument that stands for member i's folder on the node."""
    return RUN if i == 0 else f"@RUN{i}@"


@ray.remote(max_retries=DEFAULT_RETRIES, retry_exceptions=[TrainingDied])
def train_task(spec: dict[str, Any], hub: Any) -> dict[str, Any]:
    """One run as one Ray task (every retry included)."""
    return Attempt(spec, hub).run()


# ---------------------------------------------------------------------------------- driver


@dataclass
class RunState:
    p: Planned
    ref: Any = None
    started: float | None = None  # when its first attempt said hello
    attempts: list[dict[str, Any]] = field(default_factory=list)
    progress: dict[str, Any] = field(default_factory=dict)
    snapshot: Any = None  # the ObjectRef of the folder sent to the current attempt
    log: str = ""  # the name of its job's log (the run's own, or its population's)
    outcome: tuple[bool, str, str] | None = None  # ok, why, exit text

    @property
    def name(self) -> str:
        return self.p.folder.name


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


def connect(address: str | None) -> str:
    """ray.init on --address, or a UsageError in one line: before anything is written, and
    in seconds rather than the minutes ray.init spends retrying an address that is dead."""
    shown = address or "the default address"
    if address is not None and address.startswith("ray://"):
        raise UsageError(
            "Ray Client addresses (ray://) are not supported: run td3lab compare on a node of "
            "the cluster (the head, say) with --address auto or HOST:PORT"
        )
    try:
        from ray._private.services import canonicalize_bootstrap_address

        target = canonicalize_bootstrap_address(address)
    except ImportError:  # pragma: no cover - a Ray without this private helper
        target = address
    except ConnectionError:
        raise UsageError(
            f"--address {address}: no running Ray cluster found on this machine; start one "
            "with `ray start --head`, or give HOST:PORT of its head node"
        ) from None
    except ValueError:
        raise UsageError(f"--address must be auto or HOST:PORT, got '{address}'") from None
    if target is not None:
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
    return f"Ray at {address or target}" if address or target else "a new Ray instance here"


def _gpus(p: Planned) -> int:
    device = str(p.config.get("device", "cpu"))
    return 1 if device.startswith("cuda") else 0


def _options(args: argparse.Namespace) -> dict[str, Any]:
    threads = 1 if args.threads is None else args.threads
    if threads < 1:
        raise UsageError("--threads must be at least 1")
    if args.max_concurrent is not None and args.max_concurrent < 1:
        raise UsageError("--max-concurrent must be at least 1")
    retries = DEFAULT_RETRIES if args.max_retries is None else args.max_retries
    if retries < 0:
        raise UsageError("--max-retries must be 0 or more")
    every = planning.progress_every(args)
    return {
        "threads": threads,
        "max_concurrent": args.max_concurrent,
        "retries": retries,
        "progress_every": every,
        "transfer": args.transfer or "auto",
    }


def run(args: argparse.Namespace) -> int:
    opts = _options(args)
    runs = planning.plan(args)
    planning.print_warnings(runs)
    for p in runs:
        device = str(p.config.get("device", "cpu"))
        if device.startswith("cuda:"):
            raise UsageError(
                f"{p.label}: device {device}: with --backend ray use --device cuda "
                "(Ray gives each run its own GPU)"
            )
    out = Path(args.out)
    todo = [p for p in runs if p.to_train]
    jobs = planning.populations(todo, args, local=False)
    head = planning.plan_line(runs, out)
    per_run = f"each task {opts['threads']} CPU(s) × {opts['threads']} thread(s)"
    if any(_gpus(p) for p in todo):
        per_run += " + 1 GPU"
    if any(len(job) > 1 for job in jobs):
        head += f"\n  {planning.population_line(jobs)}; one Ray task each"
    if args.dry_run or not todo:
        print(f"{head}; " + (f"Ray: {per_run}" if todo else "nothing to run"), flush=True)
        if args.dry_run:
            planning.print_plan(runs, jobs)
            return 0
        tally = Tally(runs, out)
        tally.skip_finished(runs)
        return tally.summary()

    where = connect(args.address)  # refused here: nothing written yet
    try:
        nodes = [n for n in ray.nodes() if n.get("Alive")]
        cpus = sum(n.get("Resources", {}).get("CPU", 0) for n in nodes)
        gpus = sum(n.get("Resources", {}).get("GPU", 0) for n in nodes)
        cap = f", at most {opts['max_concurrent']} at once" if opts["max_concurrent"] else ""
        print(
            f"{head}; {where}: {len(nodes)} node(s), {cpus:g} CPU(s), {gpus:g} GPU(s); "
            f"{per_run}{cap}",
            flush=True,
        )
        need_gpu = max(_gpus(p) for p in todo)
        if not any(
            n.get("Resources", {}).get("CPU", 0) >= opts["threads"]
            and n.get("Resources", {}).get("GPU", 0) >= need_gpu
            for n in nodes
        ):
            print(
                f"td3lab compare: warning: no node of the cluster has {opts['threads']} CPU(s)"
                + (" and a GPU" if need_gpu else "")
                + "; the runs wait until such a node joins",
                file=sys.stderr,
                flush=True,
            )
        layout.sweep_logs(out).mkdir(parents=True, exist_ok=True)
        lock = layout.lock_sweep(out)
        layout.record_command(out, getattr(args, "argv", ["compare"]))
        try:
            return Sweep(args, runs, jobs, out, opts).run()
        finally:
            if lock is not None:
                lock.close()
    finally:
        with contextlib.suppress(Exception):
            ray.shutdown()


class Sweep:
    """The driver's loop: submit tasks, write what they send, report, stop on Ctrl-C."""

    def __init__(
        self,
        args: argparse.Namespace,
        runs: list[Planned],
        jobs: list[list[Planned]],
        out: Path,
        opts: dict[str, Any],
    ) -> None:
        self.args, self.runs, self.out, self.opts = args, runs, out, opts
        self.tally = Tally(runs, out)
        self.pending = list(jobs)
        todo = [p for job in jobs for p in job]
        self.states = {p.folder.name: RunState(p) for p in todo}
        self.running: dict[str, RunState] = {}
        self.token = uuid.uuid4().hex
        self.marker = layout.shared_marker(self.token)
        self.config_toml = Path(args.config).read_bytes() if args.config is not None else None
        self.last_progress = time.monotonic()
        self.start = {p.folder.name: layout.resume_step(p.folder) for p in todo}
        self.projected = False
        self.total = sum(p.total_steps - self.start[p.folder.name] for p in todo)

    # ---------------------------------------------------------------- setup
    def _spec(self, job: list[Planned]) -> dict[str, Any]:
        args, threads = self.args, self.opts["threads"]
        config = CONFIG if args.config is not None else None
        if len(job) == 1:
            (p,) = job
            new = planning.train_args(p, args, threads, RUN, config, state="new")
            resume = planning.train_args(p, args, threads, RUN, config, state="unfinished")
        else:  # a population: every member's folder holds its config.json from here on
            folders = [run_placeholder(i) for i in range(len(job))]
            new = resume = planning.job_args(job, args, threads, folders)
        return {
            "name": planning.job_name(job),
            "members": [p.folder.name for p in job],
            "new_args": new,
            "resume_args": resume,
            "threads": threads,
            "config_toml": self.config_toml,
            "out": str(self.out.resolve()),
            "transfer": self.opts["transfer"],
            "marker": self.marker,
            "token": self.token,
            "version": td3lab.__version__,
        }

    def _submit(self, job: list[Planned]) -> None:
        spec = self._spec(job)
        ref = train_task.options(
            num_cpus=self.opts["threads"],
            num_gpus=_gpus(job[0]),
            max_retries=self.opts["retries"],
            retry_exceptions=[TrainingDied],
            name=f"td3lab:{spec['name']}",
        ).remote(spec, self.hub)
        for p in job:
            st = self.states[p.folder.name]
            st.ref, st.log = ref, spec["name"]
            self.running[st.name] = st

    # ---------------------------------------------------------------- events
    def _on_hello(self, st: RunState, attempt: str, info: dict[str, Any]) -> None:
        folder = st.p.folder
        ckpts = checkpoint_names(folder)
        from_step = layout.checkpoint_step(ckpts[-1]) if ckpts else 0
        if st.attempts and not st.attempts[-1].get("ended"):
            st.attempts[-1]["ended"] = "its worker process or node was lost"
        st.attempts.append(
            {
                "id": attempt,
                "node": info["node"],
                "from_step": from_step,
                "mode": info["mode"],
            }
        )
        st.progress = {"steps": from_step}
        if st.started is None:
            st.started = time.monotonic()
        if info["mode"] == "stream":
            st.snapshot = ray.put(folder_snapshot(folder))
        else:
            st.snapshot = None
        ray.get(
            self.hub.fulfil.remote(st.name, attempt, [st.snapshot]),
            timeout=CALL_TIMEOUT_S,
        )
        n = len(st.attempts)
        if n > 1:
            what = f"retry {n - 1}: resuming from step {from_step:,}"
        elif from_step or layout.is_run_folder(folder):
            what = f"resuming from step {from_step:,}"
        else:
            what = "new"
        mode = " (shared --out)" if info["mode"] == "shared" else ""
        print(f"  started {st.p.label} on {info['node']}{mode}: {what}", flush=True)

    def _on_push(self, st: RunState, attempt: str, bundle: dict[str, Any]) -> None:
        if not st.attempts or st.attempts[-1]["id"] != attempt:
            return
        st.snapshot = None  # the task has its folder: the driver's copy may go
        if "files" in bundle:
            write_files(st.p.folder, bundle["files"], bundle.get("kept"))
        if bundle.get("log"):
            append_bytes(layout.sweep_log(self.out, st.log), bundle["log"])
        st.progress = bundle.get("progress") or st.progress
        if bundle.get("died"):
            st.attempts[-1]["ended"] = bundle["died"]

    def _drain(self) -> int:
        """Write everything the tasks have sent so far; how many messages that was."""
        total = 0
        while True:
            with interrupts_held():
                events = ray.get(self.hub.take.remote(), timeout=PUSH_TIMEOUT_S)
                for kind, name, attempt, payload in events:
                    st = self.states.get(name)
                    if st is None:
                        continue
                    if kind == "hello":
                        self._on_hello(st, attempt, payload)
                    else:
                        self._on_push(st, attempt, payload)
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
            st = members[0]
            try:
                result = ray.get(ref, timeout=CALL_TIMEOUT_S)
                rc = result["returncode"]
                why = planning.last_line(layout.sweep_log(self.out, st.log))
                st.outcome = (rc == 0, why, f"exit {rc}")
            except ray.exceptions.TaskCancelledError:
                st.outcome = (False, "cancelled", "cancelled")
            except ray.exceptions.RayTaskError as e:
                cause = getattr(e, "cause", None) or e
                text = str(cause).strip().splitlines()
                # Retries spent on a training that died: its own exit says whether a signal
                # stopped it, as the local backend's does.
                rc = getattr(cause, "returncode", None) if isinstance(cause, TrainingDied) else None
                st.outcome = (
                    False,
                    text[-1] if text else type(cause).__name__,
                    f"exit {rc}" if isinstance(rc, int) else "task failed",
                )
            except ray.exceptions.RayError as e:
                text = str(e).strip().splitlines()
                first = text[0][:200] if text else ""
                st.outcome = (False, f"{type(e).__name__}: {first}", "lost")
            for other in members:
                other.outcome = st.outcome
            ended += members
        return ended

    def _finish(self, ended: list[RunState]) -> None:
        for st in ended:
            self.running.pop(st.name, None)
            st.snapshot = None
            ok, why, exit_text = st.outcome or (False, "", "?")
            elapsed = duration(time.monotonic() - st.started) if st.started else "—"
            suffix = ""
            if st.attempts:
                suffix = f" on {st.attempts[-1]['node']}"
                retries = len(st.attempts) - 1
                if retries:
                    steps = ", ".join(f"{a['from_step']:,}" for a in st.attempts[1:])
                    suffix += f", retried {retries}× (resumed from step {steps})"
                    self.tally.notes.append(self._retry_note(st))
            log = layout.sweep_log(self.out, st.log or st.name)
            self.tally.ended(st.p, ok, elapsed, why, exit_text, suffix, log=log)

    @staticmethod
    def _retry_note(st: RunState) -> str:
        parts = []
        for i, a in enumerate(st.attempts, 1):
            start = f"from step {a['from_step']:,}" if a["from_step"] else "from step 0"
            text = f"attempt {i} on {a['node']} {start}"
            if a.get("ended") and i < len(st.attempts):
                text += f", ended: {a['ended']}"
            parts.append(text)
        return f"retried: {st.p.label}: " + "; ".join(parts)

    def _print_progress(self) -> None:
        every = self.opts["progress_every"]
        now = time.monotonic()
        if not every or now - self.last_progress < every:
            return
        self.last_progress = now
        done = sum(
            max(0, st.progress.get("steps", self.start[name]) - self.start[name])
            for name, st in self.states.items()
        )
        rate = sum(st.progress.get("steps_per_s") or 0 for st in self.running.values()) or None
        if rate and not self.projected:
            self.projected = True
            print(projection_line(done, self.total, rate), flush=True)
        print(job_line(done, self.total, rate), flush=True)
        waiting = 0
        for st in sorted(self.running.values(), key=lambda s: s.p.label):
            if not st.attempts:
                waiting += 1
                continue
            pr, total = st.progress, st.p.config.get("total_steps", 0)
            rate = pr.get("steps_per_s")
            line = f"  {st.p.label}: {pr.get('steps', 0):,}/{total:,} steps"
            line += f", {rate:,.0f} steps/s" if rate else ", — steps/s"
            if pr.get("eval") is not None:
                line += f", last eval {pr['eval']:.1f} at step {pr['eval_step']:,}"
            else:
                line += ", no evaluation yet"
            n = len(st.attempts)
            line += f" [{st.attempts[-1]['node']}" + (f", attempt {n}]" if n > 1 else "]")
            print(line, flush=True)
        if waiting or self.pending:
            print(
                f"  {waiting + sum(len(job) for job in self.pending)} run(s) waiting for a "
                "free node",
                flush=True,
            )

    # ---------------------------------------------------------------- the loop
    def run(self) -> int:
        driver_node = ray.get_runtime_context().get_node_id()
        strategy = NodeAffinitySchedulingStrategy(node_id=driver_node, soft=True)
        self.hub = Hub.options(scheduling_strategy=strategy).remote()
        # Markers of a compare killed before its end.
        for old in layout.shared_markers(self.out):
            old.unlink(missing_ok=True)
        marker = layout.sweep_logs(self.out) / self.marker
        if self.opts["transfer"] != "stream":
            atomic_write_bytes(marker, self.token.encode())
        self.tally.skip_finished(self.runs)
        previous = signal.signal(signal.SIGTERM, planning.raise_interrupt)
        try:
            while self.pending or self.running:
                tasks = len({id(st.ref) for st in self.running.values()})
                cap = self.opts["max_concurrent"] or len(self.pending) + tasks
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
        stopped = len(self.running)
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
            f"td3lab compare: interrupted; {stopped} run(s) stopped. "
            "Rerun the same command to continue.",
            file=sys.stderr,
        )
        return 130

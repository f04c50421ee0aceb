"""What runs on a node: one attempt of a task, which fetches its run folders, trains them in
a `td3lab train` subprocess and sends back what changes."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Any

import ray

import td3lab
from td3lab.runfolder import layout
from td3lab.runfolder.transfer import checkpoint_names
from td3lab.sweep.process import TRAIN_MODULE, child_env, launch_argv
from td3lab.sweep.ray.protocol import (
    CALL_TIMEOUT_S,
    DEFAULT_RETRIES,
    HEARTBEAT_S,
    INTERRUPT_GRACE_S,
    PUSH_TIMEOUT_S,
    RESTORE_TIMEOUT_S,
    SCAN_S,
    SYNC_S,
    Folder,
    Hello,
    Push,
    TaskResult,
    TaskSpec,
)
from td3lab.sweep.ray.sending import MemberFolder, Signature, status_last


class TrainingDied(Exception):
    """The training subprocess was killed (a signal, the OOM killer): Ray retries the task.
    Its return code travels with it (as an argument, so that it survives pickling)."""

    def __init__(self, message: str, returncode: int) -> None:
        super().__init__(message, returncode)
        self.message, self.returncode = message, returncode

    def __str__(self) -> str:
        return self.message


@ray.remote(max_retries=DEFAULT_RETRIES, retry_exceptions=[TrainingDied])
def train_task(spec: TaskSpec, hub: Any) -> TaskResult:
    """One run as one Ray task (every retry included)."""
    return Attempt(spec, hub).run()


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


class Attempt:
    """One attempt of one job (a run, or a population of runs) on a node: fetch the
    folders, train, send files back. Each member folder says hello and sends under its
    own run's name; the training's log travels with the first member's files."""

    def __init__(self, spec: TaskSpec, hub: Any) -> None:
        self.spec = spec
        self.hub = hub
        self.name = spec.name  # the job's: its log and its temporary folder
        self.members = [MemberFolder(n) for n in spec.members]
        self.id = uuid.uuid4().hex[:12]
        self.node = _node_name()
        self.log_sent = 0
        self.last_sync = self.last_beat = self.last_scan = time.monotonic()
        self.started = time.monotonic()
        self.proc: subprocess.Popen | None = None
        self.tmp: Path | None = None
        self.courier = ThreadPoolExecutor(max_workers=1, thread_name_prefix="td3lab-courier")

    # The whole attempt -----------------------------------------------------------------
    def run(self) -> TaskResult:
        spec = self.spec
        if spec.version != td3lab.__version__:
            raise RuntimeError(
                f"node {self.node} has td3lab {td3lab.__version__}, the driver "
                f"{spec.version}: install the same td3lab on every node"
            )
        self.mode = self._mode()
        try:
            for m in self.members:
                self._call(lambda m=m: self.hub.hello.remote(m.name, self.id, self._hello()))
            files = [self._fetch_folder(m.name) for m in self.members]
            self._prepare(files)
            del files
            return self._train()
        finally:
            self._kill_child()
            if self.tmp is not None:
                shutil.rmtree(self.tmp, ignore_errors=True)
            self.courier.shutdown(wait=False)

    def _hello(self) -> Hello:
        return Hello(node=self.node, pid=os.getpid(), mode=self.mode)

    def _call(self, make: Any, timeout: float = CALL_TIMEOUT_S) -> Any:
        """Run `ray.get(make())` on the courier thread. A task blocked in ray.get on its
        main thread lends its CPUs back to Ray, which then starts another training on
        them: two trainings on one core, each many times slower. From another thread
        the task keeps its CPUs."""
        return self.courier.submit(lambda: ray.get(make(), timeout=timeout)).result()

    def _mode(self) -> str:
        wanted = self.spec.transfer
        if wanted == "stream":
            return "stream"
        marker = layout.sweep_logs(self.spec.out) / self.spec.marker
        try:
            sees = marker.read_text() == self.spec.token
        except OSError:
            sees = False
        if wanted == "shared" and not sees:
            raise RuntimeError(
                f"--transfer shared, but node {self.node} does not see {self.spec.out}: "
                "mount it at the same path on every node, or use --transfer stream"
            )
        return "shared" if sees else "stream"

    def _fetch_folder(self, name: str) -> Folder | None:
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

    def _prepare(self, files: list[Folder | None]) -> None:
        spec = self.spec
        root = Path(tempfile.gettempdir()) / "td3lab-ray"
        root.mkdir(parents=True, exist_ok=True)
        self._remove_stale(root)
        self.tmp = Path(tempfile.mkdtemp(prefix=f"{self.name}.", dir=root))
        (self.tmp / "owner").write_text(str(os.getpid()))
        if self.mode == "shared":
            self.log = layout.sweep_log(spec.out, self.name)
        else:
            self.log = self.tmp / "train.log"
        for m, held in zip(self.members, files, strict=True):
            if self.mode == "shared":
                m.folder = Path(spec.out) / m.name
            else:
                m.folder = self.tmp / m.name
                m.folder.mkdir()
                m.unpack(held or {})
            m.base_steps = layout.read_progress(m.folder)["steps"]
        self.config_file = None
        if spec.config_toml is not None:
            self.config_file = self.tmp / "config.toml"
            self.config_file.write_bytes(spec.config_toml)

    def _remove_stale(self, root: Path) -> None:
        """Folders that attempts of this job left behind when their worker was killed."""
        for old in root.glob(f"{self.name}.*"):
            try:
                pid = int((old / "owner").read_text())
            except (OSError, ValueError):
                continue
            if not _alive(pid):
                shutil.rmtree(old, ignore_errors=True)

    # The training ------------------------------------------------------------------------
    def _argv(self) -> list[str]:
        """The training's argv after the interpreter: the job the driver made, resumed when
        every folder here holds its run, moved into this node's folders and --config file."""
        resume = all(layout.is_run_folder(m.folder) for m in self.members)
        job = self.spec.resume if resume else self.spec.new
        here = replace(
            job,
            runs=tuple(m.folder for m in self.members),
            config=self.config_file if job.config is not None else None,
        )
        return [*TRAIN_MODULE, *self.spec.command(here)]

    def _train(self) -> TaskResult:
        argv = self._argv()
        env = child_env(self.spec.threads)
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
                launch_argv([sys.executable, *argv]),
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
        return TaskResult(returncode=rc, node=self.node)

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
        pushes, sigs = self._pushes(found, new, sync, final, died)
        for i, push in enumerate(pushes):
            self._push(self.members[i % len(self.members)].name, push)
        for m, sent in zip(self.members, sigs, strict=True):
            m.mark_sent(sent, found[m.name])
        self.last_beat = now
        if sync:
            self.last_sync = now
            self.log_sent += len(pushes[0].log)

    def _pushes(
        self,
        found: dict[str, list[str]],
        new: dict[str, list[str]],
        sync: bool,
        final: bool,
        died: str | None,
    ) -> tuple[list[Push], list[dict[str, Signature]]]:
        """One push per member, with its changed files when `sync`, and the log with the
        first member's; and the signatures of each member's files sent."""
        log = self.log.read_bytes() if sync else b""
        pushes, sigs = [], []
        for i, m in enumerate(self.members):
            push = Push(progress=m.progress(self.started), final=final, died=died)
            sent: dict[str, Signature] = {}
            if sync:
                push.files, sent = m.changed(new[m.name])
                if new[m.name] or final:
                    push.kept = found[m.name]
                if i == 0 and len(log) > self.log_sent:
                    push.log, push.log_name = log[self.log_sent :], self.name
            pushes.append(push)
            sigs.append(sent)
        if sync and len(self.members) > 1:
            pushes += status_last(pushes)
        return pushes, sigs

    def _push(self, name: str, push: Push) -> None:
        send = self.hub.push.remote
        if not self._call(lambda: send(name, self.id, push), PUSH_TIMEOUT_S):
            self._kill_child()
            raise RuntimeError(f"attempt {self.id} of {name} was superseded")

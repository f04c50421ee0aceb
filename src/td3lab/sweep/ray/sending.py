"""A run folder on a node, and what of it has reached the driver: which files changed since
they were sent, and the pushes that carry them."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from td3lab.runfolder import layout
from td3lab.runfolder.transfer import checkpoint_names, inside, travelling_files
from td3lab.sweep.ray.protocol import Folder, Progress, Push

Signature = tuple[int, int, int]  # inode, size, mtime: a file unchanged since it was sent


def signature(path: Path) -> Signature:
    st = path.stat()
    return (st.st_ino, st.st_size, st.st_mtime_ns)


@dataclass
class MemberFolder:
    """One run folder of an attempt (a population's attempt has one per member), and
    what of it has been sent to the driver."""

    name: str
    folder: Path = Path()
    sent: dict[str, Signature] = field(default_factory=dict)
    sent_checkpoints: set[str] = field(default_factory=set)
    base_steps: int = 0

    def unpack(self, files: Folder) -> None:
        """Write the folder the driver sent."""
        for rel, data in files.items():
            path = inside(self.folder, rel)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(data)
        # The driver holds these already: only what changes from here on travels.
        for rel in travelling_files(self.folder):
            self.sent[rel.as_posix()] = signature(self.folder / rel)
        self.sent_checkpoints = set(checkpoint_names(self.folder))

    def progress(self, started: float) -> Progress:
        """Steps and the last evaluation, and the rate of the attempt that started then."""
        read = layout.read_progress(self.folder)
        elapsed = time.monotonic() - started
        done = read["steps"] - self.base_steps
        return Progress(
            steps=read["steps"],
            eval=read["eval"],
            eval_step=read["eval_step"],
            steps_per_s=done / elapsed if elapsed > 0 and done > 0 else None,
        )

    def changed(self, new_ckpts: list[str]) -> tuple[Folder, dict[str, Signature]]:
        """The files changed since they were sent, and their signatures once sent."""
        files: Folder = {}
        sigs: dict[str, Signature] = {}
        # The checkpoints are listed before the CSVs are read: the CSVs sent then hold
        # at least the rows every checkpoint sent has seen.
        for rel in travelling_files(self.folder):
            key = rel.as_posix()
            if key.startswith(f"{layout.CHECKPOINTS}/") and Path(key).name not in new_ckpts:
                continue
            try:
                sig = signature(self.folder / rel)
                if self.sent.get(key) == sig:
                    continue
                files[key] = (self.folder / rel).read_bytes()
            except FileNotFoundError:  # an old checkpoint removed meanwhile
                continue
            sigs[key] = sig
        return files, sigs

    def mark_sent(self, sigs: dict[str, Signature], ckpts: list[str]) -> None:
        """Count these files as sent: the hub has them."""
        self.sent.update(sigs)
        keys = {f"{layout.CHECKPOINTS}/{n}" for n in ckpts}
        self.sent_checkpoints.update(Path(k).name for k in sigs if k in keys)


def status_last(pushes: list[Push]) -> list[Push]:
    """Move each member's run.json and its list of kept checkpoints out of its push, into
    a later push of their own (sent after all the members' pushes).

    A population's new checkpoints and rows reach every member's folder before any
    member's old checkpoints go or its run.json changes: then the driver holds at every
    moment a step all members have, and statuses that agree."""
    later = []
    for push in pushes:
        files = push.files or {}
        status = {layout.STATUS: files.pop(layout.STATUS)} if layout.STATUS in files else {}
        later.append(Push(files=status, kept=push.kept))
        push.kept = None
    return later

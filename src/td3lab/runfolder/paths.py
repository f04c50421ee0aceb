"""Paths a user names for a command to write (`--out`), checked before anything is written:
no command but training writes a run folder's own files, and an output folder that cannot
be made is refused with one line instead of an OS error once the work has begun."""

from __future__ import annotations

import os
from pathlib import Path

from td3lab.errors import UsageError
from td3lab.runfolder import layout


def run_file_owner(path: Path) -> Path | None:
    """The run folder that `path` (symlinks and `..` resolved) is one of the own files of,
    or lies inside one of the own folders of (`checkpoints/`, `tb/`); None otherwise. A
    path elsewhere in a run folder (RUN/video.mp4, RUN/report/) is not its own file."""
    resolved = Path(path).resolve()
    for folder in resolved.parents:
        if layout.is_run_folder(folder):
            if resolved.relative_to(folder).parts[0] in layout.OWN_NAMES:
                return folder
    return None


def refuse_run_files(paths: list[Path], flag: str = "--out") -> None:
    """Refuse, with one line, to write any of `paths` (a command's output and the files it
    writes beside it) when it is a run folder's own file: resume or eval would break."""
    for path in paths:
        owner = run_file_owner(path)
        if owner is not None:
            name = Path(path).resolve().relative_to(owner)
            raise UsageError(
                f"{flag} {path} would write {name} of the run folder {owner}, which only "
                "training writes; name a path outside its own files"
            )


def check_output_folder(path: Path, flag: str = "--out", force: bool = False) -> None:
    """Refuse, with one line, an output folder that cannot be made or written: a dangling
    symbolic link, a file, a path under a file, a folder without write permission, or
    (with `force`, which replaces a folder) a link, whose target is what would be
    replaced. Also a path among a run folder's own files."""
    path = Path(path)
    refuse_run_files([path], flag)
    if path.is_symlink():
        if not path.exists():
            raise UsageError(
                f"{flag} {path} is a symbolic link to {os.readlink(path)}, which does not exist"
            )
        if force:
            raise UsageError(
                f"{flag} {path} is a symbolic link; --force replaces a folder, not a link: "
                f"name the folder it points to, {path.resolve()}"
            )
    if path.exists():
        if not path.is_dir():
            raise UsageError(f"{flag} {path} is a file, not a folder")
        if not os.access(path, os.W_OK | os.X_OK):
            raise UsageError(f"{flag} {path}: no permission to write in it")
        return
    # The folder is made with its parents: the nearest that exists must be a folder one
    # may write in. Walking the path as spelled is what mkdir does with `..` too.
    for parent in path.parents:
        if not os.path.lexists(parent):
            continue
        if parent.is_symlink() and not parent.exists():
            raise UsageError(
                f"{flag} {path}: {parent} is a symbolic link to {os.readlink(parent)}, "
                "which does not exist"
            )
        if not parent.is_dir():
            raise UsageError(f"{flag} {path}: {parent} is a file, not a folder")
        if not os.access(parent, os.W_OK | os.X_OK):
            raise UsageError(f"{flag} {path}: no permission to make a folder in {parent}")
        return

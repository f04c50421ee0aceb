"""`td3lab report --keep-runs DIR`: a result's evidence, kept beside its report. Each run's
metric files (config.json, run.json and the CSVs; never its checkpoints, TensorBoard files or
logs) go into DIR under the name the report gives the run, with the `compare` commands of its
sweep, so that `td3lab report DIR` on a fresh clone reads the same numbers and a lost machine
costs the runs' checkpoints, not their evidence."""

from __future__ import annotations

import shutil
from pathlib import Path

from td3lab.errors import UsageError
from td3lab.report.summary import folder_label, label_root
from td3lab.runfolder import layout
from td3lab.runfolder.files import atomic_folder, atomic_write_bytes
from td3lab.runfolder.paths import check_output_folder

FLAG = "--keep-runs"


def plan(
    runs: list[Path], paths: list[Path], dest: Path, out: Path
) -> tuple[dict[Path, Path], dict[Path, Path], list[str]]:
    """Where the report reads each run (its copy under `dest`), which runs to copy there,
    and a line for each copy kept as it is; every copy checked before anything is written.
    A copy replaces an earlier copy of the same run that got no further, never another
    run, a run folder, other files, or the report's own folder."""
    check_output_folder(dest, FLAG)
    dest_abs, report = dest.resolve(), out.resolve()
    if report == dest_abs or report in dest_abs.parents:
        raise UsageError(
            f"{FLAG} {dest} lies in the report's folder {out}, which a report replaces "
            "whole; keep the runs beside it"
        )
    root = label_root(paths)
    if root is None:
        raise UsageError(
            f"{FLAG}: the runs share no folder but the filesystem's root to name their copies "
            "from; give PATHs under one folder"
        )
    read: dict[Path, Path] = {}
    copy: dict[Path, Path] = {}
    notes: list[str] = []
    for run in runs:
        source = Path(run).resolve()
        if source in dest_abs.parents:
            raise UsageError(
                f"{FLAG} {dest} lies in the run folder {source}, which only training writes"
            )
        if dest_abs in source.parents:
            if _foreign(source):
                raise UsageError(
                    f"{FLAG} {dest} holds the run folder {source}; keep the copies outside "
                    "the folders the runs train in"
                )
            read[source] = source  # a copy kept there already: read as it is
            continue
        label = folder_label(source, root)
        target = read[source] = dest / label
        inside = [p for p in paths if Path(p).resolve() in (dest_abs / label).parents]
        if inside:
            raise UsageError(
                f"{FLAG}: the copy {target} would lie in {inside[0]}, where every later "
                "report of it would count the run twice; keep the copies outside the PATHs"
            )
        if target.resolve() != dest_abs / label or (target.exists() and not target.is_dir()):
            raise UsageError(f"{FLAG}: {target} is not a folder of kept metric files")
        note = _replaceable(source, target) if target.is_dir() else None
        if note:
            notes.append(note)
        else:
            copy[source] = target
    return read, copy, notes


def _foreign(folder: Path) -> str | None:
    """The first file of `folder` that a kept copy does not hold (hidden names last)."""
    try:
        names = [p.name for p in folder.iterdir() if p.name not in layout.METRIC_FILES]
    except OSError as e:
        raise UsageError(f"{FLAG}: {folder} cannot be read ({e.strerror})") from None
    return min(names, key=lambda n: (n.startswith("."), n)) if names else None


def _replaceable(source: Path, target: Path) -> str | None:
    """Refuse to replace anything but an earlier copy of this run; None when the copy may be
    refreshed, or why it is kept as it is (it got further than the run here has)."""
    foreign = _foreign(target)
    if foreign:
        raise UsageError(
            f"{FLAG}: {target} holds {foreign}, so it is a run folder or someone's files, "
            "not a kept copy; name another DIR"
        )
    if _identity(source) != _identity(target):
        raise UsageError(
            f"{FLAG}: {target} is a copy of another run (its config.json differs from "
            f"{source}'s); name another DIR"
        )
    here, kept = _steps(source), _steps(target)
    if here < kept:
        return (
            f"{target} is kept as it is: its {kept:,} steps are more than the {here:,} of "
            f"{source} (a run started again?)"
        )
    return None


def _identity(run: Path) -> dict:
    """A run's config without the length it trains to, which extending it changes."""
    return {k: v for k, v in layout.read_config(run).items() if k != "total_steps"}


def _steps(run: Path) -> int:
    return layout.read_status(run).count("steps_done") or 0


def keep(kept: dict[Path, Path]) -> None:
    """Copy each run's metric files into its kept folder, which takes the earlier copy's
    place whole; and beside the runs, each sweep's compare commands added to those kept.
    Everything is read before anything is written."""
    files = {
        target: {name: _complete(source / name) for name in sorted(layout.METRIC_FILES)}
        for source, target in kept.items()
    }
    commands: dict[Path, list[bytes]] = {}
    for source, target in kept.items():
        listed = _complete(layout.sweep_logs(source.parent) / layout.COMMANDS)
        path = layout.sweep_logs(target.parent) / layout.COMMANDS
        if listed is not None and path not in commands:
            earlier = _complete(path) or b""
            lines = earlier.splitlines(keepends=True) + listed.splitlines(keepends=True)
            commands[path] = list(dict.fromkeys(lines))  # a command started again, once
    for target, contents in files.items():
        target.parent.mkdir(parents=True, exist_ok=True)
        for stale in target.parent.glob(f".{target.name}.*.new"):
            shutil.rmtree(stale, ignore_errors=True)  # what a killed keep left
        with atomic_folder(target) as tmp:
            for name, data in contents.items():
                if data is not None:
                    atomic_write_bytes(tmp / name, data)
    for path, lines in commands.items():
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(path, b"".join(lines))


def _complete(path: Path) -> bytes | None:
    """A file's bytes up to its last complete line (a live run may be writing a row), or
    None where it does not exist."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as e:
        raise UsageError(f"{FLAG}: {path} cannot be read ({e.strerror})") from None
    if path.suffix in (".csv", ".txt") and not data.endswith(b"\n"):
        data = data[: data.rfind(b"\n") + 1]
    return data

"""A run folder as bytes, and back: what travels between a Ray task's node and the driver
(`sweep.ray`), and the order of writes that keeps the folder resumable at every moment."""

from __future__ import annotations

import contextlib
from pathlib import Path

from td3lab.runfolder import layout
from td3lab.runfolder.files import atomic_write_bytes


def _skipped(rel: Path) -> bool:
    """The lock, temporary files (`.lock`, `.NAME.tmp`) and checkpoints set aside as
    damaged (`NAME.damaged`) never travel."""
    return any(part.startswith(".") for part in rel.parts) or layout.is_set_aside(rel.name)


def checkpoint_names(folder: Path) -> list[str]:
    """Checkpoint file names, oldest first."""
    try:
        names = [p.name for p in layout.checkpoint_dir(folder).iterdir()]
    except OSError:
        return []
    steps = {n: layout.checkpoint_step(n) for n in names}
    return sorted((n for n, s in steps.items() if s is not None), key=lambda n: steps[n])


def travelling_files(folder: Path) -> list[Path]:
    """Every file of a run folder that travels, as paths relative to it."""
    if not folder.is_dir():
        return []
    out = []
    for path in sorted(folder.rglob("*")):
        rel = path.relative_to(folder)
        if not _skipped(rel) and path.is_file():
            out.append(rel)
    return out


def folder_snapshot(folder: Path) -> dict[str, bytes]:
    """What a task needs to carry on a run: every file except the older checkpoints."""
    ckpts = checkpoint_names(folder)
    older = {f"{layout.CHECKPOINTS}/{n}" for n in ckpts[:-1]}
    files: dict[str, bytes] = {}
    for rel in travelling_files(folder):
        key = rel.as_posix()
        if key not in older:
            with contextlib.suppress(FileNotFoundError):
                files[key] = (folder / rel).read_bytes()
    return files


def inside(folder: Path, rel: str) -> Path:
    """`folder/rel`, refusing a path that would leave the folder."""
    parts = Path(rel).parts
    if not parts or Path(rel).is_absolute() or any(p in ("..", "") for p in parts):
        raise ValueError(f"refusing file path {rel!r}")
    return folder.joinpath(*parts)


def write_files(folder: Path, files: dict[str, bytes], checkpoints: list[str] | None) -> None:
    """Write a bundle into a run folder, each file atomically, in an order that keeps the
    folder resumable at every moment: the CSVs and the rest first, then new checkpoints (so
    no checkpoint has seen more CSV rows than the folder holds), then old checkpoints go,
    and run.json, which says what the folder is, comes last."""

    def order(rel: str) -> int:
        return 2 if rel == layout.STATUS else 1 if rel.startswith(f"{layout.CHECKPOINTS}/") else 0

    for rel in sorted(files, key=order):
        if order(rel) == 2:
            continue
        path = inside(folder, rel)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(path, files[rel])
    if checkpoints is not None:
        keep = set(checkpoints)
        for name in checkpoint_names(folder):
            if name not in keep:
                (layout.checkpoint_dir(folder) / name).unlink(missing_ok=True)
    if layout.STATUS in files:
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(folder / layout.STATUS, files[layout.STATUS])

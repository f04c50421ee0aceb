"""`td3lab report --keep-runs DIR`: a result's evidence, kept beside its report. Each run's
metric files (config.json, run.json and the CSVs; never its checkpoints, TensorBoard files or
logs) go into DIR under the name the report gives the run, with the `compare` commands of its
sweep, so that `td3lab report DIR` on a fresh clone writes the same report and a lost
machine costs only the checkpoints."""

from __future__ import annotations

from pathlib import Path

from td3lab.errors import UsageError
from td3lab.report.summary import folder_label
from td3lab.runfolder import layout
from td3lab.runfolder.files import atomic_folder, atomic_write_bytes
from td3lab.runfolder.paths import check_output_folder

FLAG = "--keep-runs"


def kept_folders(runs: list[Path], root: Path | None, dest: Path) -> dict[Path, Path]:
    """{run folder: its copy under `dest`}, every copy checked before anything is written: a
    copy replaces an earlier copy of the same name, never a run folder nor other files."""
    check_output_folder(dest, FLAG)
    if root is None:
        raise UsageError(
            f"{FLAG}: the runs share no folder but the filesystem's root to name their copies "
            "from; give PATHs under one folder"
        )
    dest_abs = dest.resolve()
    out: dict[Path, Path] = {}
    for run in runs:
        source = Path(run).resolve()
        if dest_abs == source or dest_abs in source.parents:
            continue  # a copy kept there already: read as it is
        if source in dest_abs.parents:
            raise UsageError(
                f"{FLAG} {dest} lies in the run folder {source}, which only training writes"
            )
        target = dest / folder_label(source, root)
        if target.is_symlink() or (target.exists() and not target.is_dir()):
            raise UsageError(f"{FLAG}: {target} is not a folder of kept metric files")
        if target.is_dir():
            names = [p.name for p in target.iterdir() if p.name not in layout.METRIC_FILES]
            foreign = sorted(names, key=lambda n: (n.startswith("."), n))  # hidden ones last
            if foreign:
                raise UsageError(
                    f"{FLAG}: {target} holds {foreign[0]}, so it is a run folder or someone's "
                    "files, not a kept copy; name another DIR"
                )
        out[source] = target
    return out


def keep(kept: dict[Path, Path]) -> None:
    """Copy each run's metric files into its kept folder, which takes the earlier copy's
    place whole; and each sweep's list of compare commands beside its runs."""
    commands: dict[Path, bytes] = {}
    for source, target in kept.items():
        files = {name: _complete(source / name) for name in sorted(layout.METRIC_FILES)}
        target.parent.mkdir(parents=True, exist_ok=True)
        with atomic_folder(target) as tmp:
            for name, data in files.items():
                if data is not None:
                    atomic_write_bytes(tmp / name, data)
        listed = _complete(layout.sweep_logs(source.parent) / layout.COMMANDS)
        if listed is not None:
            commands[layout.sweep_logs(target.parent) / layout.COMMANDS] = listed
    for path, data in commands.items():
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(path, data)


def _complete(path: Path) -> bytes | None:
    """A file's bytes up to its last complete line (a live run may be writing a row), or
    None where it does not exist."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None
    if path.suffix in (".csv", ".txt") and not data.endswith(b"\n"):
        data = data[: data.rfind(b"\n") + 1]
    return data

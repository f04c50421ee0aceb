"""How run-folder files are written and read: atomic whole-file writes, whole-row CSV
appends, CSVs read while they grow, TensorBoard. `layout` says which files there are."""

from __future__ import annotations

import contextlib
import csv
import ctypes
import errno
import io
import json
import os
import shutil
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from td3lab.errors import UsageError


@contextlib.contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """A temporary path beside `path` to write to; on success it is fsynced and renamed
    over `path`, and the folder fsynced so that the rename survives a power loss too; on
    any failure it is removed. Readers only ever see a complete file."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o644)  # mkstemp's 0600 would hide run files from other users
        fsync_path(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_folder(path.parent)


@contextlib.contextmanager
def atomic_folder(path: Path) -> Iterator[Path]:
    """A temporary folder beside `path` to fill; on success it takes `path`'s place whole,
    an existing folder there being exchanged with it in one rename and then removed; on
    any failure it is removed. A kill at any moment leaves at `path` either the old folder
    or the new one (and perhaps a hidden `.NAME.*.new` folder beside it). Not `.tmp`: a
    run folder's resume removes its `.*.tmp` files, and a report may lie in one."""
    path = Path(path)
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.", suffix=".new"))
    try:
        yield tmp
        os.chmod(tmp, 0o755)  # mkdtemp's 0700 would hide the report from other users
        fsync_path(tmp)
        if os.path.lexists(path):
            _exchange(tmp, path)
            shutil.rmtree(tmp)  # the old folder, now under the temporary name
        else:
            os.rename(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _fsync_folder(path.parent)


def fsync_path(path: Path) -> None:
    """fsync a file or a folder by its path (a folder: so that a rename in it is durable)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_folder(folder: Path) -> None:
    """The rename's durability, at best: the new file is in place whatever this says, and
    some filesystems (FUSE, network mounts) refuse to fsync a folder."""
    with contextlib.suppress(OSError):
        fsync_path(folder)


def _exchange(a: Path, b: Path) -> None:
    """Swap the names of two folders in one step: Linux's renameat2(RENAME_EXCHANGE).
    Where the system or the filesystem lacks it, three renames, `b` briefly absent."""
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        renameat2 = None
    if renameat2 is not None:
        at_fdcwd, rename_exchange = -100, 2
        if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
            return
        err = ctypes.get_errno()
        if err not in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP):
            raise OSError(err, os.strerror(err), str(b))
    aside = a.with_name(a.name + ".old")
    os.rename(b, aside)
    os.rename(a, b)
    os.rename(aside, a)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` atomically (temporary file, fsync, rename)."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def write_json(path: Path, data: Any) -> None:
    atomic_write_text(path, json.dumps(data, indent=2, sort_keys=False) + "\n")


def _format(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)
    return str(value)


class CsvLog:
    """An append-only CSV whose rows each go out in one `write` call, then are flushed:
    a kill leaves only complete rows behind."""

    def __init__(self, path: Path, header: list[str]) -> None:
        self.path = Path(path)
        self.header = header
        new = not self.path.exists()
        self.rows = 0 if new else max(0, len(self.path.read_bytes().splitlines()) - 1)
        self.fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        if new:
            self._write_line(header)

    def _write_line(self, values: list[Any]) -> None:
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow(values)
        os.write(self.fd, buf.getvalue().encode())

    def write(self, row: dict[str, Any]) -> None:
        try:
            self._write_line([_format(row.get(k)) for k in self.header])
        except OSError as e:  # os.write names no file; the message should
            raise OSError(e.errno, e.strerror, str(self.path)) from None
        self.rows += 1

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


def _complete_lines(path: Path) -> list[bytes]:
    """A CSV's lines that end in a newline (a kill can leave the last one cut short)."""
    path = Path(path)
    lines = path.read_bytes().splitlines(keepends=True) if path.exists() else []
    return [line for line in lines if line.endswith(b"\n")]


def truncate_rows(path: Path, header: list[str], rows: int) -> None:
    """Keep the header and the first `rows` complete rows: what a checkpoint had seen."""
    atomic_write_bytes(Path(path), truncated_rows(path, header, rows))


def truncated_rows(path: Path, header: list[str], rows: int) -> bytes:
    """What `truncate_rows` writes, or the UsageError it would refuse with, writing nothing:
    a log with fewer rows, or with columns of a newer td3lab."""
    path = Path(path)
    lines = _complete_lines(path)
    if not lines:
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow(header)
        lines = [buf.getvalue().encode()]
    if len(lines) - 1 < rows:
        raise UsageError(f"{path} has {len(lines) - 1} rows, its checkpoint saw {rows}")
    return b"".join(_with_header(path, lines[: rows + 1], header))


def _with_header(path: Path, lines: list[bytes], header: list[str]) -> list[bytes]:
    """A log written before a column was added gets that column, empty in its old rows,
    so that rows appended from now on line up with the header."""
    found = next(csv.reader([lines[0].decode(errors="replace")]), [])
    if found == header:
        return lines
    unknown = [k for k in found if k not in header]
    if unknown:
        raise UsageError(
            f"{path} has columns this td3lab does not write ({', '.join(unknown[:3])}): "
            "it comes from a newer td3lab"
        )
    buf = io.StringIO()
    writer = csv.DictWriter(buf, header, lineterminator="\n", restval="")
    writer.writeheader()
    for values in csv.reader(line.decode(errors="replace") for line in lines[1:]):
        if len(values) != len(found):
            raise UsageError(f"{path} has a row of {len(values)} values under {len(found)} columns")
        writer.writerow(dict(zip(found, values, strict=True)))
    return [buf.getvalue().encode()]


def read_csv(path: Path) -> list[dict[str, str]]:
    """Rows of a run-folder CSV, ignoring a last line cut off without its newline."""
    text = Path(path).read_text()
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    return list(csv.DictReader(io.StringIO(text)))


def _quiet_writer_threads() -> None:
    """TensorBoard's writer thread re-raises an OS error (a full disk) into Python's thread
    hook, which prints a long traceback; the main thread gets the same error at its next
    call and reports it as one line, so the thread's copy is dropped."""
    previous = threading.excepthook
    if getattr(previous, "td3lab", False):
        return

    def hook(args: Any) -> None:
        if isinstance(args.exc_value, OSError) and type(args.thread).__name__.startswith(
            "_AsyncWriter"
        ):
            return
        previous(args)

    hook.td3lab = True  # type: ignore[attr-defined]
    threading.excepthook = hook


class TensorBoard:
    """TensorBoard scalars under `tb/`; a no-op when disabled. Its OS errors name the folder."""

    def __init__(self, folder: Path | None, purge_step: int | None = None) -> None:
        self.writer = None
        self.folder = folder
        if folder is not None:
            from torch.utils.tensorboard import SummaryWriter

            _quiet_writer_threads()
            # purge_step: TensorBoard drops the events from that step on, written before.
            with self._naming_errors():
                self.writer = SummaryWriter(log_dir=str(folder), purge_step=purge_step)

    @contextlib.contextmanager
    def _naming_errors(self) -> Iterator[None]:
        try:
            yield
        except OSError as e:
            raise OSError(e.errno, e.strerror, str(self.folder)) from None

    def scalars(self, prefix: str, values: dict[str, Any], step: int) -> None:
        if self.writer is None:
            return
        with self._naming_errors():
            for k, v in values.items():
                if isinstance(v, int | float) and k not in ("step", "wall_time"):
                    self.writer.add_scalar(f"{prefix}/{k}", v, step)

    def close(self, quiet: bool = False) -> None:
        """Flush and close; `quiet` after a failure, when the writer's error is known."""
        writer, self.writer = self.writer, None
        if writer is None:
            return
        try:
            with self._naming_errors():
                writer.close()
        except OSError:
            if not quiet:
                raise


def last_row(path: Path) -> dict[str, str] | None:
    """The last complete row of a CSV, read from its end (the file may be growing)."""
    try:
        with open(path, "rb") as f:
            header = f.readline().decode(errors="replace")
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - 8192))
            tail = f.read().decode(errors="replace")
    except OSError:
        return None
    lines = tail.split("\n")[:-1]  # the part after the last newline is not a row yet
    if not lines or (len(lines) == 1 and size <= len(header)):
        return None
    names = next(csv.reader([header]), [])
    values = next(csv.reader([lines[-1]]), [])
    if len(values) != len(names) or values == names:
        return None
    return dict(zip(names, values, strict=True))

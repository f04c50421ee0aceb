"""td3lab's files of tensors (checkpoints, best policies, exported actors): safetensors
files with JSON metadata, never pickle.

A checkpoint is one `.safetensors` file holding a state dict: every tensor a run needs
(networks, optimizer moments, replay buffer, random generator states) and, in the file's
metadata, the config and the rest of the state as JSON. This module composes and splits
state dicts and knows no field of theirs: each part checks its own when it loads. One file
is written atomically (temporary file, then rename), so a kill at any moment leaves the
previous checkpoint whole.

Loading parses only the safetensors header and raw tensor bytes: a file from a stranger
can be wrong, but it cannot run code. Every file carries a SHA-256 of its tensors and
metadata, checked on every read, so that bit rot or an incomplete copy is told apart from
a file that is wrong by construction (docs/checkpoints.md).
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import re
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from td3lab.config import Config, from_dict
from td3lab.errors import UsageError
from td3lab.runfolder import layout
from td3lab.runfolder.files import atomic_path

FORMAT = "td3lab-checkpoint-3"
POLICY_FORMAT = "td3lab-policy-3"
EXPORT_FORMAT = "td3lab-exported-actor-2"
# Formats of earlier td3lab versions: refused with a line that says so, never misread.
OLD_FORMATS = (
    "td3lab-checkpoint-1", "td3lab-checkpoint-2", "td3lab-policy-1", "td3lab-policy-2",
    "td3lab-exported-actor-1",
)  # fmt: skip
HASH_KEY = "sha256"
# Every td3lab format's name: its kind, then its number. The format of each kind that this
# version reads, to tell a file of an earlier or a later td3lab from a foreign one.
FORMAT_NAME = re.compile(r"^td3lab-(checkpoint|policy|exported-actor)-(\d+)$")
CURRENT = {
    m.group(1): int(m.group(2))
    for m in map(FORMAT_NAME.match, (FORMAT, POLICY_FORMAT, EXPORT_FORMAT))
    if m
}
KIND_NOUNS = {
    "checkpoint": "checkpoint",
    "policy": "policy file",
    "exported-actor": "exported actor",
}
MAX_HEADER = 100 * 2**20  # bytes: far more than any td3lab header


class DamagedFile(UsageError):
    """A td3lab file whose content is not what was written: its hash does not match, or it
    was cut short. A resume falls back to an earlier checkpoint past one of these."""


def content_hash(tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> str:
    """SHA-256 of every tensor (name, dtype, shape, bytes) and every metadata entry but
    the hash itself, in sorted order."""
    h = hashlib.sha256()
    for key in sorted(metadata):
        if key != HASH_KEY:
            h.update(json.dumps([key, metadata[key]]).encode())
    for key in sorted(tensors):
        t = tensors[key].detach().contiguous().cpu()
        h.update(json.dumps([key, str(t.dtype), list(t.shape)]).encode())
        h.update(memoryview(t.reshape(-1).view(torch.uint8).numpy()))
    return h.hexdigest()


def write(path: Path, tensors: dict[str, torch.Tensor], metadata: dict[str, Any]) -> None:
    """Atomically write tensors plus JSON metadata (each value serialised separately) and
    their content hash. A full disk or another OS error is an OSError naming `path`."""
    meta = {k: v if isinstance(v, str) else json.dumps(v) for k, v in metadata.items()}
    tensors = {k: t.detach().contiguous().cpu() for k, t in tensors.items()}
    meta[HASH_KEY] = content_hash(tensors, meta)
    # Straight to disk: a serialised copy of a full replay buffer would double peak memory.
    with atomic_path(path) as tmp:
        try:
            save_file(tensors, str(tmp), meta)
        except OSError as e:
            raise OSError(e.errno, e.strerror, str(path)) from None
        except Exception as e:  # safetensors reports OS errors as its own type, "os error N"
            code = re.search(r"os error (\d+)", str(e))
            if code is None:
                raise
            number = int(code.group(1))
            raise OSError(number, os.strerror(number), str(path)) from None


@dataclass
class Loaded:
    path: Path
    tensors: dict[str, torch.Tensor]
    metadata: dict[str, str]

    def json(self, key: str) -> Any:
        try:
            return json.loads(self.metadata[key])
        except (KeyError, ValueError, RecursionError):
            raise UsageError(f"{self.path} is not a td3lab file (no valid '{key}')") from None

    def config(self) -> Config:
        values = self.json("config")
        if not isinstance(values, dict):
            raise UsageError(f"{self.path} holds no valid config")
        return from_dict(values)


def header_format(path: Path) -> str | None:
    """The format named in a safetensors header, read as JSON without the tensors: what
    tells a td3lab file cut short from a file that never was one."""
    try:
        with open(path, "rb") as f:
            (size,) = struct.unpack("<Q", f.read(8))
            if size > MAX_HEADER:
                return None
            header = json.loads(f.read(size))
        return header.get("__metadata__", {}).get("format")
    except (OSError, struct.error, ValueError, AttributeError, RecursionError):
        return None


def cut_in_header(path: Path) -> bool:
    """Whether the file is the start of a safetensors file that ends inside its header:
    shorter than the header's 8-byte length, or than the header that length announces, and
    what there is of that header is the ASCII start of a JSON object, as td3lab writes it.
    A whole file of another kind (a pickle, a `torch.save` zip, random bytes) is none of
    these: its first 8 bytes announce no such header, or what follows is binary."""
    try:
        with open(path, "rb") as f:
            head = f.read(8)
            if len(head) < 8:  # the missing bytes are the length's high ones: it could fit
                return int.from_bytes(head, "little") <= MAX_HEADER
            size = int.from_bytes(head, "little")
            start = f.read(min(size, MAX_HEADER))
    except OSError:
        return False
    return (
        2 <= size <= MAX_HEADER
        and len(start) < size
        and (not start or start[:1] == b"{")
        and all(32 <= b < 127 for b in start)
    )


def in_a_run(path: Path) -> bool:
    """Whether `path` has a checkpoint's name in a run folder's checkpoints: a file only
    td3lab writes there, so one that is cut short is a damaged copy, never a foreign file."""
    path = Path(path)
    return (
        layout.checkpoint_step(path.name) is not None
        and path.parent.name == layout.CHECKPOINTS
        and layout.is_run_folder(path.parent.parent)
    )


def wrong_format(path: Path, found: Any, formats: tuple[str, ...]) -> str:
    """Why a readable safetensors file of format `found` is refused, where `formats` are read."""
    m = FORMAT_NAME.match(found) if isinstance(found, str) else None
    current = CURRENT.get(m.group(1)) if m else None
    if m is None or current is None or int(m.group(2)) <= current:
        return f"{path} is not a td3lab checkpoint (format {found!r})"
    # A td3lab newer than this one: say so, rather than call it a foreign file.
    return (
        f"{path} is a td3lab {KIND_NOUNS[m.group(1)]} of format {int(m.group(2))}; this "
        f"td3lab reads format {current}: a newer td3lab wrote it, use that one to read it"
    )


def read(path: Path, formats: tuple[str, ...] = (FORMAT, POLICY_FORMAT)) -> Loaded:
    """Read a td3lab safetensors file and check its content hash; anything else is one
    clear UsageError (a DamagedFile for a td3lab file that is not as it was written: its
    hash fails, its header is whole and its data is not, or it is a run's checkpoint cut
    short anywhere in its header, down to an empty file)."""
    path = Path(path)
    if path.is_dir():
        raise UsageError(f"{path} is a folder, not a checkpoint file")
    if not path.is_file():
        raise UsageError(f"checkpoint not found: {path}")
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            metadata = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as e:  # noqa: BLE001 - any parse failure of a foreign file is the user's
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        if header_format(path) in formats or (in_a_run(path) and cut_in_header(path)):
            raise DamagedFile(f"{path} is damaged: cut short or corrupted ({first})") from None
        raise UsageError(f"{path} is not a readable td3lab checkpoint ({first})") from None
    found = metadata.get("format")
    if found in OLD_FORMATS:
        raise UsageError(
            f"{path} was written by an earlier td3lab (format {found}); this version reads "
            f"{' and '.join(formats)} only: train again, or use the td3lab that wrote it"
        )
    if found not in formats:
        raise UsageError(wrong_format(path, found, formats))
    if metadata.get(HASH_KEY) != content_hash(tensors, metadata):
        raise DamagedFile(f"{path} is damaged: its content does not match its SHA-256")
    return Loaded(path, tensors, metadata)


def check_finite(tensors: dict[str, torch.Tensor], path: Path, prefix: str = "") -> None:
    """Every floating-point tensor under `prefix` holds finite values only."""
    for key, t in tensors.items():
        if key.startswith(prefix) and t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise UsageError(f"{path}: {key} holds NaN or infinite values")


# A state dict, as every stateful part gives one, is nested dicts whose leaves are tensors
# or JSON values. A file holds its tensors under their paths joined with SEP (no module's
# own key holds one) and the rest as one JSON value.
SEP = "/"


def split_state(state: dict[str, Any], prefix: str = "") -> tuple[dict[str, torch.Tensor], Any]:
    """(tensors by path, the JSON rest) of a nested state dict."""
    tensors: dict[str, torch.Tensor] = {}
    rest: dict[str, Any] = {}
    for key, value in state.items():
        key = str(key)
        if SEP in key:
            raise ValueError(f"state key {key!r} holds {SEP!r}")
        if isinstance(value, torch.Tensor):
            tensors[prefix + key] = value
        elif isinstance(value, dict):
            inner, rest[key] = split_state(value, f"{prefix}{key}{SEP}")
            tensors |= inner
        else:
            rest[key] = value
    return tensors, rest


def join_state(tensors: dict[str, torch.Tensor], rest: Any, path: Path) -> dict[str, Any]:
    """The nested state dict back from a file's tensors and JSON (`path` for the error)."""
    if not isinstance(rest, dict):
        raise UsageError(f"{path} holds no checkpoint state")
    state = copy.deepcopy(rest)
    for key, tensor in tensors.items():
        *parents, leaf = key.split(SEP)
        node = state
        for part in parents:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise UsageError(f"{path}: tensor {key} collides with a value of its state")
        if leaf in node:
            raise UsageError(f"{path}: tensor {key} collides with a value of its state")
        node[leaf] = tensor
    return state


def write_state(path: Path, fmt: str, config: Config, state: dict[str, Any], **extra: Any) -> None:
    """A state dict and its config (and `extra` JSON values) as one td3lab file of format
    `fmt`, atomically."""
    tensors, rest = split_state(state)
    write(
        path,
        tensors,
        {"format": fmt, "config": config.to_dict(), "state": rest, **extra},
    )


def read_state(loaded: Loaded) -> dict[str, Any]:
    try:
        return join_state(loaded.tensors, loaded.json("state"), loaded.path)
    except RecursionError:
        raise UsageError(f"{loaded.path} holds a state nested too deep to be td3lab's") from None

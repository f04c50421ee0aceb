"""Reading run folders (docs/run-folder.md) and grouping them by preset and grid values."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from td3lab.config import flatten
from td3lab.errors import UsageError
from td3lab.runfolder import layout
from td3lab.runfolder.files import read_csv

# Config fields that never make two runs belong to different groups: seed is what a group
# is taken over, and algo is already the first part of the group key.
_NOT_GRID = {"seed", "algo"}


@dataclass
class Run:
    """One run folder, its config, its status and its three CSVs as float columns."""

    path: Path
    config: dict[str, Any]
    status: layout.Status
    episodes: dict[str, np.ndarray]
    evals: dict[str, np.ndarray]
    train: dict[str, np.ndarray]
    warnings: list[str] = field(default_factory=list)

    @property
    def algo(self) -> str:
        return str(self.config["algo"])

    @property
    def seed(self) -> int:
        return int(self.config["seed"])

    @property
    def env_id(self) -> str:
        return str(self.config.get("env_id", "?"))

    @property
    def n_critics(self) -> int:
        return int(self.config.get("n_critics", 1))

    @property
    def total_steps(self) -> int | None:
        value = self.config.get("total_steps")
        return int(value) if isinstance(value, int | float) else None

    @property
    def steps_done(self) -> int:
        """Steps reached: run.json's count, else the latest step any CSV has seen."""
        if self.status.steps_done is not None:
            return self.status.steps_done
        last = [t["step"][-1] for t in (self.episodes, self.evals, self.train) if t["step"].size]
        return int(max(last)) if last else 0

    @property
    def state(self) -> str:
        return self.status.state

    @property
    def finished(self) -> bool:
        return self.status.finished(self.config.get("total_steps"))


@dataclass
class Group:
    """The runs of one preset with one set of grid values: the seeds a statistic is over."""

    algo: str
    grid: tuple[tuple[str, str], ...]
    runs: list[Run]

    @property
    def label(self) -> str:
        if not self.grid:
            return self.algo
        return f"{self.algo} ({', '.join(f'{k}={v}' for k, v in self.grid)})"

    @property
    def slug(self) -> str:
        """A file-name form of the label; a long one keeps its start and a digest of the rest."""
        parts = [self.algo, *(f"{k}-{v}" for k, v in self.grid)]
        text = "".join(c if c.isalnum() or c in "-." else "_" for c in "_".join(parts))
        if len(text) <= 80:
            return text
        return f"{text[:60]}_{hashlib.sha1(text.encode()).hexdigest()[:10]}"

    @property
    def env_id(self) -> str:
        return self.runs[0].env_id

    @property
    def n_critics(self) -> int:
        return max(r.n_critics for r in self.runs)

    @property
    def seeds(self) -> list[int]:
        return [r.seed for r in self.runs]


def find_runs(paths: list[Path]) -> list[Path]:
    """Run folders at or under each path: every folder that holds a config.json."""
    found: list[Path] = []
    for path in paths:
        path = Path(path)
        if not path.exists():
            raise UsageError(f"{path} does not exist")
        if not path.is_dir():
            raise UsageError(f"{path} is not a folder")
        if layout.is_run_folder(path):
            found.append(path)
            continue
        runs = layout.find_run_folders(path)
        if not runs:
            raise UsageError(f"no run folders under {path} (a run folder holds config.json)")
        found += runs
    return list(dict.fromkeys(p.resolve() for p in found))


def _read_table(path: Path, header: list[str]) -> dict[str, np.ndarray]:
    """Float columns of a run-folder CSV. Empty cells are NaN; a missing file has no rows."""
    empty = {k: np.empty(0) for k in header}
    if not path.is_file():
        return empty
    try:
        rows = read_csv(path)
    except UnicodeDecodeError:
        raise UsageError(f"{path}: not a text CSV file") from None
    except OSError as e:
        raise UsageError(f"{path}: cannot be read ({e.strerror})") from None
    if not rows:
        with open(path, encoding="utf-8", errors="replace") as f:
            first = f.readline()
        # A header alone, or a header still being written, is a table with no rows yet.
        if first.endswith("\n"):
            _check_header(path, first.rstrip("\n").split(","), header)
        return empty
    _check_header(path, list(rows[0].keys()), header)
    columns: dict[str, list[float]] = {k: [] for k in header}
    for i, row in enumerate(rows):
        line = i + 2  # the header is line 1
        if None in row:
            raise UsageError(f"{path}: line {line} has more fields than the header")
        for key in header:
            cell = row[key]
            if cell is None:
                raise UsageError(f"{path}: line {line} has fewer fields than the header")
            try:
                columns[key].append(float(cell) if cell.strip() else float("nan"))
            except ValueError:
                raise UsageError(
                    f"{path}: line {line}: column '{key}' holds {cell[:40]!r}, not a number"
                ) from None
    return {k: np.asarray(v, dtype=float) for k, v in columns.items()}


def _check_header(path: Path, got: list[str | None], want: list[str]) -> None:
    missing = [k for k in want if k not in got]
    if missing:
        raise UsageError(
            f"{path}: header lacks column(s) {', '.join(missing)} (is this a td3lab run folder?)"
        )


def load_run(path: Path) -> Run:
    """Read one run folder; a user-facing problem with it raises UsageError."""
    path = Path(path)
    config = layout.read_config(path)
    for key, kind in (("algo", str), ("seed", int)):
        if not isinstance(config.get(key), kind) or isinstance(config.get(key), bool):
            raise UsageError(
                f"{path / layout.CONFIG}: field '{key}' missing or not a {kind.__name__}"
            )
    # run.json only adds status and timing, so a broken one costs those, not the report.
    status = layout.read_status(path)
    warnings = [f"{path.name}: {status.problem}; treated as unfinished"] if status.problem else []
    return Run(
        path=path,
        config=config,
        status=status,
        **{name: _read_table(layout.log_path(path, name), h) for name, h in layout.LOGS.items()},
        warnings=warnings,
    )


def _flatten(d: dict[str, Any]) -> dict[str, str]:
    """Config fields by dotted name, each value as compact JSON (hashable, comparable)."""
    return {k: json.dumps(v, separators=(",", ":")) for k, v in flatten(d).items()}


def grid_fields(runs: list[Run]) -> dict[str, list[str]]:
    """Per algo, the config fields (dotted) whose value differs between its runs.

    These are what `compare --grid` varies; fields that differ only between presets (such as
    n_critics) belong to the preset and do not split it. A field some runs lack (written by
    another td3lab version) does not split either.
    """
    by_algo: dict[str, list[dict[str, str]]] = {}
    for run in runs:
        by_algo.setdefault(run.algo, []).append(_flatten(run.config))
    fields = {}
    for algo, flats in by_algo.items():
        shared = set.intersection(*(set(f) for f in flats)) - _NOT_GRID
        fields[algo] = sorted(k for k in shared if len({f[k] for f in flats}) > 1)
    return fields


def group_runs(runs: list[Run], preset_order: list[str] = ()) -> list[Group]:
    """Groups of runs by (algo, grid values), presets in `preset_order` first, seeds sorted."""
    fields = grid_fields(runs)
    groups: dict[tuple, Group] = {}
    for run in runs:
        flat = _flatten(run.config)
        grid = tuple((k, _show(flat[k])) for k in fields[run.algo])
        groups.setdefault((run.algo, grid), Group(run.algo, grid, [])).runs.append(run)
    order = {name: i for i, name in enumerate(preset_order)}
    result = sorted(groups.values(), key=lambda g: (order.get(g.algo, len(order)), g.algo, g.grid))
    for g in result:
        g.runs.sort(key=lambda r: (r.seed, str(r.path)))
    return result


def _show(value: str) -> str:
    """A flattened JSON value as a user would write it in --set (strings unquoted)."""
    parsed = json.loads(value)
    return parsed if isinstance(parsed, str) else value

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
# Columns a row may leave empty (one critic; no actor update yet), which read as NaN.
# Columns added to a log after runs were written without them: a run folder from before
# has none (read as NaN), or empty cells in the rows it wrote before it resumed.
_ADDED_LATER = {"truncated_fraction", "encoder_loss"}
_MAY_BE_EMPTY = {"actor_loss", "critic_disagreement", *_ADDED_LATER}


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
    diverged_at: int | None = None  # the step where the run diverged (`diverged_step`)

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
        """Steps reached: run.json's count, else the latest step any CSV has seen; for a run
        that diverged, no further than where it did."""
        if self.status.steps_done is not None:
            done = self.status.steps_done
        else:
            tables = (self.episodes, self.evals, self.train)
            last = [t["step"][-1] for t in tables if t["step"].size]
            done = int(max(last)) if last else 0
        return done if self.diverged_at is None else min(done, self.diverged_at)

    @property
    def state(self) -> str:
        return "diverged" if self.diverged_at is not None else self.status.state

    @property
    def state_text(self) -> str:
        """The state, and for a run that diverged where and why."""
        if self.diverged_at is None:
            return self.state
        reason = self.status.text("reason") if self.status.state == "diverged" else None
        why = reason or "its CSVs hold NaN or infinite values from there on"
        return f"diverged at step {self.diverged_at:,} ({why})"

    @property
    def finished(self) -> bool:
        return self.diverged_at is None and self.status.finished(self.config.get("total_steps"))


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
            cell = row.get(key, "") if key in _ADDED_LATER else row[key]
            if cell is None:
                raise UsageError(f"{path}: line {line} has fewer fields than the header")
            try:
                columns[key].append(float(cell) if cell.strip() else float("nan"))
            except ValueError:
                raise UsageError(
                    f"{path}: line {line}: column '{key}' holds {cell[:40]!r}, not a number"
                ) from None
    table = {k: np.asarray(v, dtype=float) for k, v in columns.items()}
    _check_values(path, table)
    return table


# No run writes a value this large (float32 ends at 3.4e38); a larger finite one is a
# damaged or crafted file, on which the figures' axes overflow.
MAX_VALUE = 1e100
MAX_STEP = 10**15


def _check_values(path: Path, table: dict[str, np.ndarray]) -> None:
    """Steps are whole numbers from 0 to MAX_STEP, and no finite value exceeds MAX_VALUE
    (NaN and infinities are a divergence's, which the report shows as one)."""
    step = table["step"]
    bad = ~(np.isfinite(step) & (step >= 0) & (step <= MAX_STEP) & (step == np.round(step)))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise UsageError(f"{path}: line {i + 2}: step {step[i]:g} is no step of a run")
    for key, values in table.items():
        huge = np.isfinite(values) & (np.abs(values) > MAX_VALUE)
        if huge.any():
            i = int(np.flatnonzero(huge)[0])
            raise UsageError(
                f"{path}: line {i + 2}: column '{key}' holds {values[i]:g}, which no run writes"
            )


def _check_header(path: Path, got: list[str | None], want: list[str]) -> None:
    missing = [k for k in want if k not in got and k not in _ADDED_LATER]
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
    for key in ("n_critics", "total_steps"):  # where present: counts the report uses
        value = config.get(key)
        if key in config and (not isinstance(value, int) or isinstance(value, bool) or value < 1):
            raise UsageError(f"{path / layout.CONFIG}: field '{key}' is not a whole number ≥ 1")
    # run.json only adds status and timing, so a broken one costs those, not the report.
    status = layout.read_status(path)
    warnings = [f"{path.name}: {status.problem}; treated as unfinished"] if status.problem else []
    tables = {name: _read_table(layout.log_path(path, name), h) for name, h in layout.LOGS.items()}
    diverged_at, tables = diverged_step(status, tables)
    if diverged_at is not None and status.state != "diverged":
        warnings.append(
            f"{path.name}: its CSVs hold NaN or infinite values from step {diverged_at:,} on "
            "(written by a td3lab that did not stop a diverging run); shown as diverged there"
        )
    return Run(
        path=path, config=config, status=status, **tables, warnings=warnings,
        diverged_at=diverged_at,
    )  # fmt: skip


def diverged_step(
    status: layout.Status, tables: dict[str, dict[str, np.ndarray]]
) -> tuple[int | None, dict[str, dict[str, np.ndarray]]]:
    """Where a run diverged, and its tables up to there: run.json's `diverged_at_step`, or
    for a folder an older td3lab wrote on through a divergence, the step of the first row
    holding a NaN or infinite value (an empty cell reads as NaN, but no cell is empty in
    any row from that step on: all of them are cut)."""
    at = status.count("diverged_at_step") if status.state == "diverged" else None
    for name, table in tables.items():
        always = [k for k in layout.LOGS[name] if k not in _MAY_BE_EMPTY]
        finite = np.isfinite(np.stack([table[k] for k in always], axis=1)).all(axis=1)
        rows = np.flatnonzero(~finite)
        if rows.size:
            step = int(table["step"][rows[0]])
            at = step if at is None else min(at, step)
    if at is None or status.state == "diverged":
        return at, tables
    cut = {
        name: {k: v[table["step"] < at] for k, v in table.items()} for name, table in tables.items()
    }
    return at, cut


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

"""The report's machine-readable summary: `summary.csv`, one row per run, and
`summary.json`, the same rows with where they came from (td3lab version and commit, torch,
machine, the commands that trained them, total wall time). docs/report.md defines each
column."""

from __future__ import annotations

import csv
import io
import json
import math
import os
from datetime import date
from pathlib import Path
from typing import Any

import numpy as np

from td3lab.report.metrics import GroupMetrics, RunMetrics
from td3lab.runfolder import layout
from td3lab.runfolder.files import atomic_write_text

# A collapse: the smoothed training curve falls this fraction of the reward scale S below
# its running peak (the "High" stability word's bound on the largest drop).
COLLAPSE_FRACTION = 0.2

SUMMARY_FILES = ("summary.csv", "summary.json")

COLUMNS = (
    "group", "algo", "env_id", "seed", "folder", "status", "steps_done", "total_steps",
    "final_eval_return", "final_eval_step", "best_eval_return", "best_eval_step",
    "final_eval_truncated_fraction", "truncated_fraction_last_20pct", "stands",
    "train_return_last_100", "train_episodes", "threshold", "first_step_at_threshold",
    "first_walking_eval_step", "first_eval_step_at_threshold", "evals_falling_after_threshold",
    "collapses", "largest_drop", "wall_time_s", "steps_per_s", "updates_per_s", "device",
    "device_name", "device_kind", "cpu_cores", "precision", "compiled", "population",
    "torch_version", "td3lab_version", "td3lab_commit",
)  # fmt: skip


def run_row(gm: GroupMetrics, m: RunMetrics, root: Path | None, threshold: float | None) -> dict:
    run, status, ev = m.run, m.run.status, m.run.evals
    best = int(np.argmax(ev["return_mean"])) if ev["return_mean"].size else None
    scale = gm.scale
    # Typed reads: a hand-edited run.json's value of the wrong type is unknown (empty).
    population = status.population
    return {
        "group": gm.group.label,
        "algo": run.algo,
        "env_id": run.env_id,
        "seed": run.seed,
        "folder": folder_label(run.path, root),
        "status": run.state,
        "steps_done": run.steps_done,
        "total_steps": run.total_steps,
        "final_eval_return": _f(ev["return_mean"][-1]) if ev["return_mean"].size else None,
        "final_eval_step": int(ev["step"][-1]) if ev["step"].size else None,
        "best_eval_return": _f(ev["return_mean"][best]) if best is not None else None,
        "best_eval_step": int(ev["step"][best]) if best is not None else None,
        "final_eval_truncated_fraction": _f(ev["truncated_fraction"][-1])
        if ev["truncated_fraction"].size
        else None,
        "truncated_fraction_last_20pct": _f(m.truncated_late),
        "stands": m.stands,
        "train_return_last_100": _f(m.train_last),
        "train_episodes": int(run.episodes["return"].size),
        "threshold": threshold,
        "first_step_at_threshold": int(m.reach_step) if m.reach_step is not None else None,
        "first_walking_eval_step": m.milestones.walk_step,
        "first_eval_step_at_threshold": m.milestones.reach_step,
        "evals_falling_after_threshold": m.milestones.falls,
        "collapses": collapses(m.smoothed, COLLAPSE_FRACTION * scale)
        if math.isfinite(scale)
        else None,
        "largest_drop": _f(m.max_drop),
        "wall_time_s": _f(m.wall_time),
        "steps_per_s": _f(m.steps_per_s),
        "updates_per_s": _f(m.updates_per_s),
        "device": status.text("device"),
        "device_name": status.text("device_name"),
        "device_kind": _kinds(status),
        "cpu_cores": status.count("cpu_cores"),
        "precision": status.text("precision"),
        "compiled": status.flag("compiled"),
        "population": len(population) if population else 1,
        "torch_version": status.text("torch_version"),
        "td3lab_version": status.text("td3lab_version"),
        "td3lab_commit": status.text("td3lab_commit"),
    }


def collapses(curve: np.ndarray, depth: float) -> int:
    """How many times `curve` falls at least `depth` below its running peak: a collapse
    ends when the curve climbs back to the peak it fell from, and only then may another
    begin."""
    count, peak, down = 0, -math.inf, False
    for x in np.asarray(curve, dtype=float):
        if not math.isfinite(x):
            continue
        if x >= peak:
            peak, down = x, False
        elif not down and peak - x >= depth:
            count, down = count + 1, True
    return count


def write_summary(
    out: Path, metrics: list[GroupMetrics], root: Path | None, thresholds: dict[str, Any]
) -> list[Path]:
    """summary.csv and summary.json into `out`, each atomically; their paths."""
    rows = [
        run_row(gm, m, root, thresholds.get(gm.group.env_id)) for gm in metrics for m in gm.runs
    ]
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: "" if v is None else v for k, v in row.items()})
    csv_path, json_path = (out / name for name in SUMMARY_FILES)
    atomic_write_text(csv_path, buf.getvalue())
    document = {
        "generated": date.today().isoformat(),
        "runs": rows,
        "commands": sweep_commands(metrics),
        "machines": sorted({json.dumps(_machine(r), sort_keys=True) for r in rows}, key=str),
        "total_wall_time_s": total_wall_time(metrics),
        "torch_versions": _distinct(rows, "torch_version"),
        "td3lab_commits": _distinct(rows, "td3lab_commit"),
    }
    document["machines"] = [json.loads(m) for m in document["machines"]]
    atomic_write_text(json_path, json.dumps(document, indent=2, allow_nan=False) + "\n")
    return [csv_path, json_path]


def total_wall_time(metrics: list[GroupMetrics]) -> float | None:
    """The runs' wall time, a population's once (its members trained in one process)."""
    seen: set[tuple[str, ...]] = set()
    total = 0.0
    for gm in metrics:
        for m in gm.runs:
            population = m.run.status.population
            key = (str(m.run.path.parent), *population) if population else (str(m.run.path),)
            if key in seen or not math.isfinite(m.wall_time):
                continue
            seen.add(key)
            total += m.wall_time
    return total if seen else None


def sweep_commands(metrics: list[GroupMetrics]) -> list[str]:
    """The compare commands that trained these runs: those of each run's parent folder (the
    --out `compare` trains its runs into), each folder once."""
    folders = dict.fromkeys(m.run.path.resolve().parent for gm in metrics for m in gm.runs)
    return [line for folder in folders for line in commands(folder)]


def commands(root: Path) -> list[str]:
    """The `td3lab compare` commands that wrote into `root`, as its sweep log keeps them."""
    path = layout.sweep_logs(root) / layout.COMMANDS
    try:
        return [line for line in path.read_text(errors="replace").splitlines() if line.strip()]
    except OSError:
        return []


def _distinct(rows: list[dict[str, Any]], key: str) -> list[Any]:
    return sorted({r[key] for r in rows if r[key] is not None}, key=str)


def _machine(row: dict[str, Any]) -> dict[str, Any]:
    return {k: row[k] for k in ("device", "device_name", "device_kind", "cpu_cores")}


def _kinds(status: layout.Status) -> str | None:
    """Every device kind that trained the run, in the order first seen ("A + B" where it moved)."""
    kinds = status.get("device_kinds")
    if isinstance(kinds, list) and kinds and all(isinstance(k, str) for k in kinds):
        return " + ".join(kinds)
    return status.text("device_kind")


def _f(x: Any) -> float | None:
    x = float(x)
    return round(x, 6) if math.isfinite(x) else None


def label_root(paths: list[Path]) -> Path | None:
    """The deepest folder every PATH of the report lies in, which run folders are named
    relative to; None when that is only the filesystem's root (names stay absolute)."""
    root = Path(os.path.commonpath([Path(p).resolve() for p in paths]))
    return None if root == Path(root.anchor) else root


def folder_label(path: Path, root: Path | None) -> str:
    """A run folder as the user knows it: relative to `label_root`, or its own name when
    it is that folder (one run folder given)."""
    path = Path(path).resolve()
    if root is None:
        return str(path)
    if path == root:
        return path.name
    return str(path.relative_to(root)) if root in path.parents else str(path)

"""Assemble the report: read runs and compute the measures (`analysis`), write its sections
(`sections`, `figure_sections`), and write the files, whole or not at all."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from td3lab.errors import UsageError
from td3lab.report import keep, sections, table2
from td3lab.report.analysis import Analysis, analyse
from td3lab.report.document import Document
from td3lab.report.figure_sections import Images, figures_section
from td3lab.report.metrics import aggregates
from td3lab.report.runs import find_runs, load_run
from td3lab.report.summary import SUMMARY_FILES, label_root, write_summary
from td3lab.runfolder import layout
from td3lab.runfolder.files import atomic_folder, atomic_write_bytes, atomic_write_text
from td3lab.runfolder.paths import check_output_folder

__all__ = ["Analysis", "ReportResult", "analyse", "build_report"]

MARKDOWN, HTML = "report.md", "report.html"


@dataclass
class ReportResult:
    markdown: Path
    html: Path
    images: list[Path]
    n_runs: int
    n_groups: int
    unfinished: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    summary: list[Path] = field(default_factory=list)  # summary.csv and summary.json


def build_report(
    paths: list[Path],
    out: Path,
    window: int = 100,
    threshold: float | str | None = "auto",
    reps: int = 2000,
    keep_runs: Path | None = None,
) -> ReportResult:
    """Write report.md, report.html and the figures into `out` (see `analyse`), whole or
    not at all: into a temporary folder beside it, which then takes its place. With
    `keep_runs`, the runs' metric files are first copied there (`keep`), and the report is
    written from the copies."""
    out = Path(out)
    _check_out(out)
    notes: list[str] = []
    root = label_root(paths)
    if keep_runs is not None:
        paths, notes = _kept(paths, Path(keep_runs), out)
        root = Path(keep_runs).resolve()  # the copies are named as `report DIR` names them
    a = analyse(paths, window, threshold)
    a.warnings[:0] = notes
    unfinished = sections.unfinished(a, root)
    aggs = aggregates(a.metrics, reps)

    doc = Document("td3lab report")
    images = Images(a, reps)
    sections.intro(doc, a, window, reps, unfinished)
    sections.at_a_glance(doc, images, a, aggs)
    sections.runs_table(doc, a.metrics, root)
    table2.table2(doc, a.metrics, a.thresholds)
    sections.aggregate(doc, aggs, a.envs, reps)
    figures_section(doc, images, a, window)
    sections.definitions(doc, window)

    # Through a link to an earlier report, the folder it names is the one replaced.
    target = out.resolve()
    target.parent.mkdir(parents=True, exist_ok=True)
    with atomic_folder(target) as tmp:
        for name, data in images.png.items():
            atomic_write_bytes(tmp / name, data)
        summary = [out / p.name for p in write_summary(tmp, a.metrics, root, a.thresholds)]
        atomic_write_text(tmp / MARKDOWN, doc.markdown())
        atomic_write_text(tmp / HTML, doc.html(images.png))
    return ReportResult(
        out / MARKDOWN,
        out / HTML,
        [out / name for name in images.png],
        len(a.runs),
        len(a.metrics),
        unfinished,
        a.warnings,
        summary,
    )


def _kept(paths: list[Path], dest: Path, out: Path) -> tuple[list[Path], list[str]]:
    """The runs under `paths`, each read whole first (a damaged one stops everything), then
    copied into `dest`: the copies, for the report to read, and a line per copy kept as it
    was."""
    found = find_runs([Path(p) for p in paths])
    for run in found:
        load_run(run)
    read, copy, notes = keep.plan(found, list(paths), dest, out)
    keep.keep(copy)
    return [read[run] for run in found], notes


def _is_report_file(path: Path) -> bool:
    """A file an earlier report wrote (or a temporary one a killed report left)."""
    name = path.name
    ours = name in (MARKDOWN, HTML, *SUMMARY_FILES) or name.endswith(".png")
    stale = name.startswith(".") and name.endswith(".tmp")
    return (ours or stale) and path.is_file() and not path.is_symlink()


def _check_out(out: Path) -> None:
    """The report replaces its folder whole, so `out` must be a new folder or an earlier
    report's: never a run folder's own file, nor a folder holding anything else (a run
    folder, the runs themselves, the user's notes), which the replacement would delete."""
    check_output_folder(out)
    if layout.is_run_folder(out):
        raise UsageError(
            f"--out {out} is a run folder, and a report replaces its folder whole: name "
            "a new folder or an earlier report's"
        )
    if out.is_dir():
        foreign = sorted(p.name for p in out.iterdir() if not _is_report_file(p))
        if foreign:
            raise UsageError(
                f"--out {out} holds {foreign[0]}, which no report writes; a report replaces "
                "its folder whole: name a new folder or an earlier report's"
            )
        written = [p for p in out.iterdir() if not p.name.startswith(".")]
        if written and not (out / MARKDOWN).is_file():  # pictures, say, but not a report's
            raise UsageError(
                f"--out {out} holds {sorted(p.name for p in written)[0]} but no {MARKDOWN}: "
                "it is no earlier report's folder, and a report replaces its folder whole"
            )

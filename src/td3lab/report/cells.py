"""How the report writes a number: the cells of its tables and the numbers in its text."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TypeVar

from td3lab.report.document import Document
from td3lab.report.metrics import MIN_SEEDS_FOR_CI, GroupMetrics, Summary, paper_table2

T = TypeVar("T")
# A table as its columns: each one's header beside how a row's cell is written.
Columns = Sequence[tuple[str, Callable[[T], str]]]


def table(doc: Document, columns: Columns[T], items: Sequence[T]) -> None:
    doc.table([h for h, _ in columns], [[cell(x) for _, cell in columns] for x in items])


def num(x: float | None, digits: int = 1) -> str:
    if x is None or not math.isfinite(x):
        return "—"
    if abs(x) >= 10_000:
        return f"{x:,.0f}"
    return f"{x:.{digits}f}"


def sig(x: float | None) -> str:
    return "—" if x is None or not math.isfinite(x) else f"{x:.3g}"


def steps(n: int | None) -> str:
    return "?" if n is None else f"{n:,}"


def summary(s: Summary, n_seeds: int, fmt: Callable[[float], str] = num) -> str:
    """mean ± std over seeds, and the seed count when fewer seeds than the group has."""
    if s.n == 0:
        return "—"
    text = fmt(s.mean) if s.n == 1 or not math.isfinite(s.std) else f"{fmt(s.mean)} ± {fmt(s.std)}"
    return text if s.n == n_seeds else f"{text} (n={s.n})"


def ci(
    point_lo_hi: tuple[float, float, float],
    n: int,
    fmt: Callable[[float], str] = num,
    of: int | None = None,
) -> str:
    """Point [lo, hi]; with fewer than MIN_SEEDS_FOR_CI seeds the point alone, marked; and,
    as `summary` does, `(n=k)` when it rests on fewer than the group's `of` seeds."""
    point, lo, hi = point_lo_hi
    if not math.isfinite(point):
        return "—"
    if n < 2:
        return f"{fmt(point)} (1 seed, no CI)"
    text = f"{fmt(point)} [{fmt(lo)}, {fmt(hi)}]"
    if n < MIN_SEEDS_FOR_CI:
        text = f"{fmt(point)} ({n} seeds, too few for a CI)"
    return text if of is None or n == of else f"{text} (n={n})"


def paper(gm: GroupMetrics, i: int) -> str:
    """Column i of the paper's Table 2 row for this group (`paper_table2`), or —."""
    row = paper_table2(gm.group)
    if row is None:
        return "—"
    return num(row[i], 0) if isinstance(row[i], float) else row[i]


def seeds(gm: GroupMetrics) -> str:
    text = str(gm.n_seeds)
    return text if gm.n_finished == gm.n_seeds else f"{text} ({gm.n_finished} finished)"


def truncated(gm: GroupMetrics) -> str:
    """The mean share of time-limit endings, and how many seeds stand, where any does."""
    cell = summary(gm.truncated_late, gm.n_seeds, fmt=lambda x: num(x, 2))
    return cell + (f" ({gm.n_standing}/{gm.n_seeds} stand)" if gm.n_standing else "")

"""The report's "Table 2 in numbers": the paper's Table 2 (reward and stability, training
time) measured over seeds, with sample efficiency, walking milestones and overestimation."""

from __future__ import annotations

from td3lab.report import analysis
from td3lab.report.cells import Columns, num, paper, seeds, sig, summary, table
from td3lab.report.document import Document
from td3lab.report.metrics import (
    EVAL_LAST,
    FALLS_RETURN,
    LAST_FRACTION,
    STANDS_TRUNCATED,
    TIME_LIMIT_FAILS,
    TRAIN_LAST,
    WALKS_RETURN,
    GroupMetrics,
    median_first,
)
from td3lab.report.stats import clopper_pearson
from td3lab.text import duration


def table2(doc: Document, metrics: list[GroupMetrics], thresholds: dict) -> None:
    doc.heading(1, "Table 2 in numbers")
    doc.para(
        "Every number is the mean ± sample std over the group's seeds; `(n=k)` marks a number "
        "that rests on fewer seeds than the group has. The paper's own values (BipedalWalker-v3, "
        "one run each) stand beside ours; `td3` is not in the paper."
    )
    doc.heading(2, "Average reward and stability")
    table(doc, _REWARD_AND_STABILITY, metrics)
    doc.heading(2, "Training time")
    _training_time(doc, metrics)
    doc.heading(2, "Sample efficiency, learning rate, inflection points")
    _sample_efficiency(doc, metrics, thresholds)
    doc.para(
        "Steps and time to threshold average the seeds that reached it (the count is beside). "
        "Inflection points are found on the seeds' mean smoothed curve, the bold line of the "
        "training figures, whose trailing average lags the raw returns by (window − 1)/2 "
        "episodes."
    )
    doc.heading(2, "Walking, by evaluation")
    _walking(doc, metrics, thresholds)
    doc.heading(2, "Overestimation")
    table(doc, _OVERESTIMATION, metrics)


_REWARD_AND_STABILITY: Columns[GroupMetrics] = [
    ("group", lambda gm: gm.group.label),
    ("seeds", seeds),
    (f"eval return, last {EVAL_LAST}", lambda gm: summary(gm.eval_last, gm.n_seeds)),
    (f"train return, last {TRAIN_LAST}", lambda gm: summary(gm.train_last, gm.n_seeds)),
    (f"eval std, last {LAST_FRACTION:.0%}", lambda gm: summary(gm.eval_std_late, gm.n_seeds)),
    ("largest drop (smoothed)", lambda gm: summary(gm.max_drop, gm.n_seeds)),
    ("stability", lambda gm: gm.stability + (" (stands)" if gm.stands else "")),
    ("paper: reward", lambda gm: paper(gm, 0)),
    ("paper: stability", lambda gm: paper(gm, 1)),
]

_OVERESTIMATION: Columns[GroupMetrics] = [
    ("group", lambda gm: gm.group.label),
    ("critics", lambda gm: str(gm.group.n_critics)),
    ("mean Q₁(s₀) − discounted return", lambda gm: summary(gm.overestimation, gm.n_seeds)),
    (
        "mean min_i Q_i(s₀) − discounted return",
        lambda gm: summary(gm.overestimation_min, gm.n_seeds),
    ),
    (
        "mean critic disagreement",
        lambda gm: (
            summary(gm.critic_disagreement, gm.n_seeds, sig) if gm.group.n_critics > 1 else "—"
        ),
    ),
]


def _training_time(doc: Document, metrics: list[GroupMetrics]) -> None:
    fastest = analysis.fastest_steps_per_s(metrics)

    def relative(gm: GroupMetrics) -> str:
        return num(fastest / gm.steps_per_s.mean, 2) if gm.steps_per_s.mean > 0 else "—"

    table(
        doc,
        [
            ("group", lambda gm: gm.group.label),
            ("seeds", seeds),
            ("wall clock", lambda gm: summary(gm.wall_time, gm.n_seeds, duration)),
            ("env steps/s", lambda gm: summary(gm.steps_per_s, gm.n_seeds)),
            ("updates/s", lambda gm: summary(gm.updates_per_s, gm.n_seeds)),
            ("device", lambda gm: gm.devices),
            ("time per step, × fastest", relative),
            ("paper: time", lambda gm: paper(gm, 2)),
        ],
        metrics,
    )


def _sample_efficiency(doc: Document, metrics: list[GroupMetrics], thresholds: dict) -> None:
    def reached(gm: GroupMetrics) -> str:
        has = thresholds[gm.group.env_id] is not None
        return f"{gm.reach_step.n}/{gm.n_seeds}" if has else "no threshold"

    table(
        doc,
        [
            ("group", lambda gm: gm.group.label),
            ("seeds reaching threshold", reached),
            (
                "steps to threshold",
                lambda gm: summary(gm.reach_step, gm.reach_step.n, lambda x: f"{x:,.0f}"),
            ),
            ("time to threshold", lambda gm: summary(gm.reach_time, gm.reach_time.n, duration)),
            (
                "learning rate (return/episode)",
                lambda gm: summary(gm.learning_rate, gm.n_seeds, sig),
            ),
            ("improvement phase (episodes)", _rise),
            ("inflection points: episode (slope before → after)", _bends),
        ],
        metrics,
    )


def _walking(doc: Document, metrics: list[GroupMetrics], thresholds: dict) -> None:
    scored = [gm for gm in metrics if (thresholds[gm.group.env_id] or 0) > 0]
    if not scored:
        doc.para("No environment here has a positive solved threshold to walk towards.")
        return
    levels = dict.fromkeys(thresholds[gm.group.env_id] for gm in scored)
    walk = " / ".join(f"{WALKS_RETURN * t:g}" for t in levels)
    fall = " / ".join(f"{FALLS_RETURN * t:g}" for t in levels)

    def count(first: list[int | None]) -> str:
        k, n = sum(s is not None for s in first), len(first)
        lo, hi = clopper_pearson(k, n)
        return f"{k}/{n} [{lo:.0%}, {hi:.0%}]"

    def median(gm: GroupMetrics, first: list[int | None]) -> str:
        m = median_first(first)
        if m is not None:
            return f"{m:,.0f}"
        return "not by the median seed" + (" yet" if gm.n_finished < gm.n_seeds else "")

    def falls(gm: GroupMetrics) -> str:
        return ", ".join("—" if m.milestones.falls is None else str(m.milestones.falls)
                         for m in gm.runs)  # fmt: skip

    table(
        doc,
        [
            ("group", lambda gm: gm.group.label),
            ("seeds", seeds),
            ("seeds walking", lambda gm: count(gm.walk_steps)),
            ("first walking evaluation, median step", lambda gm: median(gm, gm.walk_steps)),
            ("seeds with an evaluation ≥ threshold", lambda gm: count(gm.eval_reach_steps)),
            (
                "first evaluation ≥ threshold, median step",
                lambda gm: median(gm, gm.eval_reach_steps),
            ),
            (f"evaluations < {fall} after it, per seed", falls),
        ],
        scored,
    )
    doc.para(
        f"A run walks at its first evaluation with a mean return of at least {walk} "
        f"({WALKS_RETURN:.3g} of the threshold) and, where a successful episode ends before "
        f"the time limit ({', '.join(sorted(TIME_LIMIT_FAILS))}), under "
        f"{STANDS_TRUNCATED:.0%} of its episodes cut by it. Beside each count of seeds, "
        "the exact 95% (Clopper-Pearson) interval of the share of runs that would: with "
        "few seeds it is wide, and it is what the count can say. A median counts a seed that "
        "never got there as later than any (with an even number of seeds it lies midway "
        "between the two middle seeds' steps). After a run's first evaluation at the "
        f"threshold, the last column counts its evaluations below {fall} "
        f"({FALLS_RETURN:.3g} of the threshold); — where it never reached the threshold."
    )


def _rise(gm: GroupMetrics) -> str:
    if not gm.rise_start.n:
        return "—"
    return f"{num(gm.rise_start.mean, 0)} → {num(gm.rise_end.mean, 0)}"


def _bends(gm: GroupMetrics) -> str:
    return (
        ", ".join(
            f"{p.index} ({sig(p.slope_before)} → {sig(p.slope_after)}/ep)" for p in gm.inflections
        )
        or "—"
    )

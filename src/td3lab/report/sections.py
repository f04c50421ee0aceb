"""The report's text sections, in the order it reads: the introduction, At a glance, Runs,
(Table 2 in numbers, which is `table2`'s), the aggregate statistics and the definitions.
Each presents what `analysis` and `metrics` computed; the figures are `figure_sections`'."""

from __future__ import annotations

from pathlib import Path

from td3lab.report import analysis
from td3lab.report.analysis import Analysis, Glance
from td3lab.report.cells import ci, num, paper, seeds, steps, summary, table, truncated
from td3lab.report.document import Document
from td3lab.report.figure_sections import Images, steps_comparison
from td3lab.report.metrics import (
    EVAL_LAST,
    LAST_FRACTION,
    STABILITY_LOWEST,
    STABILITY_WORDS,
    STANDS_RETURN,
    STANDS_TRUNCATED,
    TIME_LIMIT_FAILS,
    TRAIN_LAST,
    Aggregate,
    GroupMetrics,
)
from td3lab.report.summary import folder_label
from td3lab.text import duration


def unfinished(a: Analysis, root: Path | None) -> list[str]:
    """A line per run that has not finished: its folder, its state and how far it got."""
    return [
        f"{folder_label(m.run.path, root)}: {m.run.state_text}, "
        f"{m.run.steps_done:,}/{steps(m.run.total_steps)} steps"
        for gm in a.metrics
        for m in gm.runs
        if not m.run.finished
    ]


def intro(doc: Document, a: Analysis, window: int, reps: int, unfinished: list[str]) -> None:
    done = sum(r.finished for r in a.runs)
    solved = {
        e: "no threshold" if t is None else f"solved at {num(t)}" for e, t in a.thresholds.items()
    }
    env_text = "; ".join(f"`{e}` ({solved[e]})" for e in a.envs)
    doc.para(
        f"{len(a.runs)} run folder(s) in {len(a.metrics)} group(s), {done} finished. "
        f"Environment(s): {env_text}. Moving-average window: {window} episodes. "
        f"Confidence intervals: percentile bootstrap over seeds, {reps} replicates, 95%."
    )
    if unfinished:
        doc.para(
            f"**{len(unfinished)} run(s) unfinished**: their numbers are as of the steps they "
            "have reached."
        )
        doc.bullets(unfinished)
    if a.warnings:
        doc.para("**Warnings**")
        doc.bullets(a.warnings)


# ---------------------------------------------------------------------------- At a glance


def at_a_glance(doc: Document, images: Images, a: Analysis, aggs: list[Aggregate]) -> None:
    """What a reader comes for first: each group's final score with its interval, ranked,
    beside the paper's value, and the evaluation curves."""
    doc.heading(1, "At a glance")
    for g in analysis.glances(a, aggs):
        if len(a.envs) > 1:
            doc.heading(2, g.env)
        _glance_table(doc, g)
        doc.para(_ranking_text(g))
        if g.standing and g.threshold is not None:
            doc.para(_standing_text(g))
        steps_comparison(doc, images, g)


def _glance_table(doc: Document, g: Glance) -> None:
    t = g.threshold
    header = [
        "group",
        "seeds",
        "steps",
        f"eval return, last {EVAL_LAST}: mean [95% CI]",
        f"train return, last {TRAIN_LAST}",
    ]
    # Reaching is of the training mean (as gymnasium defines solved), not of one
    # evaluation: a run whose evaluations touch the threshold may not count.
    header += [] if t is None else [f"seeds reaching {t:g} ({TRAIN_LAST}-episode train mean)"]
    header += [f"episodes ended by the time limit, last {LAST_FRACTION:.0%}"]
    header += ["paper's Table 2 reward"] if g.paper else []
    rows = []
    for gm, ag in g.ranked:
        reached = analysis.steps_reached(gm)
        row = [
            gm.group.label,
            seeds(gm),
            f"{reached[0]:,}" if len(reached) == 1 else f"{reached[0]:,}-{reached[-1]:,}",
            ci(ag.mean, ag.scores.size, of=gm.n_seeds),
            summary(gm.train_last, gm.n_seeds),
        ]
        row += [] if t is None else [f"{analysis.seeds_reaching(gm)}/{gm.n_seeds}"]
        row.append(truncated(gm))
        if g.paper:
            row.append(paper(gm, 0))
        rows.append(row)
    doc.table(header, rows)


def _ranking_text(g: Glance) -> str:
    scored = g.scored
    text = "No group has an evaluation yet."
    if scored:
        text = (
            f"Rows are ranked by the mean over seeds of each run's last {EVAL_LAST} "
            "evaluations (deterministic policy): "
            + " > ".join(f"{gm.group.label} {num(ag.mean[0])}" for gm, ag in scored)
            + _kept_text(g)
            + ". Groups whose intervals overlap are not told apart by these seeds"
            + (
                "; the probability of improvement below says how often one group's runs "
                "beat another's."
                if len(scored) >= 2
                else "."
            )
        )
    if g.paper:
        text += (
            " The paper's values are one run each, at the end of its own training "
            "(1,000,000 steps in its Table 1)"
            + ("; `td3` is not in the paper." if g.has_td3 else ".")
        )
    return text


def _kept_text(g: Glance) -> str:
    """Which groups evaluate TD7's kept policy rather than the current actor."""
    kept = [
        gm.group.label
        for gm, _ in g.scored
        if any(r.config.get("policy_checkpoints") for r in gm.group.runs)
    ]
    if not kept:
        return ""
    return f" (the kept policy of TD7's policy checkpoints for {', '.join(kept)})"


def _standing_text(g: Glance) -> str:
    return (
        "Standing, not walking: "
        + "; ".join(
            f"{gm.group.label} in {gm.n_standing} of {gm.n_seeds} seeds" for gm in g.standing
        )
        + f". In those runs most evaluation episodes of the last {LAST_FRACTION:.0%} "
        f"of training ended by the time limit, with a mean return below "
        f"{STANDS_RETURN * g.threshold:g}: the policy keeps its balance and goes nowhere, so a "
        "steady return there is no sign of a good policy."
    )


# ---------------------------------------------------------------------------- Runs


def runs_table(doc: Document, metrics: list[GroupMetrics], root: Path | None) -> None:
    doc.heading(1, "Runs")
    table(
        doc,
        [
            ("group", lambda p: p[0].group.label),
            ("seed", lambda p: str(p[1].run.seed)),
            ("folder", lambda p: f"`{folder_label(p[1].run.path, root)}`"),
            ("status", lambda p: p[1].run.state),
            ("steps", lambda p: f"{p[1].run.steps_done:,} / {steps(p[1].run.total_steps)}"),
            ("episodes", lambda p: str(p[1].run.episodes["return"].size)),
            ("evaluations", lambda p: str(p[1].run.evals["step"].size)),
            ("wall clock", lambda p: duration(p[1].wall_time)),
            (f"eval return (last {EVAL_LAST})", lambda p: num(p[1].eval_last)),
            (f"train return (last {TRAIN_LAST})", lambda p: num(p[1].train_last)),
        ],
        [(gm, m) for gm in metrics for m in gm.runs],
    )


# ---------------------------------------------------------------------------- aggregates


def aggregate(doc: Document, aggs: list[Aggregate], envs: list[str], reps: int) -> None:
    doc.heading(1, "Aggregate statistics over seeds")
    doc.para(
        f"In the manner of rliable: a run's score is the mean return of its last {EVAL_LAST} "
        "evaluations; interquartile mean (IQM), median and mean over a group's runs, each with a "
        "95% stratified percentile bootstrap CI (one task per group, so each replicate resamples "
        "the group's seeds with replacement). With fewer than 4 seeds the IQM cuts nothing and "
        "equals the mean. Few seeds give wide intervals: read them, not only the point."
    )
    table(
        doc,
        [
            ("group", lambda ag: ag.group.label),
            ("env", lambda ag: ag.group.env_id),
            ("seeds scored", lambda ag: str(ag.scores.size)),
            ("IQM [95% CI]", lambda ag: ci(ag.iqm, ag.scores.size)),
            ("median [95% CI]", lambda ag: ci(ag.median, ag.scores.size)),
            ("mean [95% CI]", lambda ag: ci(ag.mean, ag.scores.size)),
        ],
        aggs,
    )
    for env in envs:
        scored = [ag for ag in aggs if ag.group.env_id == env and ag.scores.size]
        if len(scored) >= 2:
            _improvement(doc, env, scored, reps)


def _improvement(doc: Document, env: str, scored: list[Aggregate], reps: int) -> None:
    doc.heading(2, f"Probability of improvement ({env})")
    doc.para(
        "P(row > column): the probability that a random run of the row's group scores higher "
        "than a random run of the column's group (ties count half), with a 95% bootstrap CI "
        "resampling both groups' seeds. Seeds: "
        + ", ".join(f"{ag.group.label} {ag.scores.size}" for ag in scored)
        + "."
    )

    def cell(x: Aggregate, y: Aggregate) -> str:
        p = analysis.improvement(x, y, reps)
        return "—" if p is None else ci(*p, lambda v: f"{v:.2f}")

    doc.table(
        ["P(row > column)", *(ag.group.label for ag in scored)],
        [[x.group.label, *(cell(x, y) for y in scored)] for x in scored],
    )


# ---------------------------------------------------------------------------- definitions


def definitions(doc: Document, window: int) -> None:
    words = "; ".join(
        f"{w}: std < {s:.0%} and drop < {d:.0%} of the scale" for w, s, d in STABILITY_WORDS
    )
    late = f"{1 - LAST_FRACTION:.0%}"
    doc.heading(1, "Definitions")
    doc.bullets(
        [
            f"**Smoothed curve**: trailing moving average of training returns over {window} "
            "episodes (the first episodes average what exists so far).",
            f"**Eval return**: mean of `return_mean` over the last {EVAL_LAST} evaluations. "
            f"**Train return**: mean return of the last {TRAIN_LAST} training episodes.",
            f"**Eval std**: population std of `return_mean` over the evaluations after {late} "
            "of the steps reached. **Largest drop**: the largest fall of the smoothed curve "
            "from any point to any later point.",
            "**Stability word** from the group means, relative to the scale (the solved "
            "threshold if positive, else the 5–95 percentile spread of all training returns): "
            f"{words}; otherwise {STABILITY_LOWEST}.",
            "**Ended by the time limit**: mean `truncated_fraction` (the share of an "
            "evaluation's episodes that the time limit cut, rather than a terminal state) over "
            f"the evaluations after {late} of the steps. A run **stands** when that share is "
            f"over {STANDS_TRUNCATED:.0%} and those evaluations' mean return is below "
            f"{STANDS_RETURN:.0%} of the threshold, asked only where a successful episode "
            f"ends before the time limit ({', '.join(sorted(TIME_LIMIT_FAILS))}); a group's "
            'stability word says "(stands)" when most of its seeds stand.',
            "**Steps / time to threshold**: `step` and `wall_time` of the first episode at "
            f"which the mean of the last {TRAIN_LAST} training returns (a full window) is ≥ the "
            "threshold.",
            "**Learning rate**: least-squares slope, in return per episode, of the smoothed "
            "curve between its 10% and 90% rise points, the rise going from the lowest point "
            "before the peak to the peak.",
            "**Inflection points**: up to 3 episodes where the least-squares slope of the "
            "smoothed curve over the next h episodes minus that over the previous h changes "
            "most (h = max(window, 5), at most a quarter of the curve), at least h apart and at "
            "least 25% of the largest change.",
            "**Overestimation**: mean over evaluations of `q_estimate − discounted_return` "
            "(and of `q_min_estimate − discounted_return`).",
            "See docs/report.md for the full definitions.",
        ]
    )

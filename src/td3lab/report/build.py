"""Assemble the report: read runs, compute the measures, draw the figures, write the files."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

from td3lab.config import MIN_EVALUATIONS, PRESETS
from td3lab.errors import UsageError
from td3lab.report import figures
from td3lab.report.document import Document
from td3lab.report.metrics import (
    EVAL_LAST,
    LAST_FRACTION,
    MIN_SEEDS_FOR_CI,
    PAPER_FIGURE,
    STABILITY_LOWEST,
    STABILITY_WORDS,
    STANDS_RETURN,
    STANDS_TRUNCATED,
    TRAIN_LAST,
    Aggregate,
    GroupMetrics,
    Summary,
    aggregates,
    env_threshold,
    group_metrics,
    paper_table2,
    reward_scale,
)
from td3lab.report.runs import Run, find_runs, group_runs, load_run
from td3lab.report.stats import probability_of_improvement_ci
from td3lab.report.summary import SUMMARY_FILES, folder_label, label_root, write_summary
from td3lab.runfolder.files import atomic_folder, atomic_write_bytes, atomic_write_text
from td3lab.runfolder.paths import check_output_folder
from td3lab.text import duration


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


# ---------------------------------------------------------------------------- formatting


def _num(x: float | None, digits: int = 1) -> str:
    if x is None or not math.isfinite(x):
        return "—"
    if abs(x) >= 10_000:
        return f"{x:,.0f}"
    return f"{x:.{digits}f}"


def _sig(x: float | None) -> str:
    return "—" if x is None or not math.isfinite(x) else f"{x:.3g}"


def _summary(s: Summary, n_seeds: int, fmt=_num) -> str:
    """mean ± std over seeds, and the seed count when fewer seeds than the group has."""
    if s.n == 0:
        return "—"
    text = fmt(s.mean) if s.n == 1 or not math.isfinite(s.std) else f"{fmt(s.mean)} ± {fmt(s.std)}"
    return text if s.n == n_seeds else f"{text} (n={s.n})"


def _ci(point_lo_hi: tuple[float, float, float], n: int, fmt=_num, of: int | None = None) -> str:
    """Point [lo, hi]; with fewer than MIN_SEEDS_FOR_CI seeds the point alone, marked; and,
    as `_summary` does, `(n=k)` when it rests on fewer than the group's `of` seeds."""
    point, lo, hi = point_lo_hi
    if not math.isfinite(point):
        return "—"
    if n < 2:
        return f"{fmt(point)} (1 seed, no CI)"
    text = f"{fmt(point)} [{fmt(lo)}, {fmt(hi)}]"
    if n < MIN_SEEDS_FOR_CI:
        text = f"{fmt(point)} ({n} seeds, too few for a CI)"
    return text if of is None or n == of else f"{text} (n={n})"


def _paper_cell(gm: GroupMetrics, i: int) -> str:
    """Column i of the paper's Table 2 row for this group (`paper_table2`), or —."""
    row = paper_table2(gm.group)
    if row is None:
        return "—"
    return _num(row[i], 0) if isinstance(row[i], float) else row[i]


def _seeds(gm: GroupMetrics) -> str:
    text = str(gm.n_seeds)
    return text if gm.n_finished == gm.n_seeds else f"{text} ({gm.n_finished} finished)"


# ---------------------------------------------------------------------------- report


@dataclass
class Analysis:
    """Everything the report shows, before it is drawn: runs, groups and their measures."""

    runs: list[Run]
    metrics: list[GroupMetrics]
    envs: list[str]
    thresholds: dict[str, float | None]
    warnings: list[str]


def analyse(
    paths: list[Path], window: int = 100, threshold: float | str | None = "auto"
) -> Analysis:
    """Read the run folders at or under `paths`, group them and compute every measure.

    `threshold`: "auto" takes each environment's reward_threshold from gymnasium's registry,
    None draws and measures no threshold, a number overrides it for every environment.
    """
    runs = [load_run(p) for p in find_runs([Path(p) for p in paths])]
    groups = group_runs(runs, list(PRESETS))
    warnings = [w for r in runs for w in r.warnings]
    for g in groups:
        seeds = g.seeds
        dupes = sorted({s for s in seeds if seeds.count(s) > 1})
        if dupes:
            warnings.append(
                f"{g.label}: seed(s) {', '.join(map(str, dupes))} appear in more than one run "
                "folder; each folder counts as a seed"
            )
        if len(g.runs) < MIN_SEEDS_FOR_CI:
            warnings.append(
                f"{g.label}: {len(g.runs)} seed(s); confidence intervals and probabilities of "
                f"improvement need at least {MIN_SEEDS_FOR_CI}, so they are shown as points "
                "only: read its numbers as indicative"
            )
        fewest = min(r.evals["step"].size for r in g.runs)
        if fewest < MIN_EVALUATIONS:
            warnings.append(
                f"{g.label}: a run has {fewest} evaluation(s); its evaluation curves are "
                "points, and the late-phase std and stability word are not measured "
                "(eval_every against total_steps)"
            )
    envs = list(dict.fromkeys(g.env_id for g in groups))
    thresholds = {e: env_threshold(e) if threshold == "auto" else threshold for e in envs}
    metrics: list[GroupMetrics] = []
    for env in envs:
        env_groups = [g for g in groups if g.env_id == env]
        scale = reward_scale(env_groups, thresholds[env])
        metrics += [group_metrics(g, window, thresholds[env], scale) for g in env_groups]
    return Analysis(runs, metrics, envs, thresholds, warnings)


def build_report(
    paths: list[Path],
    out: Path,
    window: int = 100,
    threshold: float | str | None = "auto",
    reps: int = 2000,
) -> ReportResult:
    """Write report.md, report.html and the figures into `out` (see `analyse`), whole or
    not at all: into a temporary folder beside it, which then takes its place."""
    out = Path(out)
    _check_out(out)
    a = analyse(paths, window, threshold)

    doc = Document("td3lab report")
    images: dict[str, bytes] = {}
    root = label_root(paths)
    unfinished = [
        f"{folder_label(m.run.path, root)}: {m.run.state_text}, "
        f"{m.run.steps_done:,}/{_steps(m.run.total_steps)} steps"
        for gm in a.metrics
        for m in gm.runs
        if not m.run.finished
    ]
    aggs = aggregates(a.metrics, reps)
    used: set[str] = set()
    colors = figures.group_colors(a.metrics)
    _intro(doc, a, window, reps, unfinished)
    _at_a_glance(doc, images, used, a, aggs, reps, colors)
    _runs_table(doc, a.metrics, root)
    _table2(doc, a.metrics, a.thresholds)
    _aggregate(doc, aggs, a.envs, reps)
    _figures(doc, images, used, a.metrics, a.envs, a.thresholds, window, reps, colors)
    _definitions(doc, window)

    # Through a link to an earlier report, the folder it names is the one replaced.
    target = out.resolve()
    target.parent.mkdir(parents=True, exist_ok=True)
    with atomic_folder(target) as tmp:
        for name, data in images.items():
            atomic_write_bytes(tmp / name, data)
        summary = [out / p.name for p in write_summary(tmp, a.metrics, root, a.thresholds)]
        atomic_write_text(tmp / MARKDOWN, doc.markdown())
        atomic_write_text(tmp / HTML, doc.html(images))
    return ReportResult(
        out / MARKDOWN,
        out / HTML,
        [out / name for name in images],
        len(a.runs),
        len(a.metrics),
        unfinished,
        a.warnings,
        summary,
    )


MARKDOWN, HTML = "report.md", "report.html"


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
    if out.is_dir():
        foreign = sorted(p.name for p in out.iterdir() if not _is_report_file(p))
        if foreign:
            raise UsageError(
                f"--out {out} holds {foreign[0]}, which no report writes; a report replaces "
                "its folder whole: name a new folder or an earlier report's"
            )


def _steps(n: int | None) -> str:
    return "?" if n is None else f"{n:,}"


def _intro(doc: Document, a: Analysis, window: int, reps: int, unfinished: list[str]) -> None:
    done = sum(r.finished for r in a.runs)
    solved = {
        e: "no threshold" if t is None else f"solved at {_num(t)}" for e, t in a.thresholds.items()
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


def _env_suffix(env: str, envs: list[str]) -> str:
    return "" if len(envs) == 1 else "_" + "".join(c if c.isalnum() else "_" for c in env)


def _at_a_glance(
    doc: Document,
    images: dict,
    used: set[str],
    a: Analysis,
    aggs: list[Aggregate],
    reps: int,
    colors: dict,
) -> None:
    """What a reader comes for first: each group's final score with its interval, ranked,
    beside the paper's value, and the evaluation curves."""
    doc.heading(1, "At a glance")
    for env in a.envs:
        pairs = [(gm, ag) for gm, ag in zip(a.metrics, aggs, strict=True) if gm.group.env_id == env]
        ranked = sorted(pairs, key=lambda p: -p[1].mean[0] if p[1].scores.size else math.inf)
        t = a.thresholds[env]
        paper = any(paper_table2(gm.group) is not None for gm, _ in pairs)
        if len(a.envs) > 1:
            doc.heading(2, env)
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
        header += ["paper's Table 2 reward"] if paper else []
        rows = []
        for gm, ag in ranked:
            steps = sorted({m.run.steps_done for m in gm.runs})
            reached = sum(m.reach_step is not None for m in gm.runs)
            row = [
                gm.group.label,
                _seeds(gm),
                f"{steps[0]:,}" if len(steps) == 1 else f"{steps[0]:,}-{steps[-1]:,}",
                _ci(ag.mean, ag.scores.size, of=gm.n_seeds),
                _summary(gm.train_last, gm.n_seeds),
            ]
            row += [] if t is None else [f"{reached}/{gm.n_seeds}"]
            row.append(_truncated_cell(gm))
            if paper:
                row.append(_paper_cell(gm, 0))
            rows.append(row)
        doc.table(header, rows)
        scored = [(gm, ag) for gm, ag in ranked if ag.scores.size]
        text = "No group has an evaluation yet."
        if scored:
            text = (
                f"Rows are ranked by the mean over seeds of each run's last {EVAL_LAST} "
                "evaluations (deterministic policy): "
                + " > ".join(f"{gm.group.label} {_num(ag.mean[0])}" for gm, ag in scored)
                + ". Groups whose intervals overlap are not told apart by these seeds"
                + (
                    "; the probability of improvement below says how often one group's runs "
                    "beat another's."
                    if len(scored) >= 2
                    else "."
                )
            )
        if paper:
            text += (
                " The paper's values are one run each, at the end of its own training "
                "(1,000,000 steps in its Table 1)"
                + (
                    "; `td3` is not in the paper."
                    if any(gm.group.algo == "td3" for gm, _ in pairs)
                    else "."
                )
            )
        doc.para(text)
        standing = [gm for gm, _ in pairs if gm.n_standing]
        if standing and t is not None:
            doc.para(
                "Standing, not walking: "
                + "; ".join(
                    f"{gm.group.label} in {gm.n_standing} of {gm.n_seeds} seeds" for gm in standing
                )
                + f". In those runs most evaluation episodes of the last {LAST_FRACTION:.0%} "
                f"of training ended by the time limit, with a mean return below "
                f"{STANDS_RETURN * t:g}: the policy keeps its balance and goes nowhere, so a "
                "steady return there is no sign of a good policy."
            )
        name = _unique(f"compare_steps{_env_suffix(env, a.envs)}.png", used)
        env_metrics = [gm for gm, _ in pairs]
        images[name], marked = figures.comparison_figure(env_metrics, t, reps, "steps", colors)
        doc.image(
            name,
            "Evaluation return against environment steps",
            "Mean evaluation return against environment steps, with a 95% bootstrap band over "
            "seeds (over the steps every seed of a group has reached)"
            + (
                "; the markers on the right edge are the paper's Table 2 values." if marked else "."
            ),
        )


def _truncated_cell(gm: GroupMetrics) -> str:
    """The mean share of time-limit endings, and how many seeds stand, where any does."""
    cell = _summary(gm.truncated_late, gm.n_seeds, fmt=lambda x: _num(x, 2))
    return cell + (f" ({gm.n_standing}/{gm.n_seeds} stand)" if gm.n_standing else "")


def _runs_table(doc: Document, metrics: list[GroupMetrics], root: Path | None) -> None:
    doc.heading(1, "Runs")
    rows = []
    for gm in metrics:
        for m in gm.runs:
            r = m.run
            rows.append(
                [
                    gm.group.label,
                    str(r.seed),
                    f"`{folder_label(r.path, root)}`",
                    r.state,
                    f"{r.steps_done:,} / {_steps(r.total_steps)}",
                    str(r.episodes["return"].size),
                    str(r.evals["step"].size),
                    duration(m.wall_time),
                    _num(m.eval_last),
                    _num(m.train_last),
                ]
            )
    doc.table(
        [
            "group",
            "seed",
            "folder",
            "status",
            "steps",
            "episodes",
            "evaluations",
            "wall clock",
            f"eval return (last {EVAL_LAST})",
            f"train return (last {TRAIN_LAST})",
        ],
        rows,
    )


def _table2(doc: Document, metrics: list[GroupMetrics], thresholds: dict) -> None:
    doc.heading(1, "Table 2 in numbers")
    doc.para(
        "Every number is the mean ± sample std over the group's seeds; `(n=k)` marks a number "
        "that rests on fewer seeds than the group has. The paper's own values (BipedalWalker-v3, "
        "one run each) stand beside ours; `td3` is not in the paper."
    )

    doc.heading(2, "Average reward and stability")
    doc.table(
        [
            "group",
            "seeds",
            f"eval return, last {EVAL_LAST}",
            f"train return, last {TRAIN_LAST}",
            f"eval std, last {LAST_FRACTION:.0%}",
            "largest drop (smoothed)",
            "stability",
            "paper: reward",
            "paper: stability",
        ],
        [
            [
                gm.group.label,
                _seeds(gm),
                _summary(gm.eval_last, gm.n_seeds),
                _summary(gm.train_last, gm.n_seeds),
                _summary(gm.eval_std_late, gm.n_seeds),
                _summary(gm.max_drop, gm.n_seeds),
                gm.stability + (" (stands)" if gm.stands else ""),
                _paper_cell(gm, 0),
                _paper_cell(gm, 1),
            ]
            for gm in metrics
        ],
    )

    doc.heading(2, "Training time")
    # Relative time per step, not per run: fair to unfinished runs and other --total-steps.
    fastest = max(
        (gm.steps_per_s.mean for gm in metrics if math.isfinite(gm.steps_per_s.mean)),
        default=float("nan"),
    )
    doc.table(
        [
            "group",
            "seeds",
            "wall clock",
            "env steps/s",
            "updates/s",
            "device",
            "time per step, × fastest",
            "paper: time",
        ],
        [
            [
                gm.group.label,
                _seeds(gm),
                _summary(gm.wall_time, gm.n_seeds, duration),
                _summary(gm.steps_per_s, gm.n_seeds),
                _summary(gm.updates_per_s, gm.n_seeds),
                gm.devices,
                _num(fastest / gm.steps_per_s.mean, 2) if gm.steps_per_s.mean > 0 else "—",
                _paper_cell(gm, 2),
            ]
            for gm in metrics
        ],
    )

    doc.heading(2, "Sample efficiency, learning rate, inflection points")
    rows = []
    for gm in metrics:
        t = thresholds[gm.group.env_id]
        reached = f"{gm.reach_step.n}/{gm.n_seeds}" if t is not None else "no threshold"
        rise = (
            f"{_num(gm.rise_start.mean, 0)} → {_num(gm.rise_end.mean, 0)}"
            if gm.rise_start.n
            else "—"
        )
        bends = (
            ", ".join(
                f"{p.index} ({_sig(p.slope_before)} → {_sig(p.slope_after)}/ep)"
                for p in gm.inflections
            )
            or "—"
        )
        rows.append(
            [
                gm.group.label,
                reached,
                _summary(gm.reach_step, gm.reach_step.n, lambda x: f"{x:,.0f}"),
                _summary(gm.reach_time, gm.reach_time.n, duration),
                _summary(gm.learning_rate, gm.n_seeds, _sig),
                rise,
                bends,
            ]
        )
    doc.table(
        [
            "group",
            "seeds reaching threshold",
            "steps to threshold",
            "time to threshold",
            "learning rate (return/episode)",
            "improvement phase (episodes)",
            "inflection points: episode (slope before → after)",
        ],
        rows,
    )
    doc.para(
        "Steps and time to threshold average the seeds that reached it (the count is beside). "
        "Inflection points are found on the seeds' mean smoothed curve, the bold line of the "
        "training figures, whose trailing average lags the raw returns by (window − 1)/2 "
        "episodes."
    )

    doc.heading(2, "Overestimation")
    doc.table(
        [
            "group",
            "critics",
            "mean Q₁(s₀) − discounted return",
            "mean min_i Q_i(s₀) − discounted return",
            "mean critic disagreement",
        ],
        [
            [
                gm.group.label,
                str(gm.group.n_critics),
                _summary(gm.overestimation, gm.n_seeds),
                _summary(gm.overestimation_min, gm.n_seeds),
                _summary(gm.critic_disagreement, gm.n_seeds, _sig)
                if gm.group.n_critics > 1
                else "—",
            ]
            for gm in metrics
        ],
    )


def _aggregate(doc: Document, aggs: list[Aggregate], envs: list[str], reps: int) -> None:
    doc.heading(1, "Aggregate statistics over seeds")
    doc.para(
        f"In the manner of rliable: a run's score is the mean return of its last {EVAL_LAST} "
        "evaluations; interquartile mean (IQM), median and mean over a group's runs, each with a "
        "95% stratified percentile bootstrap CI (one task per group, so each replicate resamples "
        "the group's seeds with replacement). With fewer than 4 seeds the IQM cuts nothing and "
        "equals the mean. Few seeds give wide intervals: read them, not only the point."
    )
    doc.table(
        [
            "group",
            "env",
            "seeds scored",
            "IQM [95% CI]",
            "median [95% CI]",
            "mean [95% CI]",
        ],
        [
            [
                a.group.label,
                a.group.env_id,
                str(a.scores.size),
                *(_ci(ci, a.scores.size) for ci in (a.iqm, a.median, a.mean)),
            ]
            for a in aggs
        ],
    )
    for env in envs:
        scored = [a for a in aggs if a.group.env_id == env and a.scores.size]
        if len(scored) < 2:
            continue
        doc.heading(2, f"Probability of improvement ({env})")
        doc.para(
            "P(row > column): the probability that a random run of the row's group scores higher "
            "than a random run of the column's group (ties count half), with a 95% bootstrap CI "
            "resampling both groups' seeds. Seeds: "
            + ", ".join(f"{a.group.label} {a.scores.size}" for a in scored)
            + "."
        )
        doc.table(
            ["P(row > column)", *(a.group.label for a in scored)],
            [[x.group.label, *(_pi(x, y, reps) for y in scored)] for x in scored],
        )


def _pi(x: Aggregate, y: Aggregate, reps: int) -> str:
    if x is y:
        return "—"
    n = min(x.scores.size, y.scores.size)
    return _ci(probability_of_improvement_ci(x.scores, y.scores, reps), n, lambda v: f"{v:.2f}")


def _figures(doc, images, used, metrics, envs, thresholds, window, reps, colors) -> None:
    doc.heading(1, "Figures")
    doc.heading(2, "Return per training episode")
    for gm in metrics:
        name = _unique(f"training_{gm.group.slug}.png", used)
        t = thresholds[gm.group.env_id]
        images[name] = figures.training_figure(gm, window, t, reps)
        paper = PAPER_FIGURE.get(gm.group.algo)
        doc.image(
            name,
            f"Training returns of {gm.group.label}",
            f"{gm.group.label}: return per training episode (thin), its {window}-episode moving "
            "average (bold"
            + (
                ", mean over seeds with a 95% bootstrap band, over the episodes every seed has "
                "reached"
                if gm.n_seeds > 1
                else ""
            )
            + "), exploration σ (right axis)"
            + (f", solved threshold {t:g}" if t is not None else "")
            + f"; {gm.n_seeds} seed(s)"
            + (f". The paper's Figure {paper}." if paper else "."),
        )
    for env in envs:
        env_metrics = [gm for gm in metrics if gm.group.env_id == env]
        doc.heading(
            2, "Evaluation return against wall-clock time" + ("" if len(envs) == 1 else f" ({env})")
        )
        name = _unique(f"compare_time{_env_suffix(env, envs)}.png", used)
        images[name], _ = figures.comparison_figure(
            env_metrics, thresholds[env], reps, "time", colors
        )
        doc.image(
            name,
            "Evaluation return against wall-clock time",
            "Mean evaluation return against wall-clock time, with a 95% bootstrap band over "
            "seeds (interpolated over the time span every seed of a group covers). Against "
            "environment steps: At a glance.",
        )
    for env in envs:
        png = figures.truncated_figure(
            [gm for gm in metrics if gm.group.env_id == env], reps, colors
        )
        if png is None:
            continue
        doc.heading(2, "Episodes ended by the time limit" + ("" if len(envs) == 1 else f" ({env})"))
        name = _unique(f"truncated{_env_suffix(env, envs)}.png", used)
        images[name] = png
        doc.image(
            name,
            "Share of evaluation episodes ended by the time limit",
            "At each evaluation, the share of its episodes that the time limit ended (Gymnasium's "
            "`truncated`) rather than a terminal state (a fall, or the end of the course); mean "
            "over seeds with a 95% bootstrap band. A walker that stands runs out the clock at a "
            "low return.",
        )
    doc.heading(2, "Overestimation and critic disagreement")
    name = _unique("overestimation.png", used)
    images[name] = figures.overestimation_figure(metrics, reps)
    doc.image(
        name,
        "Overestimation per group",
        "At each evaluation: the first critic's estimate Q₁(s₀, μ(s₀)) (and the min over critics, "
        "dashed) against the discounted return the episode actually earned from s₀; mean over "
        "seeds. The gap is the overestimation bias.",
    )
    png = figures.disagreement_figure(metrics, reps, colors)
    if png is None:
        doc.para(
            "No group has two or more critics with logged disagreement: no disagreement figure."
        )
    else:
        name = _unique("critic_disagreement.png", used)
        images[name] = png
        doc.image(
            name,
            "Critic disagreement",
            "Critic disagreement (std across critics of Q_i(s, a), mean over training batches; "
            "from train.csv) for groups with two or more critics; mean and 95% band over seeds.",
        )


def _unique(name: str, used: set[str]) -> str:
    stem, ext = os.path.splitext(name)
    candidate, i = name, 2
    while candidate in used:
        candidate, i = f"{stem}_{i}{ext}", i + 1
    used.add(candidate)
    return candidate


def _definitions(doc: Document, window: int) -> None:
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
            f"{STANDS_RETURN:.0%} of the threshold; a group's stability word says "
            '"(stands)" when most of its seeds stand.',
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

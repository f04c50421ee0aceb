"""The report's figures as PNG bytes.

Figures are built on matplotlib.figure.Figure with the Agg canvas directly: no pyplot, so no
global backend state and no display is ever needed.
"""

from __future__ import annotations

import io
import textwrap
import warnings
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from td3lab.report import stats
from td3lab.report.metrics import (
    MIN_SEEDS_FOR_CI,
    PAPER_FIGURE,
    GroupMetrics,
    RunMetrics,
    paper_table2,
)

DPI = 100

# Legend labels and titles are wrapped at about this many characters: a grid's group label
# ("td3 (buffer_size=200000, gamma=0.98, ...)") on one line squeezes the plot to a strip.
LEGEND_CHARS = 34
TITLE_CHARS = 80
PANEL_TITLE_CHARS = 55


def _wrap(text: str, width: int) -> str:
    return textwrap.fill(text, width, break_long_words=False, break_on_hyphens=False)


def _tight(fig: Any) -> None:
    """`tight_layout`, quietly where it cannot fit every label (many groups' legends): the
    figure is drawn as it is, and the warning would be noise on the report's stderr."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Tight layout not applied")
        fig.tight_layout()


def _png(fig: Figure) -> bytes:
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, bbox_inches="tight")
    return buf.getvalue()


def group_colors(metrics: list[GroupMetrics]) -> dict[str, tuple]:
    """A colour per group label, in the order the groups first appear. A report passes the
    colours of all its groups to every figure, so that a figure that draws only some of them
    (one environment's, or those with two or more critics) draws each in the same colour."""
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    labels = dict.fromkeys(gm.group.label for gm in metrics)
    return {label: cmap(i % 10) for i, label in enumerate(labels)}


def align_on_x(
    pairs: list[tuple[np.ndarray, np.ndarray]],
) -> tuple[np.ndarray, np.ndarray]:
    """The x values every seed has (e.g. evaluation steps) and a seeds × points array."""
    pairs = [(x, y) for x, y in pairs if x.size]
    if not pairs:
        return np.empty(0), np.empty((0, 0))
    common = pairs[0][0]
    for x, _ in pairs[1:]:
        common = np.intersect1d(common, x)
    ys = []
    for x, y in pairs:
        # A resumed run may log a step twice; the later row is the one that counts.
        last = {float(v): i for i, v in enumerate(x)}
        ys.append(np.asarray([y[last[float(c)]] for c in common], dtype=float))
    return common, np.asarray(ys)


# Up to this many points a curve is drawn with markers: a single point (one evaluation)
# is invisible as a line alone.
FEW_POINTS = 30


def _marker(n: int) -> dict:
    return {"marker": "o", "ms": 4} if n <= FEW_POINTS else {}


def _band(ax, x: np.ndarray, ys: np.ndarray, color, label: str, reps: int) -> None:
    mean, lo, hi = stats.bootstrap_mean_band(ys, reps)
    ax.plot(x, mean, color=color, lw=2, label=label, **_marker(x.size))
    if ys.shape[0] >= MIN_SEEDS_FOR_CI:
        if x.size == 1:  # a band of one point: an error bar
            yerr = np.clip([mean - lo, hi - mean], 0, None)
            ax.errorbar(x, mean, yerr=yerr, color=color, capsize=4, lw=1)
        else:
            ax.fill_between(x, lo, hi, color=color, alpha=0.2, lw=0)


def _steps_axis(ax) -> None:
    """Environment steps as 50k, 1.5M: seven-digit tick labels crowd a figure."""
    from matplotlib.ticker import FuncFormatter

    def label(v: float, _pos: int) -> str:
        if abs(v) >= 1e6:
            return f"{v / 1e6:g}M"
        return f"{v / 1e3:g}k" if abs(v) >= 1e3 else f"{v:g}"

    ax.xaxis.set_major_formatter(FuncFormatter(label))
    ax.set_xlabel("environment steps")


def time_unit(seconds: float) -> tuple[float, str]:
    """The unit a wall-clock axis reads best in: seconds, minutes or hours."""
    if seconds >= 2 * 3600:
        return 3600.0, "h"
    return (60.0, "min") if seconds >= 2 * 60 else (1.0, "s")


def _threshold(ax, threshold: float | None) -> None:
    if threshold is not None:
        ax.axhline(threshold, color="green", ls="--", lw=1, label=f"solved ({threshold:g})")


def training_figure(gm: GroupMetrics, window: int, threshold: float | None, reps: int) -> bytes:
    """Paper's Figures 2-5: return per training episode, its moving average, σ, threshold."""
    # Seeds without a finished episode yet have nothing to draw; the others share a prefix.
    with_episodes = [m for m in gm.runs if m.smoothed.size]
    fig = Figure(figsize=(9, 5))
    ax = fig.add_subplot()
    if gm.smoothed.size:
        _training_curves(ax, gm, with_episodes, window, threshold, reps)
    else:
        ax.text(0.5, 0.5, "no finished training episode yet", ha="center", transform=ax.transAxes)
    figure = PAPER_FIGURE.get(gm.group.algo)
    paper = f" (paper's Figure {figure})" if figure else ""
    title = f"{gm.group.label}: return per training episode, {len(with_episodes)} seed(s){paper}"
    ax.set_title(_wrap(title, TITLE_CHARS))
    ax.set_xlabel("training episode")
    ax.set_ylabel("return")
    ax.grid(alpha=0.3)
    _tight(fig)
    return _png(fig)


def _training_curves(
    ax,
    gm: GroupMetrics,
    with_episodes: list[RunMetrics],
    window: int,
    threshold: float | None,
    reps: int,
) -> None:
    """The training figure's curves over the episodes every seed has: the mean return, its
    moving average with a band, the inflection points, the threshold and σ."""
    runs = [m.run for m in with_episodes]
    n = gm.smoothed.size
    episodes = np.arange(n)
    raw = np.asarray([r.episodes["return"][:n] for r in runs])
    smooth = np.asarray([m.smoothed[:n] for m in with_episodes])
    sigma = np.asarray([r.episodes["exploration_sigma"][:n] for r in runs]).mean(axis=0)
    many = len(runs) > 1
    band = len(runs) >= MIN_SEEDS_FOR_CI
    ax.plot(
        episodes,
        raw.mean(axis=0),
        color="tab:blue",
        lw=0.6,
        alpha=0.5,
        label="return per episode" + (" (mean over seeds)" if many else ""),
    )
    _band(
        ax,
        episodes,
        smooth,
        "tab:blue",
        f"moving average ({window} episodes)"
        + (", mean over seeds" if many else "")
        + (" and 95% band" if band else ""),
        reps,
    )
    for p in gm.inflections:
        ax.plot(p.index, gm.smoothed[p.index], "o", color="black", ms=5, zorder=5)
    if gm.inflections:
        ax.plot([], [], "o", color="black", ms=5, label="inflection points")
    _threshold(ax, threshold)
    ax2 = ax.twinx()
    ax2.plot(episodes, sigma, color="tab:orange", lw=1.2, label="exploration σ")
    ax2.set_ylabel("exploration σ")
    ax2.set_ylim(0, max(0.05, float(np.nanmax(sigma)) * 1.3) if sigma.size else 1)
    lines = ax.get_legend_handles_labels()
    lines2 = ax2.get_legend_handles_labels()
    # Below the axes: a learning curve fills its axes corner to corner.
    ax.legend(
        lines[0] + lines2[0],
        lines[1] + lines2[1],
        loc="upper center",
        bbox_to_anchor=(0.5, -0.13),
        ncol=3,
        fontsize=8,
    )


def comparison_figure(
    metrics: list[GroupMetrics],
    threshold: float | None,
    reps: int,
    against: str,
    colors: dict[str, tuple] | None = None,
) -> tuple[bytes, bool]:
    """Mean evaluation return of every group against environment steps or wall-clock time,
    with a 95% bootstrap band over seeds, and whether it marks a paper value. Against steps,
    each paper preset's Table 2 value is a marker at the right edge of its drawn curve: the
    paper reports it at the end of its own training. `colors`: `group_colors` of the whole
    report; by default, of `metrics`."""
    colors = colors or group_colors(metrics)
    fig = Figure(figsize=(10, 5))
    ax = fig.add_subplot()
    curves = _eval_curves(metrics, against, colors)
    scale, unit = (
        (1.0, "")
        if against == "steps"
        else time_unit(max((float(c[2][-1]) for c in curves), default=0.0))
    )
    paper_drawn = False
    for gm, color, x, ys, n in curves:
        shown = f"{ys.shape[0]} seed(s)"
        if ys.shape[0] < n:  # the seeds' evaluations share no step or time span
            shown = f"{ys.shape[0]} of {n} seeds: no common span"
        _band(ax, x / scale, ys, color, _wrap(f"{gm.group.label} ({shown})", LEGEND_CHARS), reps)
        paper = paper_table2(gm.group)
        if paper is not None and against == "steps":
            ax.plot(1.0, paper[0], marker="<", ms=9, color=color, mec="black", mew=0.6,
                    transform=ax.get_yaxis_transform(), clip_on=False, zorder=6)  # fmt: skip
            paper_drawn = True
    if paper_drawn:
        ax.plot([], [], marker="<", ms=9, ls="none", color="lightgray", mec="black", mew=0.6,
                label="paper's Table 2 value\n(end of its training)")  # fmt: skip
    if not curves:
        ax.text(0.5, 0.5, "no evaluation yet", ha="center", transform=ax.transAxes)
    _threshold(ax, threshold)
    band = "line: mean over seeds; band: 95% bootstrap CI of the mean (3+ seeds)"
    if against == "steps":
        _steps_axis(ax)
        ax.set_title(f"Evaluation return against environment steps\n({band})", fontsize=11)
    else:
        ax.set_xlabel(f"wall-clock time ({unit})")
        ax.set_title(f"Evaluation return against wall-clock time\n({band})", fontsize=11)
    ax.set_ylabel("mean evaluation return")
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        # Beside the axes: the curves fill the plot, and the paper's markers sit on its edge.
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.03, 1.0), borderaxespad=0)
    _tight(fig)
    return _png(fig), paper_drawn


def _eval_curves(
    metrics: list[GroupMetrics], against: str, colors: dict[str, tuple]
) -> list[tuple[GroupMetrics, tuple, np.ndarray, np.ndarray, int]]:
    """Per group with evaluations: its colour, the steps (or times) every seed has, the
    seeds' returns there, and how many seeds have evaluations at all."""
    curves = []
    for gm in metrics:
        color = colors[gm.group.label]
        evals = [m.run.evals for m in gm.runs if m.run.evals["step"].size]
        if not evals:
            continue
        if against == "steps":
            x, ys = align_on_x([(e["step"], e["return_mean"]) for e in evals])
        else:
            x, ys = _on_common_time([(e["wall_time"], e["return_mean"]) for e in evals])
        if x.size:
            curves.append((gm, color, x, ys, len(evals)))
    return curves


def truncated_figure(
    metrics: list[GroupMetrics], reps: int, colors: dict[str, tuple] | None = None
) -> bytes | None:
    """Per group, against environment steps: the share of evaluation episodes that ended by
    the time limit (a walker that stands runs out the clock; one that falls or finishes
    terminates). None when no run's evaluations record it (runs of an older td3lab)."""
    colors = colors or group_colors(metrics)
    fig = Figure(figsize=(10, 4))
    ax = fig.add_subplot()
    drawn = False
    for gm in metrics:
        pairs = [
            (e["step"][ok], e["truncated_fraction"][ok])
            for e in (m.run.evals for m in gm.runs)
            if (ok := np.isfinite(e["truncated_fraction"])).any()
        ]
        if not pairs:
            continue
        x, ys = align_on_x(pairs)
        if x.size:
            label = _wrap(f"{gm.group.label} ({ys.shape[0]} seed(s))", LEGEND_CHARS)
            _band(ax, x, ys, colors[gm.group.label], label, reps)
            drawn = True
    if not drawn:
        return None
    _steps_axis(ax)
    ax.set_ylim(-0.03, 1.03)
    ax.set_ylabel("share of episodes ended\nby the time limit")
    ax.set_title(
        "Evaluation episodes that ran out the clock (standing, or walking too slowly)\n"
        "(line: mean over seeds; band: 95% bootstrap CI of the mean, 3+ seeds)",
        fontsize=11,
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.03, 1.0), borderaxespad=0)
    _tight(fig)
    return _png(fig)


def _on_common_time(
    pairs: list[tuple[np.ndarray, np.ndarray]], points: int = 200
) -> tuple[np.ndarray, np.ndarray]:
    """Seeds evaluate at different times: interpolate each onto the span all of them cover."""
    start = max(float(t[0]) for t, _ in pairs)
    end = min(float(t[-1]) for t, _ in pairs)
    if len(pairs) == 1 or end <= start:
        t, y = max(pairs, key=lambda p: p[0].size)
        return t, y[None, :]
    grid = np.linspace(start, end, points)
    return grid, np.asarray([np.interp(grid, t, y) for t, y in pairs])


def overestimation_figure(metrics: list[GroupMetrics], reps: int) -> bytes:
    """Per group: the critics' estimate at the first state against the discounted return
    actually earned from it, over training (mean over seeds)."""
    n = len(metrics)
    cols = min(3, n)
    rows = -(-n // cols)
    fig = Figure(figsize=(max(4.5 * cols, 9.0), 3.6 * rows))
    for i, gm in enumerate(metrics):
        ax = fig.add_subplot(rows, cols, i + 1)
        evals = [m.run.evals for m in gm.runs if m.run.evals["step"].size]
        if evals:
            series = [("q_estimate", "Q₁(s₀, μ(s₀))", "tab:red", "-")]
            if gm.group.n_critics > 1:
                series.append(("q_min_estimate", "min_i Q_i(s₀, μ(s₀))", "tab:purple", "--"))
            series.append(("discounted_return", "discounted return", "tab:blue", "-"))
            for column, label, color, ls in series:
                x, ys = align_on_x([(e["step"], e[column]) for e in evals])
                if x.size:
                    mean = stats.bootstrap_mean_band(ys, reps)[0]
                    ax.plot(
                        x,
                        mean,
                        color=color,
                        ls=ls,
                        lw=1.5,
                        label=label,
                        **_marker(x.size),
                    )
            ax.legend(fontsize=7)
        else:
            ax.text(0.5, 0.5, "no evaluation yet", ha="center", transform=ax.transAxes)
        title = f"{gm.group.label} ({len(gm.runs)} seed(s))"
        ax.set_title(_wrap(title, PANEL_TITLE_CHARS), fontsize=9)
        _steps_axis(ax)
        ax.xaxis.label.set_size(8)
        ax.set_ylabel("return from s₀ (mean over seeds)", fontsize=8)
        ax.grid(alpha=0.3)
    fig.suptitle("Overestimation: critic estimate vs. discounted return earned", fontsize=11)
    _tight(fig)
    return _png(fig)


def disagreement_figure(
    metrics: list[GroupMetrics], reps: int, colors: dict[str, tuple] | None = None
) -> bytes | None:
    """Std across critics of Q_i(s, a) on training batches, for groups with two or more
    critics; None when no group has them. `colors` as in `comparison_figure`."""
    colors = colors or group_colors(metrics)
    many = [gm for gm in metrics if gm.group.n_critics > 1]
    fig = Figure(figsize=(9, 5))
    ax = fig.add_subplot()
    drawn = 0
    for gm in many:
        color = colors[gm.group.label]
        pairs = [(m.run.train["step"], m.run.train["critic_disagreement"]) for m in gm.runs]
        x, ys = align_on_x([(x, y) for x, y in pairs if x.size])
        if x.size:
            label = _wrap(f"{gm.group.label} ({ys.shape[0]} seed(s))", LEGEND_CHARS)
            _band(ax, x, ys, color, label, reps)
            drawn += 1
    if not drawn:
        return None
    _steps_axis(ax)
    ax.set_ylabel("std across critics of Q_i(s, a)")
    ax.set_title("Critic disagreement on training batches (mean over seeds)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    _tight(fig)
    return _png(fig)

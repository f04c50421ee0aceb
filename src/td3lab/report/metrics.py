"""The measures of "Table 2 in numbers" (SPEC.md), per run and per group of seeds.

docs/report.md defines each measure; the definitions are repeated where they are computed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from td3lab.config import MIN_EVALUATIONS
from td3lab.report import stats
from td3lab.report.runs import Group, Run

EVAL_LAST = 10  # evaluations averaged for the final evaluation return
TRAIN_LAST = 100  # training episodes averaged for the final training return
LAST_FRACTION = 0.2  # the tail of training the evaluation std is taken over
INFLECTIONS = 3  # at most this many inflection points per group

# Stability words: a group earns a word when both of its relative measures are below that
# word's bounds (std of late evaluations / scale, largest smoothed drop / scale).
STABILITY_WORDS = (
    ("Very High", 0.05, 0.10),
    ("High", 0.10, 0.20),
    ("Moderate", 0.20, 0.40),
)
STABILITY_LOWEST = "Low"

# A run "stands" when, in the last 20% of training, most of its evaluation episodes end by
# the time limit (truncated, not terminated) and their mean return is below this fraction
# of the solved threshold: it keeps its balance and goes nowhere, which a steady return
# would otherwise call stable. A group stands when most of its seeds do.
STANDS_TRUNCATED = 0.5
STANDS_RETURN = 0.5
# Where an episode that succeeds ends by termination (the course's end, a landing, the
# flag), so that one cut by the time limit failed. Elsewhere (InvertedPendulum, HalfCheetah)
# a good episode runs out the clock: its time-limit share says nothing of success, so
# walking is read off the return alone and no run stands.
TIME_LIMIT_FAILS = frozenset(
    {"BipedalWalker-v3", "BipedalWalkerHardcore-v3", "LunarLanderContinuous-v3",
     "MountainCarContinuous-v0"}
)  # fmt: skip

# Milestones read off the evaluations (the issues' own criteria, as fractions of the solved
# threshold: 250 and 200 on BipedalWalker-v3's 300). A run first *walks* at an evaluation
# whose mean return reaches WALKS_RETURN of the threshold with under STANDS_TRUNCATED of its
# episodes cut by the time limit: it crosses the course, most of the way to solved. After
# its first evaluation at the threshold, an evaluation below FALLS_RETURN of it is a *fall*.
WALKS_RETURN = 5 / 6
FALLS_RETURN = 2 / 3

# The paper's own Table 2 (BipedalWalker-v3): average reward, stability, training time.
PAPER_ENV = "BipedalWalker-v3"
PAPER_TABLE2 = {
    "ddpg": (-120.0, "Low", "Fast"),
    "td3-1c": (-100.0, "Moderate", "Moderate"),
    "td3-3c": (270.0, "High", "High"),
    "td3-new-layers": (300.0, "Very High", "Very High"),
}
PAPER_FIGURE = {"ddpg": 2, "td3-1c": 3, "td3-3c": 4, "td3-new-layers": 5}


def paper_table2(group: Group) -> tuple[float, str, str] | None:
    """The paper's Table 2 row (reward, stability, time) for a group of one of its presets
    on its environment, grid-split groups included; None for any other group."""
    return PAPER_TABLE2.get(group.algo) if group.env_id == PAPER_ENV else None


NAN = float("nan")
# Fewer seeds than this give no interval, in tables or figures: a percentile bootstrap of
# 2 values only ever returns their min and max (or, for a probability of improvement,
# often exactly 0 or 1), which reads as certainty. rliable's authors ask for intervals and
# enough runs to mean them.
MIN_SEEDS_FOR_CI = 3


def env_threshold(env_id: str) -> float | None:
    """The environment's own "solved" return from gymnasium's registry, if it has one."""
    from td3lab.train.envs import reward_threshold

    value = reward_threshold(env_id)  # looked up without importing the id's module
    return float(value) if value is not None else None


@dataclass
class RunMetrics:
    run: Run
    smoothed: np.ndarray  # moving average of the training returns, one value per episode
    eval_last: float
    eval_last_n: int
    train_last: float
    train_last_n: int
    eval_std_late: float
    eval_std_late_n: int
    max_drop: float
    wall_time: float
    steps_per_s: float
    updates_per_s: float
    device: str
    reach_episode: int | None
    reach_step: float | None
    reach_time: float | None
    rise: stats.Rise | None
    overestimation: float
    overestimation_min: float
    critic_disagreement: float
    truncated_late: float  # mean share of time-limit endings in the last 20%'s evaluations
    stands: bool | None  # None: not measured, or not a question here (`stands`)
    milestones: Milestones


def _status_float(run: Run, key: str) -> float:
    value = run.status.number(key)
    return NAN if value is None else value


def _finite_mean(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(np.mean(x)) if x.size else NAN


def run_metrics(run: Run, window: int, threshold: float | None) -> RunMetrics:
    ep, ev, tr = run.episodes, run.evals, run.train
    returns = ep["return"]
    smoothed = stats.moving_average(returns, window)

    evals = ev["return_mean"]
    last = evals[-EVAL_LAST:]
    tail = returns[-TRAIN_LAST:]

    # "The last 20% of training": evaluations after 80% of the steps reached so far.
    is_late = ev["step"] > (1.0 - LAST_FRACTION) * run.steps_done
    late = evals[is_late]
    # Too few evaluations in all (docs/report.md, "Warnings"), or in the late phase: none.
    measured = late.size >= 2 and evals.size >= MIN_EVALUATIONS
    late_std = float(np.std(late)) if measured else NAN
    truncated_late = _finite_mean(ev["truncated_fraction"][is_late])

    wall = _status_float(run, "wall_time")
    if not np.isfinite(wall):
        times = [t["wall_time"][-1] for t in (ep, ev, tr) if t["wall_time"].size]
        wall = float(max(times)) if times else NAN
    steps_per_s = _status_float(run, "steps_per_s")
    updates_per_s = _status_float(run, "updates_per_s")
    if not np.isfinite(steps_per_s) and wall > 0:
        steps_per_s = run.steps_done / wall
    if not np.isfinite(updates_per_s) and tr["updates"].size and wall > 0:
        updates_per_s = float(tr["updates"][-1]) / wall

    # Solved, gymnasium's way: the mean of 100 consecutive training episodes >= threshold.
    reach = None
    if threshold is not None:
        reach = stats.first_reach(stats.full_window_mean(returns, TRAIN_LAST), threshold)

    # Elsewhere the return alone says whether it walks, and standing is no question.
    time_limit_fails = run.env_id in TIME_LIMIT_FAILS
    cut = (
        ev["truncated_fraction"]
        if time_limit_fails
        else np.full_like(ev["truncated_fraction"], NAN)
    )
    bias = ev["q_estimate"] - ev["discounted_return"]
    bias_min = ev["q_min_estimate"] - ev["discounted_return"]
    return RunMetrics(
        run=run,
        smoothed=smoothed,
        eval_last=float(np.mean(last)) if last.size else NAN,
        eval_last_n=int(last.size),
        train_last=float(np.mean(tail)) if tail.size else NAN,
        train_last_n=int(tail.size),
        eval_std_late=late_std,
        eval_std_late_n=int(late.size),
        max_drop=stats.max_drop(smoothed),
        wall_time=wall,
        steps_per_s=steps_per_s,
        updates_per_s=updates_per_s,
        device=run.status.text("device") or "?",
        reach_episode=reach,
        reach_step=float(ep["step"][reach]) if reach is not None else None,
        reach_time=float(ep["wall_time"][reach]) if reach is not None else None,
        rise=stats.rise(smoothed),
        overestimation=_finite_mean(bias),
        overestimation_min=_finite_mean(bias_min),
        critic_disagreement=_finite_mean(tr["critic_disagreement"]) if run.n_critics > 1 else NAN,
        truncated_late=truncated_late,
        stands=stands(truncated_late, float(np.mean(late)) if late.size else NAN, threshold)
        if time_limit_fails
        else None,
        milestones=milestones(ev["step"], evals, cut, threshold),
    )


@dataclass
class Milestones:
    """When a run's evaluations first walked and first reached the threshold (steps; None:
    not yet), and how many evaluations fell after that (None: nothing to fall from)."""

    walk_step: int | None = None
    reach_step: int | None = None
    falls: int | None = None


def milestones(
    step: np.ndarray, returns: np.ndarray, truncated: np.ndarray, threshold: float | None
) -> Milestones:
    """WALKS_RETURN and FALLS_RETURN (above) on one run's evaluations. An evaluation logged
    before td3lab recorded the time-limit share is judged by its return alone."""
    if threshold is None or threshold <= 0:
        return Milestones()  # no course to cross (Pendulum-v1's episodes all end by the clock)
    returns = np.asarray(returns, dtype=float)
    cut = np.asarray(truncated, dtype=float)
    walking = (returns >= WALKS_RETURN * threshold) & ~(cut >= STANDS_TRUNCATED)
    walk, reach = np.flatnonzero(walking), stats.first_reach(returns, threshold)
    walk_step = int(step[walk[0]]) if walk.size else None
    if reach is None:
        return Milestones(walk_step)
    falls = int(np.sum(returns[reach + 1 :] < FALLS_RETURN * threshold))
    return Milestones(walk_step, int(step[reach]), falls)


def stands(truncated_late: float, return_late: float, threshold: float | None) -> bool | None:
    """Whether late evaluations mostly end by the time limit far below the threshold; None
    where that is unmeasured (no share logged, no late evaluation) or there is no threshold
    to be far below (Pendulum's episodes all end by the clock)."""
    if threshold is None or threshold <= 0 or not np.isfinite([truncated_late, return_late]).all():
        return None
    return bool(truncated_late > STANDS_TRUNCATED and return_late < STANDS_RETURN * threshold)


@dataclass
class Summary:
    """A measure over the seeds of a group: mean, sample std and how many seeds it rests on."""

    mean: float
    std: float
    n: int

    @classmethod
    def of(cls, values: list[float | None]) -> Summary:
        v = np.asarray([NAN if x is None else x for x in values], dtype=float)
        return cls(*stats.mean_std(v))


@dataclass
class GroupMetrics:
    group: Group
    runs: list[RunMetrics]
    smoothed: np.ndarray  # mean over seeds of the smoothed curves (common episodes)
    eval_last: Summary
    train_last: Summary
    eval_std_late: Summary
    max_drop: Summary
    stability: str
    scale: float  # the reward scale S that stability is measured against
    wall_time: Summary
    steps_per_s: Summary
    updates_per_s: Summary
    devices: str
    reach_step: Summary
    reach_time: Summary
    reach_episode: Summary
    learning_rate: Summary
    rise_start: Summary
    rise_end: Summary
    inflections: list[stats.Inflection]
    overestimation: Summary
    overestimation_min: Summary
    critic_disagreement: Summary
    truncated_late: Summary

    @property
    def n_seeds(self) -> int:
        return len(self.runs)

    @property
    def n_standing(self) -> int:
        return sum(bool(m.stands) for m in self.runs)

    @property
    def stands(self) -> bool:
        return self.n_standing > self.n_seeds / 2

    @property
    def n_finished(self) -> int:
        return sum(m.run.finished for m in self.runs)

    @property
    def walk_steps(self) -> list[int | None]:
        return [m.milestones.walk_step for m in self.runs]

    @property
    def eval_reach_steps(self) -> list[int | None]:
        return [m.milestones.reach_step for m in self.runs]


def median_first(steps: list[int | None]) -> float | None:
    """The median over seeds of the step a milestone came at, a seed that never reached it
    counted as later than any; None when the median seed has not reached it."""
    if not steps:
        return None
    median = float(np.median([math.inf if s is None else s for s in steps]))
    return median if math.isfinite(median) else None


def stability_word(std_late: float, drop: float, scale: float) -> str:
    """Very High / High / Moderate / Low from std/scale and drop/scale (STABILITY_WORDS).

    The word rests on both measures: with either NaN (too few evaluations in the late
    phase, too few episodes for a moving average) there is no word.
    """
    if not (np.isfinite(scale) and scale > 0) or not (np.isfinite(std_late) and np.isfinite(drop)):
        return "—"
    r_std, r_drop = std_late / scale, drop / scale
    for word, max_std, max_drop in STABILITY_WORDS:
        if not (r_std >= max_std) and not (r_drop >= max_drop):  # NaN compares False
            return word
    return STABILITY_LOWEST


def inflection_half_width(window: int, n: int) -> int:
    """Episodes on each side over which a trend is measured: the smoothing window, at least
    5, and at most a quarter of the curve."""
    return min(max(window, 5), (n - 1) // 4)


def mean_curve(curves: list[np.ndarray]) -> np.ndarray:
    """Mean over the seeds that have episodes, over the episodes all of them have reached."""
    curves = [c for c in curves if c.size]
    if not curves:
        return np.empty(0)
    n = min(c.size for c in curves)
    return np.mean([c[:n] for c in curves], axis=0)


def group_metrics(group: Group, window: int, threshold: float | None, scale: float) -> GroupMetrics:
    ms = [run_metrics(r, window, threshold) for r in group.runs]
    smoothed = mean_curve([m.smoothed for m in ms])
    n = smoothed.size
    half = inflection_half_width(window, n)
    inflections = stats.inflection_points(smoothed, half, INFLECTIONS) if half >= 1 else []
    eval_std_late = Summary.of([m.eval_std_late for m in ms])
    max_drop = Summary.of([m.max_drop for m in ms])
    devices = sorted({m.device for m in ms})
    return GroupMetrics(
        group=group,
        runs=ms,
        smoothed=smoothed,
        eval_last=Summary.of([m.eval_last for m in ms]),
        train_last=Summary.of([m.train_last for m in ms]),
        eval_std_late=eval_std_late,
        max_drop=max_drop,
        stability=stability_word(eval_std_late.mean, max_drop.mean, scale),
        scale=scale,
        wall_time=Summary.of([m.wall_time for m in ms]),
        steps_per_s=Summary.of([m.steps_per_s for m in ms]),
        updates_per_s=Summary.of([m.updates_per_s for m in ms]),
        devices=", ".join(devices),
        reach_step=Summary.of([m.reach_step for m in ms]),
        reach_time=Summary.of([m.reach_time for m in ms]),
        reach_episode=Summary.of([m.reach_episode for m in ms]),
        learning_rate=Summary.of([m.rise.slope if m.rise else None for m in ms]),
        rise_start=Summary.of([m.rise.start if m.rise else None for m in ms]),
        rise_end=Summary.of([m.rise.end if m.rise else None for m in ms]),
        inflections=inflections,
        overestimation=Summary.of([m.overestimation for m in ms]),
        overestimation_min=Summary.of([m.overestimation_min for m in ms]),
        critic_disagreement=Summary.of([m.critic_disagreement for m in ms]),
        truncated_late=Summary.of([m.truncated_late for m in ms]),
    )


def reward_scale(groups: list[Group], threshold: float | None) -> float:
    """What stability is measured against: the solved threshold when it is positive, else
    the spread (95th minus 5th percentile) of every training return in the report."""
    if threshold is not None and threshold > 0:
        return float(threshold)
    returns = np.concatenate([r.episodes["return"] for g in groups for r in g.runs] or [[]])
    returns = returns[np.isfinite(returns)]
    if returns.size < 2:
        return NAN
    lo, hi = np.percentile(returns, [5, 95])
    return float(hi - lo)


@dataclass
class Aggregate:
    """rliable-style statistics of one group's final scores (mean of the last evaluations)."""

    group: Group
    scores: np.ndarray
    iqm: tuple[float, float, float]
    median: tuple[float, float, float]
    mean: tuple[float, float, float]


def aggregates(metrics: list[GroupMetrics], reps: int) -> list[Aggregate]:
    out = []
    for gm in metrics:
        scores = np.asarray([m.eval_last for m in gm.runs], dtype=float)
        scores = scores[np.isfinite(scores)]
        # One task per group, so the stratified bootstrap resamples that group's seeds.
        out.append(
            Aggregate(
                group=gm.group,
                scores=scores,
                iqm=stats.stratified_bootstrap_ci([scores], stats.iqm, reps),
                median=stats.stratified_bootstrap_ci([scores], np.median, reps),
                mean=stats.stratified_bootstrap_ci([scores], np.mean, reps),
            )
        )
    return out

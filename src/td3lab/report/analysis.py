"""What the report computes from the runs, before any of it is written: the runs read and
grouped, each group's measures (`metrics`), the warnings about what they rest on, and the
facts its sections state (the At a glance ranking, who stands, the fastest group).

`sections` and `figure_sections` only present what is here; nothing here makes text for
the report beyond its warnings.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from td3lab.config import MIN_EVALUATIONS, PRESETS
from td3lab.report.metrics import (
    MIN_SEEDS_FOR_CI,
    Aggregate,
    GroupMetrics,
    env_threshold,
    group_metrics,
    paper_table2,
    reward_scale,
)
from td3lab.report.runs import Group, Run, find_runs, group_runs, load_run
from td3lab.report.stats import probability_of_improvement_ci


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
        warnings += group_warnings(g)
    envs = list(dict.fromkeys(g.env_id for g in groups))
    thresholds = {e: env_threshold(e) if threshold == "auto" else threshold for e in envs}
    metrics: list[GroupMetrics] = []
    for env in envs:
        env_groups = [g for g in groups if g.env_id == env]
        scale = reward_scale(env_groups, thresholds[env])
        metrics += [group_metrics(g, window, thresholds[env], scale) for g in env_groups]
    return Analysis(runs, metrics, envs, thresholds, warnings)


def group_warnings(g: Group) -> list[str]:
    """What a group's numbers rest on too little of: a seed twice, too few seeds for an
    interval, too few evaluations for the late-phase measures."""
    warnings = []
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
    fewest = min(g.runs, key=lambda r: r.evals["step"].size)
    n = fewest.evals["step"].size
    if n < MIN_EVALUATIONS:
        why = "eval_every against total_steps" if fewest.finished else "so far: it is unfinished"
        warnings.append(
            f"{g.label}: a run has {n} evaluation(s); its evaluation curves are "
            f"points, and the late-phase std and stability word are not measured ({why})"
        )
    return warnings


# ---------------------------------------------------------------------------- At a glance


@dataclass
class Glance:
    """At a glance for one environment: its groups with their final scores, ranked."""

    env: str
    threshold: float | None
    pairs: list[tuple[GroupMetrics, Aggregate]]  # the environment's groups, in report order
    ranked: list[tuple[GroupMetrics, Aggregate]]  # best mean score first, unscored last

    @property
    def metrics(self) -> list[GroupMetrics]:
        return [gm for gm, _ in self.pairs]

    @property
    def scored(self) -> list[tuple[GroupMetrics, Aggregate]]:
        """The ranked groups that have a score (an evaluation) at all."""
        return [(gm, ag) for gm, ag in self.ranked if ag.scores.size]

    @property
    def paper(self) -> bool:
        """Whether some group has a row in the paper's Table 2."""
        return any(paper_table2(gm.group) is not None for gm in self.metrics)

    @property
    def has_td3(self) -> bool:
        """Whether plain `td3`, which the paper does not have, is among the groups."""
        return any(gm.group.algo == "td3" for gm in self.metrics)

    @property
    def standing(self) -> list[GroupMetrics]:
        """The groups with a seed that stands (`metrics.stands`)."""
        return [gm for gm in self.metrics if gm.n_standing]


def glances(a: Analysis, aggs: list[Aggregate]) -> list[Glance]:
    """One `Glance` per environment of the report, in its order."""
    out = []
    for env in a.envs:
        pairs = [(gm, ag) for gm, ag in zip(a.metrics, aggs, strict=True) if gm.group.env_id == env]
        ranked = sorted(pairs, key=lambda p: -p[1].mean[0] if p[1].scores.size else math.inf)
        out.append(Glance(env, a.thresholds[env], pairs, ranked))
    return out


def steps_reached(gm: GroupMetrics) -> list[int]:
    """The distinct steps the group's seeds have reached, lowest first."""
    return sorted({m.run.steps_done for m in gm.runs})


def seeds_reaching(gm: GroupMetrics) -> int:
    """How many seeds' 100-episode training mean reached the threshold."""
    return sum(m.reach_step is not None for m in gm.runs)


# ---------------------------------------------------------------------------- comparisons


def fastest_steps_per_s(metrics: list[GroupMetrics]) -> float:
    """The highest mean env steps/s of any group (NaN if none is measured): time per step is
    compared with it, not time per run, which is fair to unfinished runs and to other
    --total-steps."""
    return max(
        (gm.steps_per_s.mean for gm in metrics if math.isfinite(gm.steps_per_s.mean)),
        default=float("nan"),
    )


def improvement(
    x: Aggregate, y: Aggregate, reps: int
) -> tuple[tuple[float, float, float], int] | None:
    """P(a run of x scores higher than a run of y) [95% CI], and the fewer of their seed
    counts; None for a group against itself."""
    if x is y:
        return None
    n = min(x.scores.size, y.scores.size)
    return probability_of_improvement_ci(x.scores, y.scores, reps), n

"""The report's figures in its text: each drawn (`figures`), given a file name of its own and
placed in the document with its caption. At a glance's comparison against steps, and the
Figures section."""

from __future__ import annotations

from td3lab.report import figures
from td3lab.report.analysis import Analysis, Glance
from td3lab.report.document import Document
from td3lab.report.metrics import PAPER_FIGURE, GroupMetrics


class Images:
    """The report's figures as PNG bytes by file name, in the order they were drawn, and what
    every figure shares: the group colours of the whole report and the bootstrap replicates."""

    def __init__(self, a: Analysis, reps: int) -> None:
        self.png: dict[str, bytes] = {}
        self.colors = figures.group_colors(a.metrics)
        self.reps = reps
        self._envs = a.envs
        self._used: set[str] = set()

    def name(self, stem: str, env: str | None = None) -> str:
        """`stem.png`, with the environment in it when the report has several, and a number
        when a figure already has that name."""
        if env is not None and len(self._envs) > 1:
            stem += "_" + "".join(c if c.isalnum() else "_" for c in env)
        candidate, i = f"{stem}.png", 2
        while candidate in self._used:
            candidate, i = f"{stem}_{i}.png", i + 1
        self._used.add(candidate)
        return candidate

    def place(self, doc: Document, name: str, png: bytes, alt: str, caption: str) -> None:
        self.png[name] = png
        doc.image(name, alt, caption)

    def per_env(self, text: str, env: str) -> str:
        """A heading, naming the environment when the report has several."""
        return text + ("" if len(self._envs) == 1 else f" ({env})")


def steps_comparison(doc: Document, images: Images, g: Glance) -> None:
    """At a glance's figure: every group's evaluation return against environment steps."""
    name = images.name("compare_steps", g.env)
    png, marked = figures.comparison_figure(
        g.metrics, g.threshold, images.reps, "steps", images.colors
    )
    images.place(
        doc,
        name,
        png,
        "Evaluation return against environment steps",
        "Mean evaluation return against environment steps, with a 95% bootstrap band over "
        "seeds (over the steps every seed of a group has reached)"
        + ("; the markers on the right edge are the paper's Table 2 values." if marked else "."),
    )


def figures_section(doc: Document, images: Images, a: Analysis, window: int) -> None:
    doc.heading(1, "Figures")
    doc.heading(2, "Return per training episode")
    for gm in a.metrics:
        _training(doc, images, gm, window, a.thresholds[gm.group.env_id])
    for env in a.envs:
        _time_comparison(doc, images, a, env)
    for env in a.envs:
        _truncated(doc, images, [gm for gm in a.metrics if gm.group.env_id == env], env)
    doc.heading(2, "Overestimation and critic disagreement")
    _overestimation(doc, images, a.metrics)
    _disagreement(doc, images, a.metrics)


def _training(
    doc: Document, images: Images, gm: GroupMetrics, window: int, t: float | None
) -> None:
    name = images.name(f"training_{gm.group.slug}")
    png = figures.training_figure(gm, window, t, images.reps)
    paper = PAPER_FIGURE.get(gm.group.algo)
    images.place(
        doc,
        name,
        png,
        f"Training returns of {gm.group.label}",
        f"{gm.group.label}: return per training episode (thin), its {window}-episode moving "
        "average (bold"
        + (
            ", mean over seeds with a 95% bootstrap band, over the episodes every seed has reached"
            if gm.n_seeds > 1
            else ""
        )
        + "), exploration σ (right axis)"
        + (f", solved threshold {t:g}" if t is not None else "")
        + f"; {gm.n_seeds} seed(s)"
        + (f". The paper's Figure {paper}." if paper else "."),
    )


def _time_comparison(doc: Document, images: Images, a: Analysis, env: str) -> None:
    env_metrics = [gm for gm in a.metrics if gm.group.env_id == env]
    doc.heading(2, images.per_env("Evaluation return against wall-clock time", env))
    name = images.name("compare_time", env)
    png, _ = figures.comparison_figure(
        env_metrics, a.thresholds[env], images.reps, "time", images.colors
    )
    images.place(
        doc,
        name,
        png,
        "Evaluation return against wall-clock time",
        "Mean evaluation return against wall-clock time, with a 95% bootstrap band over "
        "seeds (interpolated over the time span every seed of a group covers). Against "
        "environment steps: At a glance.",
    )


def _truncated(doc: Document, images: Images, env_metrics: list[GroupMetrics], env: str) -> None:
    png = figures.truncated_figure(env_metrics, images.reps, images.colors)
    if png is None:
        return
    doc.heading(2, images.per_env("Episodes ended by the time limit", env))
    images.place(
        doc,
        images.name("truncated", env),
        png,
        "Share of evaluation episodes ended by the time limit",
        "At each evaluation, the share of its episodes that the time limit ended (Gymnasium's "
        "`truncated`) rather than a terminal state (a fall, or the end of the course); mean "
        "over seeds with a 95% bootstrap band. A walker that stands runs out the clock at a "
        "low return.",
    )


def _overestimation(doc: Document, images: Images, metrics: list[GroupMetrics]) -> None:
    name = images.name("overestimation")
    images.place(
        doc,
        name,
        figures.overestimation_figure(metrics, images.reps),
        "Overestimation per group",
        "At each evaluation: the first critic's estimate Q₁(s₀, μ(s₀)) (and the min over critics, "
        "dashed) against the discounted return the episode actually earned from s₀; mean over "
        "seeds. The gap is the overestimation bias.",
    )


def _disagreement(doc: Document, images: Images, metrics: list[GroupMetrics]) -> None:
    png = figures.disagreement_figure(metrics, images.reps, images.colors)
    if png is None:
        doc.para(
            "No group has two or more critics with logged disagreement: no disagreement figure."
        )
        return
    images.place(
        doc,
        images.name("critic_disagreement"),
        png,
        "Critic disagreement",
        "Critic disagreement (std across critics of Q_i(s, a), mean over training batches; "
        "from train.csv) for groups with two or more critics; mean and 95% band over seeds.",
    )

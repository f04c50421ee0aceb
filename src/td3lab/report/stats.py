"""Statistics of learning curves and of scores over seeds, in numpy only.

Every function here is a pure function of its arrays; docs/report.md states the definitions
the report relies on, and these docstrings state them once more where they are computed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Seeds of the bootstrap resampling: fixed so that a report is reproducible bit for bit.
BOOTSTRAP_SEED = 0


def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean: element i is the mean of x[max(0, i - window + 1) : i + 1].

    The first window - 1 elements average the (fewer) values seen so far, so the curve has
    one point per input value; it lags the raw values by (window - 1) / 2 once full.
    """
    x = np.asarray(x, dtype=float)
    if window < 1:
        raise ValueError("window must be at least 1")
    if x.size == 0:
        return x.copy()
    csum = np.concatenate([[0.0], np.cumsum(x)])
    idx = np.arange(1, x.size + 1)
    lo = np.maximum(0, idx - window)
    return (csum[idx] - csum[lo]) / (idx - lo)


def full_window_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over exactly `window` values; NaN until `window` values exist."""
    out = moving_average(x, window)
    out[: min(window - 1, out.size)] = np.nan
    return out


def first_reach(x: np.ndarray, threshold: float) -> int | None:
    """Index of the first element >= threshold (NaN never reaches), or None."""
    hits = np.flatnonzero(np.asarray(x, dtype=float) >= threshold)
    return int(hits[0]) if hits.size else None


def ls_slope(y: np.ndarray, x: np.ndarray | None = None) -> float:
    """Ordinary least-squares slope of y against x (default: 0, 1, 2, ...); NaN if < 2 points."""
    y = np.asarray(y, dtype=float)
    x = np.arange(y.size, dtype=float) if x is None else np.asarray(x, dtype=float)
    if y.size < 2:
        return float("nan")
    xc = x - x.mean()
    denom = float(np.dot(xc, xc))
    if denom == 0.0:
        return float("nan")
    return float(np.dot(xc, y - y.mean()) / denom)


def max_drop(x: np.ndarray) -> float:
    """Largest fall of a curve from a value to any later value: max over i < j of x_i - x_j.

    0 for a curve that never falls; NaN for an empty curve.
    """
    x = np.asarray(x, dtype=float)
    if x.size == 0:
        return float("nan")
    return float(np.max(np.maximum.accumulate(x) - x))


@dataclass(frozen=True)
class Rise:
    """The improvement phase of a curve: from the 10% to the 90% rise point."""

    start: int  # index of the 10% rise point
    end: int  # index of the 90% rise point
    low: float  # the minimum before the peak the rise is measured from
    high: float  # the peak
    slope: float  # least-squares slope of the curve over [start, end], per index


def rise(curve: np.ndarray, lo_frac: float = 0.1, hi_frac: float = 0.9) -> Rise | None:
    """Improvement phase of `curve` and its slope.

    With the peak P = max(curve) at its first index p, the low L = min(curve[: p + 1]) at
    its last index q (the bottom the climb to P starts from), and the rise D = P - L:
    start = first index >= q where curve >= L + lo_frac * D, end = first index >= start where
    curve >= L + hi_frac * D, slope = least-squares slope of curve[start : end + 1] against
    the index. None when the curve never rises (D <= 0) or the phase has fewer than 2 points.
    """
    c = np.asarray(curve, dtype=float)
    if c.size < 2 or not np.all(np.isfinite(c)):
        return None
    p = int(np.argmax(c))
    before = c[: p + 1]
    q = int(before.size - 1 - np.argmin(before[::-1]))
    low, high = float(c[q]), float(c[p])
    span = high - low
    if span <= 0:
        return None
    start = q + int(np.argmax(c[q:] >= low + lo_frac * span))
    end = start + int(np.argmax(c[start:] >= low + hi_frac * span))
    if end - start < 1:
        return None
    return Rise(start, end, low, high, ls_slope(c[start : end + 1]))


@dataclass(frozen=True)
class Inflection:
    """A point where a curve's trend changes: slopes over the `half` indices on each side."""

    index: int
    slope_before: float
    slope_after: float

    @property
    def change(self) -> float:
        return self.slope_after - self.slope_before


def trend_changes(curve: np.ndarray, half: int) -> np.ndarray:
    """c_i = LS slope of curve[i : i + half + 1] - LS slope of curve[i - half : i + 1].

    Defined for half <= i <= n - 1 - half; NaN elsewhere.
    """
    c = np.asarray(curve, dtype=float)
    n = c.size
    out = np.full(n, np.nan)
    if half < 1 or n < 2 * half + 1:
        return out
    # The LS slope over a window of w = half + 1 consecutive points is a fixed linear filter.
    w = half + 1
    k = np.arange(w, dtype=float) - half / 2.0
    k /= np.dot(k, k)
    slopes = np.correlate(c, k, mode="valid")  # slopes[j]: window starting at j
    i = np.arange(half, n - half)
    out[i] = slopes[i] - slopes[i - half]
    return out


def inflection_points(curve: np.ndarray, half: int, count: int = 3) -> list[Inflection]:
    """The (at most) `count` indices where the curve's trend changes most.

    The trend change c_i is that of `trend_changes`. Candidates are indices where |c_i| is a
    local maximum; they are taken by decreasing |c_i|, each at least `half` indices from
    those already taken, keeping only those with |c_i| >= 25% of the largest |c_i| (so a
    curve with one clear bend reports one point, not noise). Returned in index order.
    """
    c = trend_changes(curve, half)
    a = np.abs(c)
    if not np.any(np.isfinite(a)) or np.nanmax(a) <= 0:
        return []
    a = np.where(np.isfinite(a), a, -np.inf)
    left = np.concatenate([[-np.inf], a[:-1]])
    right = np.concatenate([a[1:], [-np.inf]])
    peaks = np.flatnonzero((a >= left) & (a >= right) & np.isfinite(a) & (a > 0))
    floor = 0.25 * float(a.max())
    chosen: list[int] = []
    # Stable sort on -|c| keeps the earliest of equal peaks (a plateau's first index).
    for i in peaks[np.argsort(-a[peaks], kind="stable")]:
        if a[i] < floor or len(chosen) >= count:
            break
        if all(abs(int(i) - j) >= half for j in chosen):
            chosen.append(int(i))
    curve = np.asarray(curve, dtype=float)
    return [
        Inflection(i, ls_slope(curve[i - half : i + 1]), ls_slope(curve[i : i + half + 1]))
        for i in sorted(chosen)
    ]


def mean_std(values: np.ndarray) -> tuple[float, float, int]:
    """Mean, sample std (ddof 1; NaN with one value) and count of the finite values."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return float("nan"), float("nan"), 0
    std = float(np.std(v, ddof=1)) if v.size > 1 else float("nan")
    return float(np.mean(v)), std, int(v.size)


def iqm(x: np.ndarray, axis: int = -1) -> np.ndarray | float:
    """Interquartile mean: the mean of the middle 50% after cutting floor(n/4) from each end.

    The same cut as scipy.stats.trim_mean(x, 0.25), which rliable uses; with fewer than four
    values nothing is cut and the IQM is the mean.
    """
    x = np.sort(np.asarray(x, dtype=float), axis=axis)
    n = x.shape[axis]
    cut = int(0.25 * n)
    return np.mean(np.take(x, np.arange(cut, n - cut), axis=axis), axis=axis)


def _percentile_ci(samples: np.ndarray, level: float) -> tuple[float, float]:
    tail = (1.0 - level) / 2.0 * 100.0
    lo, hi = np.percentile(samples, [tail, 100.0 - tail])
    return float(lo), float(hi)


def stratified_bootstrap_ci(
    scores: list[np.ndarray],
    statistic=iqm,
    reps: int = 2000,
    level: float = 0.95,
    seed: int = BOOTSTRAP_SEED,
) -> tuple[float, float, float]:
    """Point estimate and percentile bootstrap CI of statistic(all runs), as rliable does it.

    `scores` holds one array of run scores per task (stratum). Each bootstrap replicate
    resamples the runs of every task with replacement, keeping each task's run count, and
    applies `statistic` to the pooled replicate.
    """
    strata = [np.asarray(s, dtype=float) for s in scores if len(s)]
    if not strata:
        return float("nan"), float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    pooled = np.concatenate(strata)
    point = float(statistic(pooled))
    reps_cols = [s[rng.integers(0, s.size, size=(reps, s.size))] for s in strata]
    samples = np.asarray(statistic(np.concatenate(reps_cols, axis=1), axis=-1))
    lo, hi = _percentile_ci(samples, level)
    return point, lo, hi


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """P(X > Y) for a random run of X and one of Y, ties counting half (Mann-Whitney U / mn)."""
    x = np.asarray(x, dtype=float)[:, None]
    y = np.asarray(y, dtype=float)[None, :]
    return float(np.mean((x > y) + 0.5 * (x == y)))


def probability_of_improvement_ci(
    x: np.ndarray,
    y: np.ndarray,
    reps: int = 2000,
    level: float = 0.95,
    seed: int = BOOTSTRAP_SEED,
) -> tuple[float, float, float]:
    """P(X > Y) and its percentile CI, resampling the runs of X and of Y independently."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    if x.size == 0 or y.size == 0:
        return float("nan"), float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    xb = x[rng.integers(0, x.size, size=(reps, x.size))][:, :, None]
    yb = y[rng.integers(0, y.size, size=(reps, y.size))][:, None, :]
    samples = np.mean((xb > yb) + 0.5 * (xb == yb), axis=(1, 2))
    lo, hi = _percentile_ci(samples, level)
    return probability_of_improvement(x, y), lo, hi


def bootstrap_mean_band(
    curves: np.ndarray,
    reps: int = 1000,
    level: float = 0.95,
    seed: int = BOOTSTRAP_SEED,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over rows (seeds) of `curves` (seeds × points) and a pointwise percentile
    bootstrap band, resampling whole seeds so that each replicate is a set of curves."""
    curves = np.asarray(curves, dtype=float)
    mean = curves.mean(axis=0)
    if curves.shape[0] < 2:
        return mean, mean.copy(), mean.copy()
    rng = np.random.default_rng(seed)
    n = curves.shape[0]
    # A replicate's mean is a weighting of the seeds by how often each was drawn: one matrix
    # product instead of a reps × seeds × points array.
    weights = rng.multinomial(n, np.full(n, 1.0 / n), size=reps) / n
    samples = weights @ curves  # reps × points
    tail = (1.0 - level) / 2.0 * 100.0
    lo, hi = np.percentile(samples, [tail, 100.0 - tail], axis=0)
    return mean, lo, hi


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """The exact (Clopper-Pearson) interval of a proportion from k successes in n trials:
    below, the p with P(X >= k) = (1 - level) / 2; above, the p with P(X <= k) the same;
    0 below for k = 0 and 1 above for k = n. Each is found by bisection on the binomial
    distribution function, which falls as p grows."""
    if n < 1 or not 0 <= k <= n:
        raise ValueError(f"{k} successes in {n} trials")
    alpha = (1.0 - level) / 2.0

    def cdf(j: int, p: float) -> float:  # P(X <= j)
        return sum(math.comb(n, i) * p**i * (1 - p) ** (n - i) for i in range(j + 1))

    def solve(j: int, target: float) -> float:  # the p with cdf(j, p) = target
        lo, hi = 0.0, 1.0
        for _ in range(60):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if cdf(j, mid) > target else (lo, mid)
        return (lo + hi) / 2

    lower = 0.0 if k == 0 else solve(k - 1, 1.0 - alpha)
    upper = 1.0 if k == n else solve(k, alpha)
    return lower, upper

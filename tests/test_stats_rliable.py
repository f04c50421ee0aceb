"""The report's statistics against rliable (Agarwal et al., 2021), the field's reference
implementation, on the same scores: the point estimates exactly, the bootstrap intervals up
to their Monte Carlo error (the two draw different resamples).

rliable 1.2.0 draws its resamples from NumPy's global generator (`np.random.choice` in
`update_indices`) and not from the `random_state` it is given, so each comparison seeds
that generator first: otherwise rliable's interval depends on which tests ran before it
in the same worker."""

import numpy as np
import pytest

from td3lab.report import stats

rliable = pytest.importorskip("rliable")
from rliable import library as rly  # noqa: E402
from rliable import metrics  # noqa: E402

REPS = 5_000


def scores(runs, tasks, seed):
    rng = np.random.default_rng(seed)
    return rng.normal(0, 1, (runs, tasks)) * rng.uniform(50, 150, tasks) + rng.uniform(
        -100, 300, tasks
    )


def rliable_interval(score_dict, func):
    state = np.random.get_state()
    np.random.seed(1)
    try:
        return rly.get_interval_estimates(score_dict, func, reps=REPS)
    finally:
        np.random.set_state(state)


@pytest.mark.parametrize("runs,tasks", [(5, 1), (10, 1), (7, 3)])
def test_iqm_and_its_stratified_bootstrap_interval_are_rliables(runs, tasks):
    x = scores(runs, tasks, runs + tasks)
    ours = stats.stratified_bootstrap_ci([x[:, j] for j in range(tasks)], reps=REPS)
    assert ours[0] == pytest.approx(metrics.aggregate_iqm(x), rel=1e-12)
    point, interval = rliable_interval({"x": x}, lambda s: np.array([metrics.aggregate_iqm(s)]))
    assert ours[0] == pytest.approx(float(point["x"][0]), rel=1e-12)
    lo, hi = interval["x"][:, 0]
    width = hi - lo
    assert width > 0
    assert ours[1] == pytest.approx(lo, abs=0.05 * width)
    assert ours[2] == pytest.approx(hi, abs=0.05 * width)


@pytest.mark.parametrize("shift", [0.0, 40.0, 200.0])
def test_probability_of_improvement_and_its_interval_are_rliables(shift):
    x, y = scores(6, 1, 3) + shift, scores(5, 1, 4)
    x[0, 0] = y[0, 0]  # a tie, which counts half
    ours = stats.probability_of_improvement_ci(x[:, 0], y[:, 0], reps=REPS)
    theirs = metrics.probability_of_improvement(x, y)
    assert ours[0] == pytest.approx(float(theirs), rel=1e-12)
    point, interval = rliable_interval({"xy": (x, y)}, metrics.probability_of_improvement)
    assert ours[0] == pytest.approx(float(point["xy"]), rel=1e-12)
    lo, hi = np.ravel(interval["xy"])
    # A resample's P(X > Y) lies on a lattice of 1/(2·n·m) = 1/60 (a tie counts half), so
    # its 2.5% and 97.5% points move by whole steps from one set of resamples to another.
    # Over 20 seeds of rliable's, the upper end at shift 200 took values from 0.55 to
    # 0.60, three steps apart: that is the Monte Carlo error allowed.
    step = 1.0 / (2 * x.shape[0] * y.shape[0])
    assert ours[1] == pytest.approx(lo, abs=3 * step)
    assert ours[2] == pytest.approx(hi, abs=3 * step)

"""The report's statistics against rliable (Agarwal et al., 2021), the field's reference
implementation, on the same scores: the point estimates exactly, the bootstrap intervals up
to their Monte Carlo error (the two draw different resamples)."""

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


# arch's bootstrap, under rliable, asks for a RandomState (the seed of its resamples).
pytestmark = pytest.mark.filterwarnings("ignore:random_state is deprecated:FutureWarning")


@pytest.mark.parametrize("runs,tasks", [(5, 1), (10, 1), (7, 3)])
def test_iqm_and_its_stratified_bootstrap_interval_are_rliables(runs, tasks):
    x = scores(runs, tasks, runs + tasks)
    ours = stats.stratified_bootstrap_ci([x[:, j] for j in range(tasks)], reps=REPS)
    assert ours[0] == pytest.approx(metrics.aggregate_iqm(x), rel=1e-12)
    point, interval = rly.get_interval_estimates(
        {"x": x},
        lambda s: np.array([metrics.aggregate_iqm(s)]),
        reps=REPS,
        random_state=np.random.RandomState(1),
    )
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
    point, interval = rly.get_interval_estimates(
        {"xy": (x, y)},
        metrics.probability_of_improvement,
        reps=REPS,
        random_state=np.random.RandomState(1),
    )
    assert ours[0] == pytest.approx(float(point["xy"]), rel=1e-12)
    lo, hi = np.ravel(interval["xy"])
    assert ours[1] == pytest.approx(lo, abs=0.03)
    assert ours[2] == pytest.approx(hi, abs=0.03)

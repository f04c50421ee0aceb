"""Real learning on Pendulum-v1 with small networks, bounded in steps, not seconds."""

import csv

import pytest
from conftest import PENDULUM_SMALL, evals

from td3lab.config import resolve
from td3lab.train.loop import Trainer


@pytest.mark.slow
def test_td3_learns_pendulum_within_15000_steps(tmp_path):
    cfg = resolve(algo="td3", env_id="Pendulum-v1", total_steps=15_000, sets=PENDULUM_SMALL)
    Trainer(cfg, tmp_path, progress=False).run()
    returns = evals(tmp_path)
    assert len(returns) == 3
    # A random policy scores about -1200 to -1500 here.
    assert returns[-1] > -400, returns


def test_ddpg_trains_without_error(tmp_path):
    cfg = resolve(
        algo="ddpg",
        env_id="Pendulum-v1",
        total_steps=3_000,
        sets=PENDULUM_SMALL + ["eval_every=1500", "log_every=500"],
    )
    Trainer(cfg, tmp_path, progress=False).run()
    with open(tmp_path / "train.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4
    assert all(float(r["critic_loss"]) >= 0 and r["actor_loss"] != "" for r in rows)
    assert len(evals(tmp_path)) == 2

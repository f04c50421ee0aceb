import csv

import pytest
import torch
from conftest import SMALL, run_cli

from td3lab.config import resolve
from td3lab.train.loop import Loop, Trainer


def rows(path):
    with open(path) as f:
        return [
            {k: v for k, v in r.items() if k not in ("wall_time", "updates_per_s")}
            for r in csv.DictReader(f)
        ]


def test_same_seed_same_run(tmp_path):
    # One run in a fresh process, the other in this one: two processes, two hash seeds,
    # and all that this process has computed before, must not move a row.
    outs = []
    for name, fresh in (("a", True), ("b", False)):
        out = tmp_path / name
        r = run_cli(
            "train",
            "--algo",
            "td3",
            "--env",
            "Pendulum-v1",
            "--seed",
            "3",
            "--total-steps",
            "1200",
            "--out",
            str(out),
            *SMALL,
            "--set",
            "eval_every=400",
            "--set",
            "eval_episodes=2",
            fresh=fresh,
        )
        assert r.returncode == 0, r.stderr
        outs.append(out)
    for f in ("episodes.csv", "evals.csv", "train.csv"):
        a, b = rows(outs[0] / f), rows(outs[1] / f)
        assert len(a) > 0 and a == b, f


def test_different_seed_different_run(tmp_path):
    sets = [s for s in SMALL if s != "--set"] + ["eval_every=400", "eval_episodes=2"]
    runs = []
    for seed in (0, 1):
        cfg = resolve(algo="td3", env_id="Pendulum-v1", seed=seed, total_steps=800, sets=sets)
        Trainer(cfg, tmp_path / str(seed), progress=False).run()
        runs.append(rows(tmp_path / str(seed) / "episodes.csv"))
    assert runs[0] != runs[1]


def test_training_on_pendulum_stores_no_terminal(tmp_path):
    # Pendulum only ever truncates: every stored transition must bootstrap.
    cfg = resolve(
        algo="td3",
        env_id="Pendulum-v1",
        total_steps=450,
        sets=[s for s in SMALL if s != "--set"] + ["eval_episodes=0"],
    )
    t = Trainer(cfg, tmp_path, progress=False)
    t.run()
    assert len(t.buffer) == 450 and float(t.buffer.terminated[:450].sum()) == 0.0
    assert len(rows(tmp_path / "episodes.csv")) == 2  # 200-step episodes


@pytest.mark.parametrize(
    "extra",
    [
        [],
        # SALE refreshes the encoder the policy acts through at a target update, which
        # here falls on critic-only updates too (every 5th of policy_delay 2)
        ["sale=true", "sale_hidden=[16,16]", "sale_dim=8", "target_update_every=5"],
    ],
    ids=["td3", "sale-target-updates-between-actor-updates"],
)
def test_collecting_ahead_is_the_same_run(tmp_path, monkeypatch, extra):
    # The step after a critic-only update is collected before that update runs: the run must
    # be the one a strictly ordered loop gives, row for row and weight for weight, across
    # evaluations, checkpoints and episode ends that fall on either step of a pair.
    sets = [s for s in SMALL if s != "--set"] + [
        "eval_every=301",
        "eval_episodes=2",
        "checkpoint_every=250",
        "log_every=25",
        *extra,
    ]
    ahead = []
    original = Loop._can_collect_ahead
    runs = []
    for in_order in (True, False):

        def counted(self, in_order=in_order):
            allowed = not in_order and original(self)  # in order: never collect ahead
            ahead.append(allowed)
            return allowed

        monkeypatch.setattr(Loop, "_can_collect_ahead", counted)
        cfg = resolve(algo="td3", env_id="Pendulum-v1", seed=4, total_steps=1001, sets=sets)
        out = tmp_path / str(in_order)
        t = Trainer(cfg, out, progress=False)
        t.run()
        files = {f: rows(out / f) for f in ("episodes.csv", "evals.csv", "train.csv")}
        weights = {
            f"{name}.{k}": v.clone()
            for name, net in t.agent.networks().items()
            for k, v in net.state_dict().items()
        }
        runs.append((files, weights, t.agent.updates))
    (files_a, weights_a, updates_a), (files_b, weights_b, updates_b) = runs
    assert updates_a == updates_b == 1001 - 100 + 1
    collected_ahead = sum(ahead[len(ahead) // 2 :])
    assert not any(ahead[: len(ahead) // 2]) and collected_ahead > 350
    for f in files_a:
        assert len(files_a[f]) > 0 and files_a[f] == files_b[f], f
    assert weights_a.keys() == weights_b.keys()
    for k in weights_a:
        assert torch.equal(weights_a[k], weights_b[k]), k

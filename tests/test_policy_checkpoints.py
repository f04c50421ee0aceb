"""TD7's policy checkpoints (docs/td7.md, "Policy checkpoints"): the assessment's
decisions on scripted returns, the loop's training at episode ends, evaluation by the
kept policy, exact resume mid-assessment, and what cannot combine with them."""

import argparse
import csv
import dataclasses
import signal

import numpy as np
import pytest
import torch

from td3lab.algo.agent import TD3Agent
from td3lab.algo.population import PopulationAgent
from td3lab.cli import main
from td3lab.config import resolve
from td3lab.errors import StateError, UsageError
from td3lab.runfolder import layout
from td3lab.sweep import jobs as sweep_jobs
from td3lab.sweep import plan as compare
from td3lab.train import loop as loop_module
from td3lab.train.assessment import NO_BEST, Assessment
from td3lab.train.evaluation import evaluate
from td3lab.train.loop import Interrupted, Trainer
from td3lab.train.policies import export_policy, load_agent, save_policy

TINY = [
    "network.hidden=[16]",
    "batch_size=16",
    "buffer_size=2000",
    "learning_starts=100",
    "log_every=50",
    "eval_every=400",
    "eval_episodes=1",
    "compile=false",
    "precision=fp32",
    "policy_checkpoints=true",
]


def config(*sets, total_steps=800, **fields):
    cfg = resolve(algo="td3", env_id="Pendulum-v1", seed=5, total_steps=total_steps,
                  sets=[*TINY, *sets])  # fmt: skip
    return dataclasses.replace(cfg, **fields)


class Kept:
    def __init__(self):
        self.n = 0

    def __call__(self):
        self.n += 1


def run_episodes(assessment, episodes, kept):
    """(updates to run, kept so far) after each (length, return), the updates run with
    `before_update` as the loop does."""
    out, updates = [], 0
    for length, ret in episodes:
        n = assessment.end_episode(length, ret, kept)
        for _ in range(n):
            assessment.before_update(updates)
            updates += 1
        out.append((n, kept.n))
    return out


# ---------------------------------------------------------------- the decisions
def test_early_phase_keeps_every_episode_at_least_as_good_as_the_best():
    a, kept = Assessment(config()), Kept()
    assert (a.max_eps, a.best_min_return) == (1, NO_BEST)
    assert run_episodes(a, [(3, 10.0)], kept) == [(3, 1)]
    assert a.best_min_return == 10.0
    assert run_episodes(a, [(4, 5.0)], kept) == [(4, 1)]  # 5 < 10: trains, keeps nothing
    assert a.best_min_return == 10.0
    assert run_episodes(a, [(5, 12.0)], kept) == [(5, 2)]
    assert a.best_min_return == 12.0
    assert (a.eps_since_update, a.steps_since_update, a.min_return) == (0, 0, 1e8)


def test_late_phase_assesses_up_to_max_eps_and_stops_early():
    cfg = config("checkpoint_episodes=3")
    a, kept = Assessment(cfg), Kept()
    a.best_min_return = 10.0
    # 11, 12, 10: assessed over all 3 (the tie keeps), then trained on all 3 lengths.
    assert run_episodes(a, [(2, 11.0), (3, 12.0), (4, 10.0)], kept) == [(0, 0), (0, 0), (9, 1)]
    assert a.best_min_return == 10.0
    # 11, 9: stopped at the 2nd, nothing kept, both trained.
    assert run_episodes(a, [(2, 11.0), (5, 9.0)], kept) == [(0, 1), (7, 1)]
    assert a.best_min_return == 10.0
    assert a.eps_since_update == 0


def test_the_switch_applies_before_the_update_after_switch_updates():
    cfg = config("checkpoint_switch_updates=5", "checkpoint_episodes_late=3",
                 "checkpoint_reset_weight=0.9")  # fmt: skip
    a, kept = Assessment(cfg), Kept()
    assert run_episodes(a, [(3, 10.0)], kept) == [(3, 1)]  # updates 1-3
    assert (a.max_eps, a.best_min_return) == (1, 10.0)
    updates, seen = 3, []
    n = a.end_episode(3, 20.0, kept)  # kept (best 20), updates 4-6
    for _ in range(n):
        a.before_update(updates)
        seen.append((updates, a.max_eps, a.best_min_return))
        updates += 1
    assert seen == [(3, 1, 20.0), (4, 1, 20.0), (5, 3, 18.0)]  # before update #6
    # A negative best rises (the reference's arithmetic, kept): -100 becomes -90.
    b = Assessment(cfg)
    b.best_min_return = -100.0
    b.before_update(5)
    assert b.best_min_return == pytest.approx(-90.0)
    b.before_update(6)  # once only
    assert b.best_min_return == pytest.approx(-90.0)


# ---------------------------------------------------------------- the loop
def test_the_loop_trains_once_per_step_at_episode_ends(tmp_path, monkeypatch):
    """No update before the first episode end past learning_starts (that episode is
    random and not assessed), then each collected step's update at its episode's end."""
    cfg = config("checkpoint_episodes=2", "eval_episodes=0", total_steps=1000)
    t = Trainer(cfg, tmp_path / "run", progress=False)
    at, actions = [], []

    def update(batch):
        at.append(t.step)
        t.agent.updates += 1

    real = t.exploration.action

    def action(step, policy, started=None):
        actions.append(started)
        return real(step, policy, started)

    monkeypatch.setattr(t.agent, "update", update)
    monkeypatch.setattr(t.exploration, "action", action)
    monkeypatch.setattr(t, "train_row", lambda step: None)
    t.run()
    # Episodes end at 200 (random: training starts), 400, 600 (2 assessed: kept, 400
    # updates), 800, 1000 (kept or stopped early at 800).
    assert min(at) >= 600
    assert actions[:200] == [False] * 200 and actions[200:] == [True] * 800
    assert at.count(600) == 400
    assert len(at) == 800 - 200 * t.assessment.eps_since_update
    assert t.assessment.started_at == 200


def test_evaluation_and_the_best_policy_use_the_kept_policy(tmp_path):
    cfg = config()
    agent = TD3Agent(cfg, 3, 1, torch.device("cpu"))
    obs = np.array([0.5, -0.2, 0.3], dtype=np.float32)
    first = evaluate(agent, cfg.env_id, [7], cfg.gamma)
    with torch.no_grad():
        for p in agent.actor.parameters():
            p.add_(0.5)
    assert not np.array_equal(agent.policy(obs), agent.eval_policy(obs))
    again = evaluate(agent, cfg.env_id, [7], cfg.gamma)
    np.testing.assert_array_equal(first.returns, again.returns)  # the kept policy's
    agent.keep_policy()
    np.testing.assert_array_equal(agent.policy(obs), agent.eval_policy(obs))
    kept = evaluate(agent, cfg.env_id, [7], cfg.gamma)
    assert kept.returns[0] != first.returns[0]
    # best.safetensors holds the kept policy as its actor; eval and export act with it.
    with torch.no_grad():
        for p in agent.actor.parameters():
            p.mul_(-1.0)
    path = tmp_path / "best.safetensors"
    save_policy(path, agent, cfg, {"step": 1, "return_mean": 0.0})
    _, loaded, _ = load_agent(path)
    np.testing.assert_array_equal(loaded.eval_policy(obs), agent.eval_policy(obs))
    np.testing.assert_array_equal(loaded.policy(obs), agent.eval_policy(obs))
    exported = export_policy(loaded, cfg, [-2.0], [2.0], tmp_path / "policy.safetensors")
    _, from_export, _ = load_agent(exported)
    np.testing.assert_allclose(from_export.policy(obs), agent.eval_policy(obs), rtol=1e-6)


def test_with_sale_files_keep_the_kept_policy_and_the_critics_own_encoder(tmp_path):
    """With SALE the kept policy reads the kept fixed encoder, while the online critics read
    the current one: eval's Q estimates from a checkpoint or a best policy are the critics'
    own (as in training's evaluations), and its actions and export are the kept policy's."""
    cfg = config("sale=true", "sale_dim=4", "sale_hidden=[8]", "network.hidden=[16,16]")
    trainer = Trainer(cfg, tmp_path / "run", progress=False)
    trainer.run()
    agent = trainer.agent
    kept, online = agent.kept["fixed_encoder"].state_dict(), agent.fixed_encoder.state_dict()
    assert any(not torch.equal(kept[k], online[k]) for k in kept)  # they differ by now
    obs = np.array([[0.5, -0.2, 0.3], [-0.9, 0.1, 1.5]], dtype=np.float32)
    obs_t, act_t = torch.as_tensor(obs), torch.tensor([[0.7], [-1.2]])
    best = tmp_path / "best.safetensors"
    save_policy(best, agent, cfg, {"step": 1, "return_mean": 0.0})
    for path in (layout.list_checkpoints(tmp_path / "run")[-1], best):
        _, loaded, _ = load_agent(path)
        torch.testing.assert_close(loaded.q_values(obs_t, act_t), agent.q_values(obs_t, act_t),
                                   rtol=0, atol=0)  # fmt: skip
        for o in obs:
            np.testing.assert_array_equal(loaded.eval_policy(o), agent.eval_policy(o))
        out = tmp_path / f"export-{path.stem}.safetensors"
        _, exported, _ = load_agent(export_policy(loaded, cfg, [-2.0], [2.0], out))
        for o in obs:
            np.testing.assert_allclose(exported.policy(o), agent.eval_policy(o), rtol=1e-5)


# ---------------------------------------------------------------- resume
def rows(path):
    with open(path) as f:
        return [{k: v for k, v in r.items() if k not in ("wall_time", "updates_per_s")}
                for r in csv.DictReader(f)]  # fmt: skip


def test_resume_mid_assessment_is_exact(tmp_path, monkeypatch):
    """The checkpoint at step 500: one episode assessed (200 steps not trained yet) and
    100 of the next in progress. Cut back to it (as a SIGKILL after it leaves the run) and
    resumed, the run is the same; and so it is stopped by a signal at step 450."""
    cfg = config("checkpoint_episodes=2", "checkpoint_every=500", "keep_checkpoints=5")
    full = Trainer(cfg, tmp_path / "full", progress=False)
    full.run()
    cut = tmp_path / "cut"
    Trainer(cfg, cut, progress=False).run()
    for path in layout.list_checkpoints(cut)[1:]:
        path.unlink()
    resumed = Trainer.resume(cut, progress=False)
    assert resumed.step == 500
    a = resumed.assessment
    assert (a.eps_since_update, a.steps_since_update, a.training_started) == (1, 200, True)
    assert resumed.agent.updates == 0
    resumed.run()
    for f in ("episodes.csv", "evals.csv", "train.csv"):
        assert rows(tmp_path / "full" / f) == rows(cut / f), f
    assert full.assessment.state_dict() == resumed.assessment.state_dict()
    assert full.agent.updates == resumed.agent.updates >= 400
    for name, net in full.agent.networks().items():
        theirs = resumed.agent.networks()[name].state_dict()
        for key, value in net.state_dict().items():
            assert torch.equal(value, theirs[key]), f"{name}.{key}"
    # The kept policy is part of the checkpoint, and differs from the actor by then.
    assert "kept_actor" in full.agent.state_dict()
    kept, actor = full.agent.kept["actor"].state_dict(), full.agent.actor.state_dict()
    assert any(not torch.equal(kept[k], actor[k]) for k in kept)
    _, last, _ = load_agent(
        layout.list_checkpoints(tmp_path / "full")[-1]
    )  # eval --checkpoint last
    for name, value in last.eval_modules()["actor"].state_dict().items():
        assert torch.equal(value, kept[name]), name

    # Stopped by a signal at step 450 (mid-episode, mid-assessment), then resumed.
    stopped = tmp_path / "stopped"
    t = Trainer(cfg, stopped, progress=False)
    loops = []
    monkeypatch.setattr(loop_module, "catch_signals", lambda lp: loops.append(lp) or {})
    collect = t.collect

    def stop_at_450(policy):
        ended = collect(policy)
        if t.step == 450:
            loops[0].stop_signal = signal.SIGTERM
        return ended

    monkeypatch.setattr(t, "collect", stop_at_450)
    with pytest.raises(Interrupted):
        t.run()
    assert layout.checkpoint_step(layout.list_checkpoints(stopped)[-1].name) == 450
    monkeypatch.undo()
    resumed = Trainer.resume(stopped, progress=False)
    assert resumed.assessment.steps_since_update == 200
    resumed.run()
    for f in ("episodes.csv", "evals.csv", "train.csv"):
        assert rows(tmp_path / "full" / f) == rows(stopped / f), f
    for name, net in full.agent.networks().items():
        theirs = resumed.agent.networks()[name].state_dict()
        for key, value in net.state_dict().items():
            assert torch.equal(value, theirs[key]), f"{name}.{key}"


def stop_mid_batch(monkeypatch, t, stops):
    """Stop trainer `t` by a signal in the middle of a batch: after the n-th update made at
    step s, for each (s, n) of `stops` (at most one per run)."""
    loops = []
    monkeypatch.setattr(loop_module, "catch_signals", lambda lp: loops.append(lp) or {})
    update, made = t.agent.update, {}

    def counted(batch):
        update(batch)
        made[t.step] = made.get(t.step, 0) + 1
        if (t.step, made[t.step]) in stops:
            loops[0].stop_signal = signal.SIGINT

    monkeypatch.setattr(t.agent, "update", counted)


TD7_PARTS = ["network.hidden=[16, 16]", "sale=true", "sale_dim=8", "sale_hidden=[16]", "lap=true",
             "target_update_every=50", "target_value_clip=true"]  # fmt: skip


@pytest.mark.parametrize(
    ("stops", "parts"),
    [
        ([(400, 50)], []),  # the batch of 200 updates at step 400, its evaluation after it
        ([(400, 50), (400, 120)], []),  # and stopped again before the resumed run finished it
        ([(800, 1)], []),  # the run's last step: its final evaluation still to come
        ([(600, 77)], TD7_PARTS),  # with every part of TD7's update
    ],
)
def test_a_stop_in_the_middle_of_a_batch_is_seen_at_once_and_resumes_exactly(
    tmp_path, monkeypatch, stops, parts
):
    """A batch of TD7's updates at an episode's end may take minutes late in a run: a stop
    is seen after the update it arrives in, not at the batch's end (compare kills a run
    that has not stopped 30 s after its signal), and the resumed run makes the batch's
    remaining updates first, as if never stopped."""
    cfg = config("keep_checkpoints=5", *parts)
    full = Trainer(cfg, tmp_path / "full", progress=False)
    full.run()
    run, done = tmp_path / "stopped", 0
    t = Trainer(cfg, run, progress=False)
    for at, n in stops:
        stop_mid_batch(monkeypatch, t, {(at, n - done)})
        with pytest.raises(Interrupted):
            t.run()
        monkeypatch.undo()
        assert layout.checkpoint_step(layout.list_checkpoints(run)[-1].name) == at
        t = Trainer.resume(run, progress=False)
        assert t.assessment.pending == 200 - n
        due = at % cfg.eval_every == 0  # its evaluation still to come
        assert t.counters.evaluations == at // cfg.eval_every - due
        done = n
    t.close_logs()  # resumed as a user would, whose run may be cut short at its last step
    assert main(["train", "--resume", str(run), "--no-progress"]) == 0
    t = Trainer.resume(run, progress=False)  # its final checkpoint
    assert t.trained and layout.read_status(run).finished(cfg.total_steps)
    for f in ("episodes.csv", "evals.csv", "train.csv"):
        assert rows(tmp_path / "full" / f) == rows(run / f), f
    assert full.assessment.state_dict() == t.assessment.state_dict()
    assert full.agent.updates == t.agent.updates == 600
    for name, net in full.agent.networks().items():
        theirs = t.agent.networks()[name].state_dict()
        for key, value in net.state_dict().items():
            assert torch.equal(value, theirs[key]), f"{name}.{key}"


def test_a_run_cut_short_in_its_last_batch_extends_exactly(tmp_path, monkeypatch):
    """Stopped part-way through the batch at its end, step 600 (no multiple of eval_every,
    its final evaluation still to come), a run extends to 800 exactly: the run trained to
    800 from the start makes that batch and no evaluation at 600."""
    full = Trainer(config("keep_checkpoints=5"), tmp_path / "full", progress=False)
    full.run()
    run = tmp_path / "cut"
    t = Trainer(config("keep_checkpoints=5", total_steps=600), run, progress=False)
    stop_mid_batch(monkeypatch, t, {(600, 5)})
    with pytest.raises(Interrupted):
        t.run()
    monkeypatch.undo()
    assert main(["train", "--resume", str(run), "--total-steps", "800", "--no-progress"]) == 0
    for f in ("episodes.csv", "evals.csv", "train.csv"):
        assert rows(tmp_path / "full" / f) == rows(run / f), f
    t = Trainer.resume(run, progress=False)
    for name, net in full.agent.networks().items():
        theirs = t.agent.networks()[name].state_dict()
        for key, value in net.state_dict().items():
            assert torch.equal(value, theirs[key]), f"{name}.{key}"


def test_a_checkpoint_from_before_batches_could_stop_part_way_still_resumes(tmp_path):
    """A checkpoint written before `pending` was part of the assessment's state (the runs
    of December 2026) loads as one with no updates still to make."""
    cfg = config("checkpoint_episodes=2", "log_every=1000", total_steps=500)
    t = Trainer(cfg, tmp_path / "run", progress=False)
    t.run()
    state = t.state_dict()
    del state["assessment"]["pending"]
    fresh = Trainer(cfg, tmp_path / "other", progress=False)
    fresh.load_state_dict(state)
    assert fresh.assessment.pending == 0
    assert fresh.assessment.state_dict() == t.assessment.state_dict()


@pytest.mark.parametrize(
    ("key", "value", "says"),
    [
        ("steps_since_update", 100, "updates 0 should be 100"),  # the invariant
        ("steps_since_update", 0, "1 episodes of 0 steps"),
        ("eps_since_update", 2, "max_eps 2 with 2 episodes"),
        ("started_at", 300, "steps not trained yet"),
        ("started_at", 100, "training started at step 100"),  # not past learning_starts
        ("min_return", 1e8, "min_return"),
        ("training_started", 1, "training_started 1"),
        ("pending", 10, "10 updates still to make"),  # mid-assessment, not after one
        ("pending", -1, "-1 updates still to make"),
    ],
)
def test_inconsistent_assessment_is_refused_before_loading(tmp_path, key, value, says):
    # log_every: no train row, whose count would say it first
    cfg = config("checkpoint_episodes=2", "log_every=1000", total_steps=500)
    t = Trainer(cfg, tmp_path / "run", progress=False)
    t.run()
    state = t.state_dict()
    assert state["assessment"]["eps_since_update"] == 1
    state["assessment"][key] = value
    fresh = Trainer(cfg, tmp_path / "other", progress=False)
    with pytest.raises(StateError, match=says):
        fresh.load_state_dict(state)
    assert fresh.step == 0 and fresh.assessment.eps_since_update == 0
    # And updates that break the invariant (one made that the steps do not account for).
    state = t.state_dict()
    state["assessment"]["steps_since_update"] = 0
    state["assessment"]["eps_since_update"] = 0
    state["assessment"]["min_return"] = 1e8
    with pytest.raises(StateError, match="updates 0 should be 200"):
        fresh.load_state_dict(state)


# ---------------------------------------------------------------- what cannot combine
def test_policy_checkpoints_refuse_train_freq_and_populations(tmp_path, capsys):
    with pytest.raises(UsageError, match="train_freq must be 1"):
        config("train_freq=2")
    cfg = config()
    agents = [TD3Agent(dataclasses.replace(cfg, seed=s), 3, 1, torch.device("cpu"))
              for s in (0, 1)]  # fmt: skip
    with pytest.raises(ValueError, match="policy_checkpoints trains each run alone"):
        PopulationAgent(agents)
    args = argparse.Namespace(
        algos="td3", seeds="0,1", grid=[], sets=["policy_checkpoints=true"],
        env_id="Pendulum-v1", out=str(tmp_path / "cmp"), total_steps=3000, config=None,
        device=None, population="on", max_population=None,
    )  # fmt: skip
    runs = compare.plan(args)
    with pytest.raises(UsageError, match="--population on: policy_checkpoints trains each"):
        sweep_jobs.populations(runs, args)
    for mode in ("auto", "off"):
        args.population = mode
        assert [len(job) for job in sweep_jobs.populations(runs, args)] == [1, 1]
    # `train --resume A B` on such folders: one line, nothing written

    folders = []
    for s in (0, 1):
        folder = tmp_path / f"pc{s}"
        folder.mkdir()
        layout.write_config(folder, dataclasses.replace(cfg, seed=s).to_dict())
        folders.append(folder)
    assert main(["train", "--resume", *map(str, folders), "--no-progress"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "cannot train as one population: policy_checkpoints trains each run alone" in line
    assert [sorted(p.name for p in f.iterdir()) for f in folders] == [["config.json"]] * 2

"""Every precision/compile mode computes the same update as fp32 eager, learns, and is
deterministic. Tolerances (docs/speed.md): on a fixed batch and from the same weights, the
gradients (relative norm of the difference) and the losses and logged statistics agree with
fp32 eager to 1e-5 in fp32+compile, and to 10% (gradients) / 2% (losses) in bf16."""

import csv
import dataclasses

import numpy as np
import pytest
import torch
from conftest import PENDULUM_SMALL, evals, speed_modes

from td3lab import text
from td3lab.algo import fast, td3
from td3lab.algo.agent import TD3Agent
from td3lab.algo.fast import adam_minimize, adam_state, compiler_missing, resolve_precision
from td3lab.algo.td3 import Batch
from td3lab.config import Config, resolve
from td3lab.runfolder import checkpoint as ckpt
from td3lab.runfolder import layout
from td3lab.train.loop import Trainer
from td3lab.train.policies import save_policy

OBS, ACT, B = 24, 4, 64
DEFAULT = (resolve_precision(Config().precision, torch.device("cpu")), Config().compile)
OTHER_MODES = [m for m in speed_modes() if m != DEFAULT]
# Where the CPU has no bfloat16 units, bf16 is emulated, ~20x slower than fp32 (auto never
# picks it there): the learning tests skip it, the fixed-batch and determinism tests do not.
NATIVE_BF16 = fast.native_bf16(torch.device("cpu"))
LEARNING_MODES = [
    pytest.param(m, marks=pytest.mark.skipif(m[0] == "bf16" and not NATIVE_BF16,
                                             reason="bf16 is emulated on this CPU"))
    for m in OTHER_MODES
]  # fmt: skip
# 15,000 steps of learning, per arithmetic: the compiled modes but the default (which
# tests/test_learning.py runs). An eager mode learns no differently: every mode computes
# fp32 eager's update to its tolerance (below), and tests/test_golden.py pins fp32 eager's
# rows exactly, so its own 15,000 steps would test nothing more, at a minute each.
LEARNING_COMPILED_MODES = [p for p in LEARNING_MODES if p.values[0][1]]
COMPILER = compiler_missing(torch.device("cpu")) is None  # else compile=true runs eagerly
# relative tolerance on gradients (Adam's first moments) and on logged statistics
TOLERANCE = {"fp32": (1e-5, 1e-5), "bf16": (0.10, 0.02)}


def mode_id(mode):
    return f"{mode[0]}-{'compile' if mode[1] else 'eager'}"


def mode_sets(mode):
    return [f"precision='{mode[0]}'", f"compile={'true' if mode[1] else 'false'}"]


def make_agent(preset, mode, *sets):
    cfg = resolve(algo=preset, sets=["network.hidden=[64,48]", *mode_sets(mode), *sets])
    torch.manual_seed(0)
    return TD3Agent(cfg, OBS, ACT, torch.device("cpu"))


def fixed_batch(seed=0):
    g = torch.Generator().manual_seed(seed)
    return Batch(
        torch.randn(B, OBS, generator=g),
        torch.rand(B, ACT, generator=g) * 2 - 1,
        torch.randn(B, generator=g),
        torch.randn(B, OBS, generator=g),
        (torch.rand(B, generator=g) < 0.1).float(),
    )


def relative(tensors, reference):
    diff = torch.cat([(a - b).flatten() for a, b in zip(tensors, reference, strict=True)])
    ref = torch.cat([b.flatten() for b in reference])
    return float(diff.norm() / ref.norm())


def actor_grads(agent, obs):
    """The actor loss's gradients at the agent's precision, and the loss."""
    with fast.autocast(agent.precision, agent.device):
        loss = td3.actor_loss(agent.nets, obs)
    return torch.autograd.grad(loss, list(agent.actor.parameters())), loss.detach()


def moments(optimizer):
    return [optimizer.state[p]["exp_avg"] for p in optimizer.param_groups[0]["params"]]


@pytest.mark.parametrize("mode", [m for m in speed_modes() if m != ("fp32", False)], ids=mode_id)
@pytest.mark.parametrize("preset", ["ddpg", "td3", "td3-new-layers"])
def test_every_mode_computes_the_fp32_eager_update(preset, mode):
    grad_tol, stat_tol = TOLERANCE[mode[0]]
    ref, other = make_agent(preset, ("fp32", False)), make_agent(preset, mode)
    # The actor's gradient from the same weights, at this precision (eagerly).
    (g_ref, loss_ref), (g_other, loss_other) = (
        actor_grads(a, fixed_batch().obs) for a in (ref, other)
    )
    assert relative(g_other, g_ref) < grad_tol
    assert abs(loss_other - loss_ref) <= stat_tol * abs(loss_ref)
    # The first update: Adam's first moment is then 0.1 × the critics' gradient.
    for a in (ref, other):
        a.update(fixed_batch())
    assert other.compiled == (mode[1] and COMPILER)
    assert relative(moments(other.critic_optimizer), moments(ref.critic_optimizer)) < grad_tol
    # The update's other form, with the actor step, from the same weights: the actor's
    # moments too. The critics barely move here (critic_lr 1e-12), so that the actor's gradient
    # is taken through the same critic: with batch norm, the critics' hidden biases get
    # numerically zero gradients, which Adam turns into ±lr steps of rounding-noise sign.
    full = ("policy_delay=1", "critic_lr=1e-12")
    full_ref, full_other = (make_agent(preset, m, *full) for m in (("fp32", False), mode))
    for a in (full_ref, full_other):
        a.update(fixed_batch())
    for name in ("actor_optimizer", "critic_optimizer"):
        ours, theirs = getattr(full_other, name), getattr(full_ref, name)
        assert relative(moments(ours), moments(theirs)) < grad_tol, name
    r, o = ref.stats.read(ref.cfg.n_critics), other.stats.read(ref.cfg.n_critics)
    for key, value in r.items():
        if value is not None:
            assert abs(o[key] - value) <= stat_tol * abs(value) + 1e-6, key
    # More updates: no weight moves by more than lr per Adam step (a wrong update shows here;
    # exact agreement does not follow, since Adam's first steps are about lr × sign(gradient)).
    for k in range(1, 4):
        for a in (ref, other):
            a.update(fixed_batch(k))
    steps = ref.updates
    assert other.actor_updates == ref.actor_updates >= 2
    for name, net in ref.networks().items():
        for x, y in zip(net.parameters(), other.networks()[name].parameters(), strict=True):
            assert torch.isfinite(y).all()
            assert (x - y).abs().max() <= 2 * steps * 1e-3 + 1e-6, name


@pytest.mark.parametrize("mode", speed_modes(), ids=mode_id)
@pytest.mark.parametrize("preset", ["ddpg", "td3", "td3-new-layers"])
def test_numpy_policy_is_the_actor_after_every_kind_of_write(tmp_path, preset, mode):
    """`policy` reads the actor's memory through NumPy views, built once: they must follow
    the update (compiled or not), the batch-norm statistics, and a checkpoint load."""
    # policy_delay=1: each of the updates below writes the actor (a critics-only update
    # writes nothing the policy reads), through one compiled stage, not two.
    agent = make_agent(preset, mode, "policy_delay=1")
    obs = fixed_batch(5).obs

    def assert_policy_is_actor():
        for o in obs[:4]:
            expected = agent.act(o.unsqueeze(0))[0].numpy()
            np.testing.assert_allclose(agent.policy(o.numpy()), expected, rtol=0, atol=2e-6)

    assert_policy_is_actor()
    before = agent.policy(obs[0].numpy())
    for k in range(4):
        agent.update(fixed_batch(k))
    assert not np.allclose(agent.policy(obs[0].numpy()), before)
    assert_policy_is_actor()
    other = make_agent(preset, mode, "policy_delay=1", "seed=7")
    path = tmp_path / "policy.safetensors"
    save_policy(path, other, other.cfg, {})
    agent.load_state_dict(ckpt.read_state(ckpt.read(path))["agent"], ("actor", "critics"))
    np.testing.assert_allclose(
        agent.policy(obs[0].numpy()), other.policy(obs[0].numpy()), rtol=0, atol=2e-6
    )
    assert_policy_is_actor()


def test_adam_in_the_graph_is_torch_adam_over_100_steps():
    """The Adam that compiled stages run (written out, on autograd's gradients) against
    torch.optim.Adam's own step, eagerly, on the same losses."""
    torch.manual_seed(0)
    params = [torch.nn.Parameter(torch.randn(3, 5)), torch.nn.Parameter(torch.randn(5))]
    twins = [torch.nn.Parameter(p.detach().clone()) for p in params]
    ours, torchs = torch.optim.Adam(params, lr=0.01), torch.optim.Adam(twins, lr=0.01, fused=True)
    targets = [[torch.randn_like(p) for p in params] for _ in range(100)]
    start = [p.detach().clone() for p in params]

    def loss(ps, target):
        return sum(((p - t) ** 2 * (1 + p.abs())).sum() for p, t in zip(ps, target, strict=True))

    for target in targets:
        adam_minimize(adam_state(ours))(loss(params, target))
        td3.minimize_with(torchs)(loss(twins, target))
    for a, b in zip(params, twins, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert all((a - s).abs().max() > 0.1 for a, s in zip(params, start, strict=True))
    assert ours.state_dict()["state"].keys() == torchs.state_dict()["state"].keys()
    for s, t in zip(ours.state.values(), torchs.state.values(), strict=True):
        assert float(s["step"]) == float(t["step"]) == 100
        for key in ("exp_avg", "exp_avg_sq"):
            torch.testing.assert_close(s[key], t[key], rtol=1e-5, atol=1e-7)


def test_compile_flag_off_means_eager():
    a = make_agent("td3", ("fp32", False))
    assert not a.compiled and a.compile_seconds == 0.0


def test_no_compiler_falls_back_with_one_warning_line(monkeypatch, capfd):
    monkeypatch.setattr(fast, "compiler_missing", lambda device: "no C++ compiler")
    monkeypatch.setattr(text, "_warned", set())
    a = make_agent("td3", ("fp32", True))
    a.update(fixed_batch())
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("td3lab: warning:") and "eager" in err[0]
    assert not a.compiled and a.updates == 1


def test_a_failing_compile_falls_back_to_the_eager_update(monkeypatch, capfd):
    def broken(fn, **kwargs):
        def call(*args):
            raise RuntimeError("InvalidCxxCompiler: no working C++ compiler found")

        return call

    monkeypatch.setattr(torch, "compile", broken)
    monkeypatch.setattr(text, "_warned", set())
    a, ref = make_agent("td3", ("fp32", True)), make_agent("td3", ("fp32", False))
    for k in range(2):
        a.update(fixed_batch(k))
        ref.update(fixed_batch(k))
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "torch.compile failed" in err[0]
    assert not a.compiled
    for x, y in zip(a.actor.parameters(), ref.actor.parameters(), strict=True):
        assert torch.equal(x, y)


@pytest.mark.skipif(not COMPILER, reason="no C++ compiler: compile=true runs eagerly")
def test_compiled_agents_in_one_process_each_run_their_own_graph():
    """The compiled update keeps no guards on an agent's modules (compile_options), so
    agents whose tensors all have the same shapes but whose networks compute differently
    must still never run each other's graphs; and a batch of another size compiles anew."""
    variants = [(), ("network.activation='leaky_relu'", "network.leaky_relu_slope=0.5")]
    compiled = [make_agent("td3", ("fp32", True), "policy_delay=1", *v) for v in variants]
    eager = [make_agent("td3", ("fp32", False), "policy_delay=1", *v) for v in variants]
    smaller = Batch(*(t[: B // 2] for t in fixed_batch(3)))
    for batch in (fixed_batch(0), fixed_batch(1), smaller, fixed_batch(2)):
        for a in compiled + eager:
            a.update(batch)
    assert all(a.compiled for a in compiled)
    for ours, ref in zip(compiled, eager, strict=True):
        for name, net in ref.networks().items():
            theirs = list(net.parameters())
            assert relative(list(ours.networks()[name].parameters()), theirs) < 1e-5, name
    # The two networks have moved apart, so the comparison above could tell them apart.
    assert relative(list(eager[1].actor.parameters()), list(eager[0].actor.parameters())) > 1e-3


# ---------------------------------------------------------------- learning in each mode
@pytest.mark.slow
@pytest.mark.parametrize("mode", LEARNING_COMPILED_MODES, ids=mode_id)
def test_td3_learns_pendulum_in_every_compiled_mode(tmp_path, mode):
    # tests/test_learning.py runs the default mode; this is the same test in the others.
    cfg = resolve(
        algo="td3",
        env_id="Pendulum-v1",
        total_steps=15_000,
        sets=PENDULUM_SMALL + mode_sets(mode),
    )
    t = Trainer(cfg, tmp_path, progress=False)
    t.run()
    assert t.agent.compiled == (mode[1] and COMPILER)
    returns = evals(tmp_path)
    assert len(returns) == 3
    assert returns[-1] > -400, returns


@pytest.mark.parametrize("mode", LEARNING_MODES, ids=mode_id)
def test_ddpg_and_batch_norm_train_in_every_mode(tmp_path, mode):
    for algo in ("ddpg", "td3-new-layers"):
        cfg = resolve(
            algo=algo,
            env_id="Pendulum-v1",
            total_steps=1_500,
            sets=PENDULUM_SMALL + mode_sets(mode) + ["eval_every=1500", "log_every=250"],
        )
        Trainer(cfg, tmp_path / algo, progress=False).run()
        with open(tmp_path / algo / "train.csv") as f:
            rows = list(csv.DictReader(f))
        assert len(rows) == 2
        assert all(np.isfinite(float(r["critic_loss"])) and r["actor_loss"] != "" for r in rows)


# ---------------------------------------------------------------- determinism in each mode
TINY = [
    "network.hidden=[32,32]",
    "learning_starts=100",
    "buffer_size=5000",
    "batch_size=32",
    "log_every=50",
    "eval_every=300",
    "eval_episodes=2",
]


def rows(path):
    with open(path) as f:
        return [
            {k: v for k, v in r.items() if k not in ("wall_time", "updates_per_s")}
            for r in csv.DictReader(f)
        ]


def assert_same_networks(a, b):
    for name, net in a.networks().items():
        theirs = b.networks()[name].state_dict()
        for key, value in net.state_dict().items():
            assert torch.equal(value, theirs[key]), f"{name}.{key}"


def tiny_run(out, mode, **fields):
    cfg = resolve(
        algo="td3", env_id="Pendulum-v1", seed=3, total_steps=600, sets=TINY + mode_sets(mode)
    )
    cfg = dataclasses.replace(cfg, **fields)
    t = Trainer(cfg, out, progress=False)
    t.run()
    return t


@pytest.mark.parametrize("mode", OTHER_MODES, ids=mode_id)
def test_same_seed_same_run_in_every_mode(tmp_path, mode):
    a, b = tiny_run(tmp_path / "a", mode), tiny_run(tmp_path / "b", mode)
    for f in ("episodes.csv", "evals.csv", "train.csv"):
        assert rows(tmp_path / "a" / f) == rows(tmp_path / "b" / f), f
    assert_same_networks(a.agent, b.agent)


def assert_resumes_exactly(tmp_path, mode, at, **fields):
    """A run cut back to its checkpoint at step `at` and resumed equals the uninterrupted run."""
    fields = {"keep_checkpoints": 5, **fields}
    full = tiny_run(tmp_path / "full", mode, **fields)
    cut = tmp_path / "cut"
    tiny_run(cut, mode, **fields)
    for path in layout.list_checkpoints(cut)[1:]:  # back to the first checkpoint
        path.unlink()
    resumed = Trainer.resume(cut, progress=False)
    assert resumed.step == at
    resumed.run()
    for f in ("episodes.csv", "evals.csv", "train.csv"):
        assert rows(tmp_path / "full" / f) == rows(cut / f), f
    assert_same_networks(full.agent, resumed.agent)
    return full


def test_resume_is_exact_in_the_default_mode(tmp_path):
    # bf16+compile where the CPU has bfloat16 units, the fastest mode there
    assert_resumes_exactly(tmp_path, DEFAULT, 250, checkpoint_every=250)


def test_train_freq_batches_updates_and_resumes_exactly(tmp_path):
    # train_freq K: K updates back to back every K steps; a checkpoint between two rounds
    # (252 is not a multiple of 8) resumes into the same run.
    full = assert_resumes_exactly(tmp_path, DEFAULT, 252, train_freq=8, checkpoint_every=252)
    assert full.agent.updates == (600 // 8 - 100 // 8) * 8
    assert [int(r["updates"]) for r in rows(tmp_path / "full" / "train.csv")] == [
        50 * i for i in range(1, full.agent.updates // 50 + 1)
    ]


def test_target_critics_draws_resume_exactly(tmp_path):
    # The draws of the target's critics come from the agent's generator, which the
    # checkpoint holds: a resumed run draws what the uninterrupted one drew.
    fields = {"n_critics": 3, "target_critics": 2, "checkpoint_every": 250}
    assert_resumes_exactly(tmp_path, ("fp32", False), 250, **fields)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("mode", speed_modes(), ids=mode_id)
def test_every_mode_runs_on_cuda(mode):
    cfg = resolve(algo="td3-new-layers", sets=["network.hidden=[64,48]", *mode_sets(mode)])
    a = TD3Agent(cfg, OBS, ACT, torch.device("cuda"))
    b = Batch(*(t.cuda() for t in fixed_batch()))
    for _ in range(3):
        a.update(b)
    assert all(p.is_cuda and torch.isfinite(p).all() for p in a.actor.parameters())
    assert np.isfinite(a.stats.read(2)["critic_loss"])


@pytest.mark.parametrize("mode", [m for m in speed_modes() if m != ("fp32", False)], ids=mode_id)
def test_every_mode_computes_the_target_over_the_drawn_critics(mode):
    """target_critics < n_critics in every mode: the same draws, and the fp32 eager update's
    critic statistics within the mode's tolerance, over updates whose draws differ."""
    _, stat_tol = TOLERANCE[mode[0]]
    sets = ("target_critics=1", "policy_delay=1")
    ref, other = make_agent("td3-3c", ("fp32", False), *sets), make_agent("td3-3c", mode, *sets)
    for k in range(3):
        for a in (ref, other):
            a.update(fixed_batch(k))
        assert torch.equal(ref.generator.get_state(), other.generator.get_state())
    assert other.compiled == (mode[1] and COMPILER)
    r, o = ref.stats.read(3), other.stats.read(3)
    for key in ("critic_loss", "q_mean", "actor_loss"):
        assert abs(o[key] - r[key]) <= stat_tol * abs(r[key]) + 1e-6, key

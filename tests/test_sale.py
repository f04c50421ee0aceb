"""SALE (Fujimoto et al., 2023, TD7's state-action representation): AvgL1Norm, the encoder,
the actor and critics that read its embeddings, the encoder's update and its fixed copies,
against the formulas written out and against a transcription of the reference's update
(sfujim/TD7, TD7.py), on every path that runs an update or acts."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from td3lab.algo import td3
from td3lab.algo.agent import TD3Agent
from td3lab.algo.networks import avg_l1_norm
from td3lab.algo.population import PopulationAgent
from td3lab.algo.td3 import Batch
from td3lab.config import resolve
from td3lab.errors import StateError, UsageError
from td3lab.runfolder import checkpoint as ckpt
from td3lab.train.policies import policy_networks, save_policy

OBS, ACT, B = 5, 2, 16
Z, H = 6, [8, 8]
SALE = [
    "sale=true",
    f"sale_dim={Z}",
    f"sale_hidden={H}",
    "network.hidden=[12,10,8]",
    "network.critic_activation='elu'",
    "compile=false",
    "precision='fp32'",
]


def make_agent(*sets, seed=0, algo="td3"):
    cfg = resolve(algo=algo, seed=seed, sets=[*SALE, *sets])
    torch.manual_seed(seed)
    return TD3Agent(cfg, OBS, ACT, torch.device("cpu"))


def batch(seed=0, b=B):
    g = torch.Generator().manual_seed(seed)
    return Batch(
        torch.randn(b, OBS, generator=g),
        torch.rand(b, ACT, generator=g) * 2 - 1,
        torch.randn(b, generator=g),
        torch.randn(b, OBS, generator=g),
        (torch.rand(b, generator=g) < 0.2).float(),
    )


def params(net):
    return [p.detach().clone() for p in net.parameters()]


def same(a, b):
    return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


# ---------------------------------------------------------------- the networks
def test_avg_l1_norm():
    x = torch.tensor([[1.0, -2.0, 3.0], [0.0, 0.0, 0.0]])
    out = avg_l1_norm(x)
    torch.testing.assert_close(out[0], torch.tensor([0.5, -1.0, 1.5]))
    assert torch.equal(out[1], torch.zeros(3))
    with torch.autocast("cpu", dtype=torch.bfloat16):  # the mean in float32
        assert avg_l1_norm(x.bfloat16()).dtype == torch.float32


def _set(mlp, weights):
    """Hand-set an EnsembleMLP's member 0: `weights` as (W [in, out], b [out]) per layer."""
    with torch.no_grad():
        for i, (w, b) in enumerate(weights):
            mlp.weights[i][0].copy_(torch.tensor(w))
            mlp.biases[i][0, 0].copy_(torch.tensor(b))


def test_forwards_equal_the_formulas_written_out():
    """Tiny hand-set weights: 1-d observations and actions, z of width 2, one hidden
    layer of 2 in the encoders, network.hidden [2, 2]."""
    cfg = resolve(
        algo="td3",
        sets=["sale=true", "sale_dim=2", "sale_hidden=[2]", "network.hidden=[2,2]",
              "n_critics=1", "network.critic_activation='elu'", "compile=false"],
    )  # fmt: skip
    agent = TD3Agent(cfg, 1, 1, torch.device("cpu"))
    enc, actor, critics = agent.fixed_encoder, agent.actor, agent.critics
    _set(enc.zs_net, [([[1.0, -1.0]], [0.0, 0.5]), ([[1.0, 2.0], [-1.0, 1.0]], [0.1, 0.0])])
    _set(enc.zsa_net, [([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]], [0.0, 0.0]),
                       ([[1.0, 0.0], [0.0, -1.0]], [0.0, 0.2])])  # fmt: skip
    # actor: l0 1->2, l1 (2+2)->2, l2 2->1
    _set(actor.net, [([[2.0, -1.0]], [0.0, 1.0]),
                     ([[1.0, 0.0], [0.0, 1.0], [0.5, 0.0], [0.0, -0.5]], [0.0, 0.0]),
                     ([[1.0], [-1.0]], [0.1])])  # fmt: skip
    # critic: q0 (1+1)->2, q1 (2+2+2)->2, q2 2->1
    _set(critics.net, [([[1.0, 0.0], [0.0, 1.0]], [0.0, 0.0]),
                       ([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0],
                         [-1.0, 0.0]], [0.0, 0.0]),
                       ([[1.0], [1.0]], [0.0])])  # fmt: skip
    s, a = 0.5, -0.4
    elu = lambda v: v if v > 0 else np.expm1(v)  # noqa: E731
    norm = lambda v: np.array(v) / np.abs(np.array(v)).mean()  # noqa: E731
    # z_s: h = elu([s, -s + 0.5]); z_s = norm(h W + b)
    h = [elu(s), elu(-s + 0.5)]
    zs = norm([h[0] - h[1] + 0.1, 2 * h[0] + h[1]])
    # z_sa: g = elu([zs0 + a, zs1 + a]); z_sa = [g0, -g1 + 0.2]
    g = [elu(zs[0] + a), elu(zs[1] + a)]
    zsa = np.array([g[0], -g[1] + 0.2])
    obs, act = torch.tensor([[s]]), torch.tensor([[a]])
    torch.testing.assert_close(enc.zs(obs)[0], torch.tensor(zs, dtype=torch.float32))
    torch.testing.assert_close(enc.zsa(enc.zs(obs), act)[0], torch.tensor(zsa).float())
    # actor: x = norm([2s, -s + 1]); u = relu(x + 0.5 zs0, x1 - 0.5 zs1); tanh(u0 - u1 + 0.1)
    x = norm([2 * s, -s + 1])
    u = np.maximum([x[0] + 0.5 * zs[0], x[1] - 0.5 * zs[1]], 0)
    mu = np.tanh(u[0] - u[1] + 0.1)
    torch.testing.assert_close(agent.act(obs)[0, 0], torch.tensor(mu).float())
    assert abs(agent.policy(np.array([s], dtype=np.float32))[0] - mu) < 1e-6
    # critic: x = norm([s, a]); v = elu([x0 + zsa0 + zs0 - zs1, x1 + zsa1 + zs0]); Q = v0 + v1
    x = norm([s, a])
    v = [elu(x[0] + zsa[0] + zs[0] - zs[1]), elu(x[1] + zsa[1] + zs[0])]
    torch.testing.assert_close(agent.q_values(obs, act)[0, 0], torch.tensor(v[0] + v[1]).float())


def test_sale_needs_layers_without_batch_norm():
    for item in ("network.batch_norm=true", "network.hidden=[32]"):
        with pytest.raises(UsageError, match="sale needs"):
            resolve("td3", None, ["sale=true", item])


# ---------------------------------------------------------------- the update
def test_one_update_moves_the_trained_encoder_only():
    agent = make_agent()  # policy_delay 2: the first update is the critics' alone
    before = {n: params(getattr(agent, n)) for n in agent.network_names}
    agent.update(batch())
    assert not same(params(agent.encoder), before["encoder"])
    assert same(params(agent.fixed_encoder), before["fixed_encoder"])
    assert same(params(agent.fixed_encoder_target), before["fixed_encoder_target"])
    assert not same(params(agent.critics), before["critics"])
    assert same(params(agent.actor), before["actor"])
    assert float(agent.encoder_optimizer.state[agent.encoder_optimizer.param_groups[0]
                 ["params"][0]]["step"]) == 1  # fmt: skip


def test_the_actor_loss_reaches_the_actor_alone():
    agent = make_agent()
    loss = td3.actor_loss(agent.nets, batch().obs)
    loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in agent.actor.parameters())
    for name in ("critics", "encoder", "fixed_encoder", "fixed_encoder_target"):
        assert all(p.grad is None for p in getattr(agent, name).parameters()), name


def test_a_target_update_refreshes_the_fixed_encoders():
    agent = make_agent("policy_delay=1")  # every update updates the targets
    agent.update(batch(0))
    agent.update(batch(1))
    old_fixed, e_before = params(agent.fixed_encoder), params(agent.encoder)
    agent.update(batch(2))
    assert not same(params(agent.encoder), e_before)
    assert same(params(agent.fixed_encoder_target), old_fixed)
    assert same(params(agent.fixed_encoder), params(agent.encoder))


class RefEncoder(nn.Module):
    def __init__(self, s, a, z, h):
        super().__init__()
        self.zs1, self.zs2, self.zs3 = nn.Linear(s, h), nn.Linear(h, h), nn.Linear(h, z)
        self.zsa1, self.zsa2, self.zsa3 = nn.Linear(z + a, h), nn.Linear(h, h), nn.Linear(h, z)

    def zs(self, state):
        zs = F.elu(self.zs1(state))
        zs = F.elu(self.zs2(zs))
        return avg_l1_norm(self.zs3(zs))

    def zsa(self, zs, action):
        zsa = F.elu(self.zsa1(torch.cat([zs, action], 1)))
        zsa = F.elu(self.zsa2(zsa))
        return self.zsa3(zsa)


class RefActor(nn.Module):
    def __init__(self, s, a, z, h):
        super().__init__()
        self.l0, self.l1 = nn.Linear(s, h), nn.Linear(z + h, h)
        self.l2, self.l3 = nn.Linear(h, h), nn.Linear(h, a)

    def forward(self, state, zs):
        a = avg_l1_norm(self.l0(state))
        a = torch.cat([a, zs], 1)
        a = F.relu(self.l1(a))
        a = F.relu(self.l2(a))
        return torch.tanh(self.l3(a))


class RefCritic(nn.Module):
    def __init__(self, s, a, z, h):
        super().__init__()
        self.q01, self.q1, self.q2, self.q3 = (
            nn.Linear(s + a, h), nn.Linear(2 * z + h, h), nn.Linear(h, h), nn.Linear(h, 1)
        )  # fmt: skip
        self.q02, self.q4, self.q5, self.q6 = (
            nn.Linear(s + a, h), nn.Linear(2 * z + h, h), nn.Linear(h, h), nn.Linear(h, 1)
        )  # fmt: skip

    def forward(self, state, action, zsa, zs):
        sa = torch.cat([state, action], 1)
        embeddings = torch.cat([zsa, zs], 1)
        q1 = avg_l1_norm(self.q01(sa))
        q1 = torch.cat([q1, embeddings], 1)
        q1 = self.q3(F.elu(self.q2(F.elu(self.q1(q1)))))
        q2 = avg_l1_norm(self.q02(sa))
        q2 = torch.cat([q2, embeddings], 1)
        q2 = self.q6(F.elu(self.q5(F.elu(self.q4(q2)))))
        return torch.cat([q1, q2], 1)


def _copy(linears, mlp, member=0):
    with torch.no_grad():
        for lin, w, b in zip(linears, mlp.weights, mlp.biases, strict=True):
            lin.weight.copy_(w[member].T)
            lin.bias.copy_(b[member, 0])


def test_one_update_is_the_references():
    """The reference's train() (TD7.py), transcribed with plain nn.Linear modules and
    td3lab's weights, with the parts SALE does not own as td3lab computes them: the MSE
    critic loss summed over the two critics (no LAP), no value clipping, the actor loss on
    Q_1 (actor_q "first"). Same smoothing noise; one full update (policy_delay 1)."""
    hd = 10
    agent = make_agent(
        f"network.hidden=[{hd},{hd},{hd}]", f"sale_hidden=[{hd},{hd}]",
        "policy_delay=1", "actor_lr=1e-3", "critic_lr=2e-3", "encoder_lr=5e-4",
    )  # fmt: skip
    cfg = agent.cfg
    # A new agent's three encoders, and each network and its target, are equal: set them
    # apart, or feeding the target from the wrong encoder would pass unseen.
    g = torch.Generator().manual_seed(7)
    with torch.no_grad():
        for mlp in (agent.fixed_encoder.zs_net, agent.fixed_encoder.zsa_net,
                    agent.fixed_encoder_target.zs_net, agent.fixed_encoder_target.zsa_net,
                    agent.actor_target.net, agent.critics_target.net):  # fmt: skip
            for t in (*mlp.weights, *mlp.biases):
                t.add_(0.1 * torch.randn(t.shape, generator=g))
    enc, fixed, fixed_t = (RefEncoder(OBS, ACT, Z, hd) for _ in range(3))
    actor, actor_t = RefActor(OBS, ACT, Z, hd), RefActor(OBS, ACT, Z, hd)
    critic, critic_t = RefCritic(OBS, ACT, Z, hd), RefCritic(OBS, ACT, Z, hd)
    for ref, ours in ((enc, agent.encoder), (fixed, agent.fixed_encoder),
                      (fixed_t, agent.fixed_encoder_target)):  # fmt: skip
        _copy([ref.zs1, ref.zs2, ref.zs3], ours.zs_net)
        _copy([ref.zsa1, ref.zsa2, ref.zsa3], ours.zsa_net)
    for ref, ours in ((actor, agent.actor), (actor_t, agent.actor_target)):
        _copy([ref.l0, ref.l1, ref.l2, ref.l3], ours.net)
    for ref, ours in ((critic, agent.critics), (critic_t, agent.critics_target)):
        _copy([ref.q01, ref.q1, ref.q2, ref.q3], ours.net, 0)
        _copy([ref.q02, ref.q4, ref.q5, ref.q6], ours.net, 1)
    enc_opt = torch.optim.Adam(enc.parameters(), lr=cfg.encoder_lr)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=cfg.critic_lr)
    actor_opt = torch.optim.Adam(actor.parameters(), lr=cfg.actor_lr)

    b = batch(3)
    g = torch.Generator().set_state(agent.generator.get_state())
    eps = torch.randn((B, ACT), generator=g)  # the agent's smoothing draws
    state, action, next_state = b.obs, b.actions, b.next_obs
    reward, not_done = b.rewards[:, None], 1.0 - b.terminated[:, None]

    # Update Encoder
    with torch.no_grad():
        next_zs = enc.zs(next_state)
    encoder_loss = F.mse_loss(enc.zsa(enc.zs(state), action), next_zs)
    enc_opt.zero_grad()
    encoder_loss.backward()
    enc_opt.step()
    # Update Critic
    with torch.no_grad():
        fixed_target_zs = fixed_t.zs(next_state)
        noise = (eps * cfg.target_policy_noise).clamp(-cfg.target_noise_clip,
                                                      cfg.target_noise_clip)  # fmt: skip
        next_action = (actor_t(next_state, fixed_target_zs) + noise).clamp(-1, 1)
        fixed_target_zsa = fixed_t.zsa(fixed_target_zs, next_action)
        q_target = critic_t(next_state, next_action, fixed_target_zsa, fixed_target_zs)
        q_target = reward + not_done * cfg.gamma * q_target.min(1, keepdim=True)[0]
        fixed_zs = fixed.zs(state)
        fixed_zsa = fixed.zsa(fixed_zs, action)
    q = critic(state, action, fixed_zsa, fixed_zs)
    critic_loss = ((q - q_target) ** 2).mean(0).sum()
    critic_opt.zero_grad()
    critic_loss.backward()
    critic_opt.step()
    # Update Actor
    pi = actor(state, fixed_zs)
    fixed_zsa = fixed.zsa(fixed_zs, pi)
    actor_loss = -critic(state, pi, fixed_zsa, fixed_zs)[:, 0].mean()
    actor_opt.zero_grad()
    actor_loss.backward()
    actor_opt.step()

    ours_encoder_loss = td3.encoder_loss(agent.encoder, state, action, next_state)
    agent.update(b)
    sums = agent.stats.sums
    torch.testing.assert_close(ours_encoder_loss, encoder_loss.detach())
    torch.testing.assert_close(sums[0].float(), critic_loss.detach())
    torch.testing.assert_close(sums[3].float(), actor_loss.detach())
    torch.testing.assert_close(sums[4].float(), encoder_loss.detach())  # train.csv's
    # and the weights each step left
    tol = {"atol": 1e-6, "rtol": 1e-5}
    for ref_lin, w, bias in zip([enc.zs1, enc.zs2, enc.zs3], agent.encoder.zs_net.weights,
                                agent.encoder.zs_net.biases, strict=True):  # fmt: skip
        torch.testing.assert_close(w[0].T, ref_lin.weight.detach(), **tol)
        torch.testing.assert_close(bias[0, 0], ref_lin.bias.detach(), **tol)
    for ref_lin, w in zip([actor.l0, actor.l1, actor.l2, actor.l3], agent.actor.net.weights,
                          strict=True):  # fmt: skip
        torch.testing.assert_close(w[0].T, ref_lin.weight.detach(), **tol)
    for ref_lin, w in zip([critic.q02, critic.q4, critic.q5, critic.q6],
                          agent.critics.net.weights, strict=True):  # fmt: skip
        torch.testing.assert_close(w[1].T, ref_lin.weight.detach(), **tol)


# ---------------------------------------------------------------- populations
MEMBERS = [(0, 1e-3, 0.005), (1, 3e-4, 0.01), (2, 2e-3, 0.05)]


def make_members(*sets, mode=("fp32", False), members=MEMBERS):
    return [
        make_agent(
            f"actor_lr={lr}", f"critic_lr={2 * lr}", f"encoder_lr={3 * lr}", f"tau={tau}",
            f"precision='{mode[0]}'", f"compile={'true' if mode[1] else 'false'}", *sets,
            seed=seed,
        )
        for seed, lr, tau in members
    ]  # fmt: skip


def stacked(bs):
    return Batch(*(torch.stack(f) for f in zip(*bs, strict=True)))


def test_a_population_of_3_is_3_separate_agents():
    solo, members = make_members(), make_members()
    pop = PopulationAgent(members)
    for u in range(4):  # two target updates (policy_delay 2): two encoder refreshes
        bs = [batch(10 * u + i) for i in range(3)]
        for agent, b in zip(solo, bs, strict=True):
            agent.update(b)
        pop.update(stacked(bs))
    obs = np.random.default_rng(0).normal(size=(3, 4, OBS)).astype(np.float32)
    actions = pop.policy(obs)
    for i, (alone, member) in enumerate(zip(solo, members, strict=True)):
        pop.write_member(i)
        a, m = alone.state_dict(), member.state_dict()
        for name in alone.network_names:
            for key, t in a[name].items():
                torch.testing.assert_close(m[name][key], t, atol=1e-5, rtol=0, msg=f"{name} {key}")
        for key, s in a["encoder_optimizer"].items():
            if key != "param_groups":
                assert torch.equal(m["encoder_optimizer"][key]["step"], s["step"])
                torch.testing.assert_close(m["encoder_optimizer"][key]["exp_avg"], s["exp_avg"],
                                           atol=1e-6, rtol=0)  # fmt: skip
        # The member's state is a valid single agent's state, loadable by a fresh agent.
        make_members(members=[MEMBERS[i]])[0].load_state_dict(m)
        seed, lr, tau = MEMBERS[i]
        other = make_agent(f"actor_lr={lr}", f"critic_lr={2 * lr}", f"tau={tau}", seed=seed)
        with pytest.raises(StateError, match="encoder_optimizer lr"):  # another encoder_lr
            other.load_state_dict(m)
        for e in range(4):
            np.testing.assert_allclose(actions[i, e], alone.policy(obs[i, e]), atol=1e-5)


# ---------------------------------------------------------------- other modes
MODES = [("fp32", True), ("bf16", False), ("bf16", True)]
TOLERANCE = {"fp32": (1e-5, 1e-5), "bf16": (0.10, 0.02)}


def moments(optimizer):
    return [optimizer.state[p]["exp_avg"] for p in optimizer.param_groups[0]["params"]]


def relative(tensors, reference):
    diff = torch.cat([(a - b).flatten() for a, b in zip(tensors, reference, strict=True)])
    return float(diff.norm() / torch.cat([b.flatten() for b in reference]).norm())


@pytest.mark.parametrize("mode", MODES, ids=lambda m: f"{m[0]}-{'compile' if m[1] else 'eager'}")
def test_every_mode_computes_the_fp32_eager_sale_update(mode):
    """As test_speed_modes' test: Adam's first moments after one update (the critics' and
    encoder's stage, then the full stage) against fp32 eager's, from the same weights."""
    grad_tol, stat_tol = TOLERANCE[mode[0]]
    sets = [f"precision='{mode[0]}'", f"compile={'true' if mode[1] else 'false'}"]
    for extra in ([], ["policy_delay=1", "critic_lr=1e-12"]):
        ref, other = make_agent(*extra), make_agent(*sets, *extra)
        for a in (ref, other):
            a.update(batch(4, b=64))
        assert other.compiled == mode[1]
        names = ["encoder_optimizer", "critic_optimizer"] + (["actor_optimizer"] if extra else [])
        for name in names:
            ours, theirs = moments(getattr(other, name)), moments(getattr(ref, name))
            assert relative(ours, theirs) < grad_tol, (name, extra)
        r, o = ref.stats.read(2), other.stats.read(2)
        for key, value in r.items():
            if value is not None:
                assert abs(o[key] - value) <= stat_tol * abs(value) + 1e-6, key
        for name in ("fixed_encoder", "fixed_encoder_target"):
            for x, y in zip(getattr(ref, name).parameters(), getattr(other, name).parameters(),
                            strict=True):  # fmt: skip
                assert (x - y).abs().max() <= 2e-3 + 1e-6, name
        obs = batch(5).obs
        for o in obs[:3]:
            np.testing.assert_allclose(other.policy(o.numpy()), other.act(o[None])[0].numpy(),
                                       atol=2e-6)  # fmt: skip


def test_compiled_population_equals_eager():
    eager = PopulationAgent(make_members())
    compiled = PopulationAgent(make_members(mode=("fp32", True)))
    assert compiled.compiled
    # 4 updates: those after the refresh at update 2 read the new fixed encoders, which the
    # refresh writes outside the graphs (in place)
    for u in range(4):
        b = stacked([batch(10 * u + i) for i in range(3)])
        eager.update(b)
        compiled.update(b)
    for name, net in eager.networks().items():
        theirs = compiled.networks()[name].state_dict()
        for key, t in net.state_dict().items():
            torch.testing.assert_close(theirs[key], t, atol=1e-5, rtol=0, msg=f"{name} {key}")
    torch.testing.assert_close(eager.sums, compiled.sums, rtol=1e-5, atol=1e-7)


# ---------------------------------------------------------------- files and runs
def test_a_saved_policy_acts_as_the_agent(tmp_path):
    agent = make_agent("policy_delay=1")
    for u in range(3):
        agent.update(batch(u))
    path = tmp_path / "policy.safetensors"
    save_policy(path, agent, agent.cfg, {})
    names = policy_networks(agent.cfg)
    assert "fixed_encoder" in names
    other = make_agent(seed=5)
    other.load_state_dict(ckpt.read_state(ckpt.read(path))["agent"], names)
    whole = make_agent("policy_delay=1", seed=6)
    whole.load_state_dict(agent.state_dict())
    obs = batch(9).obs
    for a in (other, whole):
        torch.testing.assert_close(a.act(obs), agent.act(obs), rtol=0, atol=0)
        for o in obs[:3]:
            np.testing.assert_array_equal(a.policy(o.numpy()), agent.policy(o.numpy()))
    # The fixed encoder is part of a policy file: without it the file is refused.
    state = ckpt.read_state(ckpt.read(path))["agent"]
    del state["fixed_encoder"]
    with pytest.raises(StateError, match="parts"):
        other.load_state_dict(state, names)


TINY = [
    *[s for s in SALE if not s.startswith(("compile", "precision"))],
    "network.hidden=[32,32,32]",
    "learning_starts=100",
    "buffer_size=5000",
    "batch_size=32",
    "log_every=50",
    "eval_every=300",
    "eval_episodes=2",
    "keep_checkpoints=5",
    "checkpoint_every=250",
]


def tiny_run(out, *sets):
    from td3lab.train.loop import Trainer

    cfg = resolve(algo="td3", env_id="Pendulum-v1", seed=3, total_steps=600,
                  sets=[*TINY, "compile=false", "precision='fp32'", *sets])  # fmt: skip
    t = Trainer(cfg, out, progress=False)
    t.run()
    return t


def test_the_encoder_loss_is_logged_and_a_checkpoint_from_before_it_resumes(tmp_path):
    """train.csv's encoder_loss: SALE's loss, empty without SALE. A checkpoint written
    before the column (update statistics of 4 sums) resumes with every other value as
    an uninterrupted run's, and an empty encoder_loss in the row whose sum it lacked."""
    from test_hardening import rewrite
    from test_speed_modes import rows

    from td3lab.runfolder import layout
    from td3lab.train.loop import Trainer

    tiny_run(tmp_path / "full")
    full = rows(tmp_path / "full" / "train.csv")
    assert all(float(r["encoder_loss"]) > 0 for r in full)
    tiny_run(tmp_path / "plain", "sale=false")
    plain = rows(tmp_path / "plain" / "train.csv")
    assert plain and all(r["encoder_loss"] == "" for r in plain)

    cut = tmp_path / "cut"
    tiny_run(cut)
    first, *later = layout.list_checkpoints(cut)
    for path in later:
        path.unlink()

    def old_sums(t):
        t["agent/stats/sums"] = t["agent/stats/sums"][:4].clone()

    rewrite(first, tensors=old_sums)
    Trainer.resume(cut, progress=False).run()
    got = rows(cut / "train.csv")
    step = int(first.name[5:14])
    lacking = min(int(r["step"]) for r in got if int(r["step"]) > step)
    for g, w in zip(got, full, strict=True):
        assert g["encoder_loss"] == ("" if int(g["step"]) == lacking else w["encoder_loss"])
        assert {**g, "encoder_loss": ""} == {**w, "encoder_loss": ""}


def test_a_sale_run_resumes_exactly_and_its_files_and_export_act_as_it(tmp_path):
    from conftest import run_cli
    from test_speed_modes import assert_same_networks, rows

    from td3lab.runfolder import layout
    from td3lab.train.loop import Trainer
    from td3lab.train.policies import load_agent, policy_file

    full = tiny_run(tmp_path / "full")
    cut = tmp_path / "cut"
    tiny_run(cut)
    for path in layout.list_checkpoints(cut)[1:]:  # back to the first checkpoint
        path.unlink()
    resumed = Trainer.resume(cut, progress=False)
    assert resumed.step == 250
    resumed.run()
    for f in ("episodes.csv", "evals.csv", "train.csv"):
        assert rows(tmp_path / "full" / f) == rows(cut / f), f
    assert_same_networks(full.agent, resumed.agent)
    assert "fixed_encoder" in full.agent.networks()
    # The last checkpoint and the best policy act as the agent that wrote them would.
    _, last, _ = load_agent(policy_file(tmp_path / "full", "last"))
    obs = torch.randn(8, 3)
    torch.testing.assert_close(last.act(obs), full.agent.act(obs), rtol=0, atol=0)
    _, best, _ = load_agent(policy_file(tmp_path / "full", "best"))
    assert best.policy(obs[0].numpy()).shape == (1,)
    r = run_cli("eval", str(tmp_path / "full"), "--episodes", "1", "--json")
    assert r.returncode == 0, r.stderr
    # Export: the documented snippet and td3lab's loading of the file act as the agent.
    out = tmp_path / "policy.safetensors"
    r = run_cli("export", str(tmp_path / "full"), "--checkpoint", "last", "--out", str(out))
    assert r.returncode == 0, r.stderr
    expected = last.act(obs) * 2.0  # Pendulum's action bounds are ±2
    torch.testing.assert_close(documented_snippet(tmp_path)(obs), expected, rtol=1e-5, atol=1e-5)
    _, exported, _ = load_agent(out)
    torch.testing.assert_close(exported.act(obs), last.act(obs), rtol=0, atol=1e-6)
    np.testing.assert_allclose(exported.policy(obs[0].numpy()), last.policy(obs[0].numpy()),
                               atol=1e-6)  # fmt: skip
    r = run_cli("eval", str(out), "--episodes", "1", "--json")
    assert r.returncode == 0, r.stderr
    # A spec without its `sale` entry does not describe the file's tensors: refused.
    import json

    spec_path = out.with_suffix(".json")
    spec = json.loads(spec_path.read_text())
    del spec["sale"]
    spec_path.write_text(json.dumps(spec))
    with pytest.raises(UsageError, match="does not hold the tensors"):
        load_agent(out)


def documented_snippet(folder):
    """docs/checkpoints.md's loading code, run in `folder` as a user would paste it."""
    import os
    import re

    from conftest import ROOT

    doc = (ROOT / "docs" / "checkpoints.md").read_text()
    snippet = re.search(r"```python\n(.*?)```", doc, re.S).group(1)
    scope: dict = {}
    cwd = os.getcwd()
    os.chdir(folder)
    try:
        exec(snippet, scope)
    finally:
        os.chdir(cwd)
    return scope["act"]

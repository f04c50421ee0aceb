import dataclasses

import numpy as np
import pytest
import torch

from td3lab.algo.agent import TD3Agent
from td3lab.algo.td3 import Batch, soft_update, td_target
from td3lab.config import resolve
from td3lab.train.buffer import ReplayBuffer

OBS, ACT, B = 5, 2, 16


def make_agent(algo="td3", **overrides):
    cfg = resolve(algo=algo, sets=["network.hidden=[16,16]"])
    if "n_critics" in overrides:  # the preset's target_critics is its own n_critics
        overrides.setdefault("target_critics", overrides["n_critics"])
    cfg = dataclasses.replace(cfg, **overrides)
    torch.manual_seed(0)
    return TD3Agent(cfg, OBS, ACT, torch.device("cpu"))


def batch(seed=0, terminated=None):
    g = torch.Generator().manual_seed(seed)
    term = torch.zeros(B) if terminated is None else terminated
    return Batch(
        torch.randn(B, OBS, generator=g),
        torch.rand(B, ACT, generator=g) * 2 - 1,
        torch.randn(B, generator=g),
        torch.randn(B, OBS, generator=g),
        term,
    )


@torch.no_grad()
def td_target_of(agent, b):
    """The TD target y of the agent's target networks, with its smoothing noise, in float32."""
    noise = agent.smoothing_noise(b.obs.shape[0])
    return td_target(agent.nets, agent.cfg, b.rewards, b.next_obs, b.terminated, noise)


def params(module):
    return [p.detach().clone() for p in module.parameters()]


def changed(before, module):
    return any(not torch.equal(a, b) for a, b in zip(before, module.parameters(), strict=True))


@pytest.mark.parametrize("n", [1, 2, 3, 10])
def test_target_is_min_over_all_critics(n):
    agent = make_agent(n_critics=n, target_policy_noise=0.0)
    # Make the target critics differ from each other so the min matters.
    with torch.no_grad():
        for w in agent.critics_target.net.weights:
            w.add_(torch.randn_like(w))
    b = batch()
    y = td_target_of(agent, b)
    next_a = agent.actor_target(b.next_obs)
    x = torch.cat([b.next_obs, next_a], -1)
    per_critic = torch.stack(
        [agent.critics_target.net(x, members=slice(i, i + 1))[0, :, 0] for i in range(n)]
    )
    expected = b.rewards + agent.cfg.gamma * per_critic.min(0).values
    torch.testing.assert_close(y, expected)


def test_ensemble_members_are_independent_networks():
    agent = make_agent(n_critics=3)
    b = batch()
    all_q = agent.critics(b.obs, b.actions)
    for i in range(3):
        x = torch.cat([b.obs, b.actions], -1)
        single = agent.critics.net(x, members=slice(i, i + 1))[0, :, 0]
        torch.testing.assert_close(all_q[i], single)
    assert not torch.allclose(all_q[0], all_q[1])


def test_terminated_stops_bootstrap_truncated_does_not():
    agent = make_agent(target_policy_noise=0.0)
    term = torch.zeros(B)
    term[: B // 2] = 1.0
    b = batch(terminated=term)
    y = td_target_of(agent, b)
    torch.testing.assert_close(y[: B // 2], b.rewards[: B // 2])
    assert not torch.allclose(y[B // 2 :], b.rewards[B // 2 :])


def test_buffer_keeps_terminated_not_truncated():
    buf = ReplayBuffer(10, OBS, ACT, torch.device("cpu"), seed=0)
    buf.add(np.zeros(OBS), np.zeros(ACT), 1.0, np.ones(OBS), terminated=True)
    buf.add(np.zeros(OBS), np.zeros(ACT), 2.0, np.ones(OBS), terminated=False)  # truncated
    assert buf.terminated[:2].tolist() == [1.0, 0.0]
    assert len(buf) == 2
    for _ in range(12):
        buf.add(np.zeros(OBS), np.zeros(ACT), 0.0, np.ones(OBS), terminated=False)
    assert len(buf) == 10 and buf.pos == 4


def test_target_smoothing_noise_is_clipped():
    agent = make_agent(target_policy_noise=100.0, target_noise_clip=0.1)
    b = batch()
    mu = agent.actor_target(b.next_obs)
    seen = []
    orig = agent.critics_target.forward

    def spy(obs, act):
        seen.append(act)
        return orig(obs, act)

    agent.critics_target.forward = spy
    td_target_of(agent, b)
    diff = seen[0] - mu
    assert diff.abs().max() <= 0.1 + 1e-6
    assert diff.abs().max() > 0.05  # the noise is really there (σ ≫ clip)
    assert seen[0].abs().max() <= 1.0


@pytest.mark.parametrize("delay", [1, 2, 3])
def test_actor_and_targets_move_every_policy_delay_updates(delay):
    agent = make_agent(policy_delay=delay)
    for k in range(1, 2 * delay + 1):
        actor, actor_t, critic_t = (
            params(agent.actor),
            params(agent.actor_target),
            params(agent.critics_target),
        )
        critic = params(agent.critics)
        agent.update(batch(seed=k))
        due = k % delay == 0
        assert changed(critic, agent.critics)  # critics learn every update
        assert changed(actor, agent.actor) == due
        assert changed(actor_t, agent.actor_target) == due
        assert changed(critic_t, agent.critics_target) == due
    assert agent.actor_updates == 2


def test_soft_update_arithmetic():
    tau = 0.3
    src, tgt = torch.nn.Linear(3, 2), torch.nn.Linear(3, 2)
    expected = [
        tau * s.detach() + (1 - tau) * t.detach()
        for s, t in zip(src.parameters(), tgt.parameters(), strict=True)
    ]
    soft_update(tgt, src, tau)
    for e, t in zip(expected, tgt.parameters(), strict=True):
        torch.testing.assert_close(t.detach(), e)


def test_actor_loss_does_not_train_the_critic():
    agent = make_agent(policy_delay=1)
    b = batch()
    critic_before = params(agent.critics)
    agent.actor.train()
    loss = -agent.critics.q1(b.obs, agent.actor(b.obs), detach_params=True).mean()
    loss.backward()
    assert all(p.grad is None for p in agent.critics.parameters())
    assert all(p.grad is not None for p in agent.actor.parameters())
    assert not changed(critic_before, agent.critics)


def bn_stats(module):
    return [b.detach().clone() for name, b in module.named_buffers() if "running" in name]


def test_batch_norm_statistics_move_only_in_train_mode():
    agent = make_agent("td3-new-layers")
    assert agent.cfg.network.batch_norm
    b = batch()
    before = {k: bn_stats(m) for k, m in agent.networks().items()}
    agent.act(b.obs)
    agent.q_values(b.obs, b.actions)
    td_target_of(agent, b)
    for k, m in agent.networks().items():
        for x, y in zip(before[k], bn_stats(m), strict=True):
            assert torch.equal(x, y), f"{k} statistics moved outside training"
    agent.update(batch(seed=1))  # critic update only (delay 2)
    assert any(
        not torch.equal(x, y)
        for x, y in zip(before["critics"], bn_stats(agent.critics), strict=True)
    )
    # the actor's statistics did not move: it was not trained
    assert all(
        torch.equal(x, y) for x, y in zip(before["actor"], bn_stats(agent.actor), strict=True)
    )
    agent.update(batch(seed=2))  # critic + actor + soft update
    assert any(
        not torch.equal(x, y) for x, y in zip(before["actor"], bn_stats(agent.actor), strict=True)
    )
    # targets take a copy of the online running statistics
    for online, target in (("actor", "actor_target"), ("critics", "critics_target")):
        for x, y in zip(
            bn_stats(agent.networks()[online]), bn_stats(agent.networks()[target]), strict=True
        ):
            assert torch.equal(x, y)


def test_batch_norm_eval_mode_does_not_depend_on_the_batch():
    agent = make_agent("td3-new-layers")
    for k in range(3):
        agent.update(batch(seed=k))
    b = batch()
    full = agent.act(b.obs)
    one = agent.act(b.obs[:1])
    torch.testing.assert_close(full[:1], one)


def test_update_statistics_are_logged():
    agent = make_agent(n_critics=3, policy_delay=2)
    for k in range(4):
        agent.update(batch(seed=k))
    row = agent.stats.read(3)
    assert np.isfinite(row["critic_loss"]) and row["critic_loss"] > 0
    assert np.isfinite(row["actor_loss"])
    assert row["critic_disagreement"] > 0
    assert make_agent(n_critics=1).stats.read(1)["critic_disagreement"] is None


def per_critic_targets(agent, b):
    """Each target critic's Q'_i(s', μ'(s')) `[N, B]`, one critic at a time (no smoothing)."""
    x = torch.cat([b.next_obs, agent.actor_target(b.next_obs)], -1)
    n = agent.cfg.n_critics
    return torch.stack(
        [agent.critics_target.net(x, members=slice(i, i + 1))[0, :, 0] for i in range(n)]
    )


@torch.no_grad()
def test_target_is_min_over_the_drawn_critics():
    agent = make_agent(n_critics=4, target_critics=2, target_policy_noise=0.0)
    for w in agent.critics_target.net.weights:
        w.add_(torch.randn_like(w))
    b = batch()
    q = per_critic_targets(agent, b)
    for drawn in ([0, 1], [1, 3], [2, 0]):
        members = torch.zeros(4, dtype=torch.bool)
        members[drawn] = True
        y = td_target(agent.nets, agent.cfg, b.rewards, b.next_obs, b.terminated, None, members)
        expected = b.rewards + agent.cfg.gamma * torch.minimum(q[drawn[0]], q[drawn[1]])
        torch.testing.assert_close(y, expected)
    # The subset matters: the min over all four is lower somewhere.
    all_four = b.rewards + agent.cfg.gamma * q.min(0).values
    assert (all_four < expected - 1e-6).any()


def test_target_critics_are_drawn_from_the_agents_generator():
    a = make_agent(n_critics=3, target_critics=2)
    draws = [a.target_members() for _ in range(50)]
    assert all(int(d.sum()) == 2 and d.dtype == torch.bool for d in draws)
    assert len({tuple(d.tolist()) for d in draws}) == 3  # every pair of three comes up
    b = make_agent(n_critics=3, target_critics=2)
    assert all(torch.equal(x, b.target_members()) for x in draws)  # same seed, same draws
    # With M = N nothing is drawn: the generator's stream, and so the run, is as before.
    full = make_agent(n_critics=3)
    state = full.generator.get_state()
    assert full.target_members() is None
    assert torch.equal(state, full.generator.get_state())


def test_an_update_with_target_critics_uses_the_subset():
    """One update's critic loss is the one to a target over the drawn critics."""
    agent = make_agent(
        n_critics=3, target_critics=1, target_policy_noise=0.0, policy_delay=5,
        precision="fp32", compile=False,
    )  # fmt: skip
    with torch.no_grad():
        for w in agent.critics_target.net.weights:
            w.add_(torch.randn_like(w))
    b = batch()
    generator = agent.generator.get_state()
    members = agent.target_members()
    agent.generator.set_state(generator)
    with torch.no_grad():
        q_now = agent.critics(b.obs, b.actions)
        y = b.rewards + agent.cfg.gamma * per_critic_targets(agent, b)[members][0]
    expected = ((q_now - y) ** 2).mean(dim=-1).sum()
    agent.update(b)
    torch.testing.assert_close(agent.stats.read(3)["critic_loss"], float(expected))


def test_an_elu_actor_acts_as_its_policy_forward_and_critics_take_their_own_activation():
    from td3lab.algo.inference import PolicyLayer, policy_forward, policy_layers
    from td3lab.algo.networks import Actor, Critics
    from td3lab.config import NetworkConfig

    spec = NetworkConfig(hidden=[8, 8], activation="elu", critic_activation="relu")
    actor = Actor(3, 2, spec).eval()
    obs = torch.randn(64, 3) * 3
    with torch.no_grad():
        want = actor(obs)
        layers = policy_layers(actor)
        numpy_layers = [PolicyLayer(w.numpy(), b.numpy(), None) for w, b, _ in layers]
    torch.testing.assert_close(policy_forward(layers, obs, spec), want)
    np.testing.assert_allclose(
        policy_forward(numpy_layers, obs.numpy(), spec), want.numpy(), atol=1e-6
    )
    assert actor.net.spec.activation == "elu"
    assert Critics(2, 3, 2, spec).net.spec.activation == "relu"
    assert Critics(2, 3, 2, NetworkConfig(activation="elu")).net.spec.activation == "elu"

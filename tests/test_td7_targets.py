"""TD7's target parts (Fujimoto et al. 2023): target updates every N updates, target value
clipping and actor_q mean, hand-checked on one agent; every speed mode against fp32
eager with them on (and LAP); an exact resume with all of them on."""

import pytest
import torch
from conftest import speed_modes
from test_speed_modes import COMPILER, TOLERANCE, assert_resumes_exactly, mode_id, mode_sets

from td3lab.algo import td3
from td3lab.algo.agent import TD3Agent
from td3lab.algo.td3 import Batch
from td3lab.config import resolve
from td3lab.errors import StateError

OBS, ACT, B = 5, 2, 16
CPU = torch.device("cpu")


def make_agent(*sets, mode=("fp32", False)):
    cfg = resolve(algo="td3", sets=["network.hidden=[16,16]", *mode_sets(mode), *sets])
    torch.manual_seed(0)
    return TD3Agent(cfg, OBS, ACT, CPU)


def batch(seed):
    g = torch.Generator().manual_seed(seed)
    return Batch(
        torch.randn(B, OBS, generator=g),
        torch.rand(B, ACT, generator=g) * 2 - 1,
        torch.randn(B, generator=g) * 3,
        torch.randn(B, OBS, generator=g),
        (torch.rand(B, generator=g) < 0.2).float(),
    )


def weights(net):
    return {k: v.clone() for k, v in net.state_dict().items()}


def same(a, b):
    return all(torch.equal(a[k], b[k]) for k in a)


def test_lerp_with_weight_one_is_an_exact_copy():
    g = torch.Generator().manual_seed(0)
    start, end = torch.randn(1000, generator=g) * 1e3, torch.randn(1000, generator=g) * 1e-3
    assert torch.equal(start.clone().lerp_(end, 1.0), end)
    assert torch.equal(start.clone().lerp_(end, torch.ones(1000)), end)  # per-member τ


def test_targets_are_updated_every_n_updates_only():
    agent = make_agent("target_update_every=250", "tau=1.0")
    initial = {n: weights(getattr(agent, n)) for n in ("actor_target", "critics_target")}
    flags = []
    for u in range(249):
        agent.update(batch(u % 7))
        flags.append(agent.target_updated)
    assert not any(flags)
    assert same(weights(agent.actor_target), initial["actor_target"])
    assert same(weights(agent.critics_target), initial["critics_target"])
    agent.update(batch(3))
    assert agent.target_updated
    assert same(weights(agent.actor_target), weights(agent.actor))
    assert same(weights(agent.critics_target), weights(agent.critics))
    agent.update(batch(4))
    assert not agent.target_updated
    assert not same(weights(agent.critics_target), weights(agent.critics))


def test_target_updated_follows_every_actor_update_by_default():
    agent = make_agent()
    flags = []
    for u in range(6):
        agent.update(batch(u))
        flags.append(agent.target_updated)
    assert flags == [False, True] * 3


def test_soft_target_updates_every_n_have_rate_tau():
    agent = make_agent("target_update_every=3", "tau=0.25")
    for u in range(2):
        agent.update(batch(u))
    before = weights(agent.critics_target)
    agent.update(batch(2))
    after, online = weights(agent.critics_target), weights(agent.critics)
    for k in before:
        assert torch.allclose(after[k], 0.75 * before[k] + 0.25 * online[k], atol=1e-7)


def test_value_clip_target_is_the_reward_until_the_first_target_update(monkeypatch):
    agent = make_agent("target_value_clip=true", "target_update_every=5", "tau=1.0")
    seen = []
    td_target = td3.td_target

    def recording(*args, **kwargs):
        y = td_target(*args, **kwargs)
        seen.append(y.clone())
        return y

    monkeypatch.setattr(td3, "td_target", recording)
    for u in range(5):
        agent.update(batch(u))
        assert torch.equal(seen[-1], batch(u).rewards)  # clamp(·, 0, 0): y = r exactly
    clip = agent.value_clip
    everything = torch.cat(seen)
    assert clip.hi.item() == everything.max().item() and clip.lo.item() == everything.min().item()
    assert clip.vmax.item() == everything.max().item()
    # From now on the target critics' min is clamped to [lo, hi]: a huge critic gives hi.
    b = batch(9)
    with torch.no_grad():
        for p in agent.critics_target.net.biases[-1:]:
            p.fill_(1e6)
    agent.update(b)
    want = b.rewards + agent.cfg.gamma * (1 - b.terminated) * clip.hi
    assert torch.allclose(seen[-1], want)
    # The running max and min take in every target, and stay until the next target update.
    assert clip.vmax.item() == max(everything.max().item(), seen[-1].max().item())
    assert clip.hi.item() == everything.max().item()


def test_value_clip_state_is_checked_and_resumed():
    agent = make_agent("target_value_clip=true", "target_update_every=2", "tau=1.0")
    for u in range(3):
        agent.update(batch(u))
    state = agent.state_dict()
    fresh = make_agent("target_value_clip=true", "target_update_every=2", "tau=1.0")
    clip = {k: v.clone() for k, v in state["value_clip"].items()}
    fresh.load_state_dict({**state, "value_clip": clip})
    for a, b in zip(agent.value_clip, fresh.value_clip, strict=True):
        assert torch.equal(a, b)
    for broken, message in [
        ({**clip, "lo": clip["hi"] + 1}, "lo is above"),
        ({**clip, "hi": torch.tensor([float("inf")])}, "NaN or infinite"),
        ({**clip, "hi": clip["vmax"] + 1}, "outside the targets' running"),
        ({k: v for k, v in clip.items() if k != "vmin"}, "not td3lab's"),
    ]:
        with pytest.raises(StateError, match=message):
            fresh.check_state_dict({**state, "value_clip": broken})
    without = {k: v for k, v in state.items() if k != "value_clip"}
    with pytest.raises(StateError, match="parts"):
        fresh.check_state_dict(without)


def test_actor_q_mean_is_the_mean_over_critics_with_gradients_to_the_actor_only():
    agent = make_agent("actor_q='mean'", "n_critics=3")
    obs = batch(0).obs
    loss = td3.actor_loss(agent.nets, obs, "mean")
    with torch.no_grad():
        q = agent.critics(obs, agent.actor(obs))
    assert loss.item() == pytest.approx(-q.mean().item(), rel=1e-6)
    first = td3.actor_loss(agent.nets, obs, "first")
    assert first.item() == pytest.approx(-q[0].mean().item(), rel=1e-6)
    loss.backward()
    assert all(p.grad is None for p in agent.critics.parameters())
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in agent.actor.parameters())


TD7_SETS = (
    "lap=true",
    "target_value_clip=true",
    "target_update_every=2",
    "tau=1.0",
    "actor_q='mean'",
    "policy_delay=1",
)


@pytest.mark.parametrize("mode", [m for m in speed_modes() if m != ("fp32", False)], ids=mode_id)
def test_every_mode_computes_the_td7_parts_of_fp32_eager(mode):
    """With LAP, value clipping, targets every 2 updates and actor_q mean: the priorities,
    the clipping state and the logged statistics of every mode agree with fp32 eager to the
    mode's tolerance, and the targets are copies of the online networks after update 2."""
    _, stat_tol = TOLERANCE[mode[0]]
    ref, other = make_agent(*TD7_SETS), make_agent(*TD7_SETS, mode=mode)
    for u in range(3):
        for a in (ref, other):
            a.update(batch(u))
        assert torch.allclose(other.priorities, ref.priorities, rtol=stat_tol, atol=1e-6)
        assert other.target_updated == ref.target_updated == (u == 1)
        for x, y in zip(ref.value_clip, other.value_clip, strict=True):
            assert torch.allclose(x, y, rtol=stat_tol, atol=1e-5)
        if u == 1:
            assert same(weights(other.critics_target), weights(other.critics))
            assert same(weights(other.actor_target), weights(other.actor))
    assert other.compiled == (mode[1] and COMPILER)
    r, o = ref.stats.read(2), other.stats.read(2)
    for key in ("critic_loss", "q_mean", "actor_loss"):
        assert abs(o[key] - r[key]) <= stat_tol * abs(r[key]) + 1e-6, key


def test_td7_parts_resume_exactly(tmp_path):
    # LAP's priorities, the clipping range and running extremes, and the targets' phase
    # (the checkpoint at step 250 is after update 150, between target updates 120 and
    # 180) resume exactly.
    fields = {
        "lap": True,
        "target_value_clip": True,
        "target_update_every": 60,
        "tau": 1.0,
        "actor_q": "mean",
        "checkpoint_every": 250,
    }
    full = assert_resumes_exactly(tmp_path, ("fp32", False), 250, **fields)
    assert full.agent.value_clip.hi.item() != 0
    assert (full.buffer.priority[: full.buffer.size] > 1).any()

"""LAP (TD7, Fujimoto et al. 2023): its loss and priorities (hand-computed), the buffer's
prioritized sampling, priorities and their checkpoint state, and the loop's order (a batch
sampled only after the previous update wrote its priorities)."""

import dataclasses

import pytest
import torch

from td3lab.algo import td3
from td3lab.config import resolve
from td3lab.errors import StateError
from td3lab.train.buffer import BLOCK, ReplayBuffer
from td3lab.train.loop import Trainer

CPU = torch.device("cpu")


def test_lap_loss_is_the_references_huber_summed_over_critics():
    # δ of two critics on one transition: 0.5 below the bend (0.5·0.5²), 2.0 above (1·2.0).
    delta = torch.tensor([[0.5], [2.0]])  # [N, B]
    assert td3.lap_loss(delta, 1.0).item() == pytest.approx(0.125 + 2.0)
    # The mean over the batch of the sum over critics; linear from min_priority 0.5 on:
    # transition 0 (0.5, 2.0) gives 0.5·0.5 + 0.5·2.0, transition 1 (3.0, 0.1) 0.5·3.0 + 0.1²/2.
    delta = torch.tensor([[0.5, 3.0], [2.0, 0.1]])
    want = ((0.25 + 1.0) + (1.5 + 0.005)) / 2
    assert td3.lap_loss(delta, 0.5).item() == pytest.approx(want)


def test_lap_priority_is_the_max_over_critics_floored_then_to_alpha():
    delta = torch.tensor([[0.5, 0.3], [2.0, 0.2]])  # transitions (0.5, 2.0) and (0.3, 0.2)
    p = td3.lap_priority(delta, 0.4, 1.0)
    assert p[0].item() == pytest.approx(2.0**0.4)
    assert p[1].item() == 1.0


def test_update_critics_returns_the_priorities_of_the_critics_before_their_step():
    cfg = resolve(algo="td3", sets=["network.hidden=[16,16]", "lap=true", "compile=false"])
    from td3lab.algo.agent import TD3Agent

    torch.manual_seed(0)
    agent = TD3Agent(cfg, 3, 1, CPU)
    g = torch.Generator().manual_seed(1)
    b = td3.Batch(
        torch.randn(8, 3, generator=g),
        torch.rand(8, 1, generator=g) * 2 - 1,
        torch.randn(8, generator=g) * 5,
        torch.randn(8, 3, generator=g),
        torch.zeros(8),
    )
    noise = torch.zeros(8, 1)
    with torch.no_grad():
        y = td3.td_target(agent.nets, cfg, b.rewards, b.next_obs, b.terminated, noise)
        delta = (agent.critics(b.obs, b.actions) - y).abs()
    loss, priority = td3.lap_loss(delta, 1.0), td3.lap_priority(delta, 0.4, 1.0)
    stats, got = td3.update_critics(
        agent.nets, cfg, b, noise, td3.minimize_with(agent.critic_optimizer)
    )
    assert torch.allclose(got, priority) and stats[0].item() == pytest.approx(loss.item())


def lap_buffer(priorities, seed=0, device=CPU):
    buf = ReplayBuffer(len(priorities) + 3, 2, 1, device, seed, prioritized=True)
    for _ in priorities:
        buf.add([0.0, 0.0], [0.0], 0.0, [0.0, 0.0], False)
    buf.update_priority(
        torch.arange(len(priorities), device=device), torch.tensor(priorities, device=device)
    )
    return buf


def test_sampling_is_in_proportion_to_priority_and_deterministic():
    buf = lap_buffer([1.0, 3.0])
    buf.sample(100_000)
    counts = torch.bincount(buf.indices, minlength=2)
    assert counts.sum() == 100_000 and counts[0] / 100_000 == pytest.approx(0.25, abs=0.01)
    again = lap_buffer([1.0, 3.0])
    again.sample(100_000)
    assert torch.equal(again.indices, buf.indices)
    other = lap_buffer([1.0, 3.0], seed=1)
    other.sample(100_000)
    assert not torch.equal(other.indices, buf.indices)


def test_sampling_across_blocks_has_the_exact_distribution():
    # Several blocks, one partly filled, a zero priority: P(i) = p_i / Σp for every i.
    n = 3 * BLOCK + 5
    p = torch.rand(n, generator=torch.Generator().manual_seed(0)) * 4 + 0.1
    p[7] = 0.0
    buf = lap_buffer(p.tolist())
    draws = 400_000
    buf.sample(draws)
    freq = torch.bincount(buf.indices, minlength=n).double() / draws
    want = p.double() / p.double().sum()
    assert freq[7] == 0 and buf.indices.max() < n
    # Within 5 standard deviations for each index.
    sd = (want * (1 - want) / draws).sqrt()
    assert ((freq - want).abs() <= 5 * sd + 1e-9).all()
    # Block sums agree too (a block's total is what the first draw picks by).
    blocks = torch.arange(n) // BLOCK
    fb = torch.zeros(4, dtype=torch.float64).index_add_(0, blocks, freq)
    wb = torch.zeros(4, dtype=torch.float64).index_add_(0, blocks, want)
    assert torch.allclose(fb, wb, atol=0.005)


def test_block_sums_kept_are_those_computed_afresh():
    # Written in any order (adds past the capacity, updates with repeats), every block's
    # sum is the sum of its priorities, bit for bit as a fresh buffer loaded from the
    # state computes it: what makes a resumed run sample as the uninterrupted one.
    g = torch.Generator().manual_seed(3)
    buf = ReplayBuffer(5 * BLOCK + 9, 2, 1, CPU, 0, prioritized=True)
    for step in range(8 * BLOCK):
        buf.add([0.0, 0.0], [0.0], 0.0, [0.0, 0.0], False)
        if step % 7 == 0 and step > BLOCK:
            buf.sample(16)
            buf.update_priority(buf.indices, torch.rand(16, generator=g) * 3 + 1)
    buf.sample(1)
    blocks = buf._blocks.view(-1, BLOCK)
    assert torch.equal(buf._sums, blocks.sum(dim=1))
    fresh = ReplayBuffer(5 * BLOCK + 9, 2, 1, CPU, 0, prioritized=True)
    fresh.load_state_dict(buf.state_dict())
    assert torch.equal(fresh._sums, buf._sums)


def test_uniform_sampling_is_todays_stream_when_lap_is_off():
    buf = ReplayBuffer(50, 2, 1, CPU, 5)
    for i in range(50):
        buf.add([i, 0.0], [0.0], float(i), [0.0, 0.0], False)
    batch = buf.sample(16)
    g = torch.Generator().manual_seed(5)
    idx = torch.randint(0, 50, (16,), generator=g)
    assert torch.equal(batch.rewards, idx.float()) and torch.equal(buf.indices, idx)
    assert "priority" not in buf.state_dict()


def test_new_transitions_get_max_priority_which_update_raises_and_reset_lowers():
    buf = ReplayBuffer(10, 2, 1, CPU, 0, prioritized=True)
    buf.add([0.0, 0.0], [0.0], 0.0, [0.0, 0.0], False)
    assert buf.priority[0] == 1.0 and buf.max_priority == 1.0  # the reference's start
    buf.update_priority(torch.tensor([0]), torch.tensor([2.0]))
    assert buf.max_priority == 2.0
    buf.add([0.0, 0.0], [0.0], 0.0, [0.0, 0.0], False)
    assert buf.priority[1] == 2.0
    buf.update_priority(torch.tensor([0, 1]), torch.tensor([1.5, 1.2]))
    assert buf.max_priority == 2.0  # only rises
    buf.reset_max_priority()
    assert buf.max_priority == 1.5  # the max of the stored priorities
    buf.add([0.0, 0.0], [0.0], 0.0, [0.0, 0.0], False)
    assert buf.priority[2] == 1.5


def test_a_repeated_index_keeps_its_last_priority_whatever_the_order_of_the_writes():
    buf = lap_buffer([1.0] * 6)
    idx = torch.tensor([4, 1, 4, 0, 1, 4, 5])
    buf.update_priority(idx, torch.tensor([2.0, 3.0, 5.0, 7.0, 11.0, 13.0, 17.0]))
    assert buf.priority[:6].tolist() == [7.0, 11.0, 1.0, 1.0, 13.0, 17.0]
    assert buf.max_priority == 17.0


@pytest.mark.parametrize(
    "device",
    [
        "cpu",
        pytest.param(
            "cuda",
            marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device"),
        ),
    ],
)
def test_repeated_indices_write_as_one_by_one_on_every_device(device):
    """Last-write-wins one write at a time, on a batch of many repeats: CUDA's index_put_
    alone keeps any one of them, which differs from run to run."""
    g = torch.Generator().manual_seed(0)
    idx, vals = torch.randint(0, 6, (50_000,), generator=g), torch.rand(50_000, generator=g)
    want = torch.ones(6)
    for i, v in zip(idx.tolist(), vals.tolist(), strict=True):
        want[i] = v
    buf = lap_buffer([1.0] * 6, device=torch.device(device))
    buf.update_priority(idx.to(device), vals.to(device))
    assert torch.equal(buf.priority[:6].cpu(), want)


def test_priorities_round_trip_and_impossible_states_are_refused_before_loading():
    buf = lap_buffer([1.0, 2.5, 1.2])
    state = buf.state_dict()
    assert torch.equal(state["priority"], torch.tensor([1.0, 2.5, 1.2]))
    fresh = ReplayBuffer(6, 2, 1, CPU, 0, prioritized=True)
    fresh.load_state_dict(state)
    assert torch.equal(fresh.priority[:3], buf.priority[:3])
    assert fresh.max_priority == buf.max_priority == 2.5
    fresh.sample(32)
    buf.sample(32)
    assert torch.equal(fresh.indices, buf.indices)

    def bad(**changes):
        copy = {k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in state.items()}
        return copy | changes

    target = ReplayBuffer(6, 2, 1, CPU, 9, prioritized=True)
    before = target.state_dict()
    for broken, message in [
        (bad(priority=torch.tensor([1.0, float("nan"), 1.0])), "NaN or infinite"),
        (bad(priority=torch.tensor([1.0, -1.0, 1.0])), "negative"),
        (bad(priority=torch.tensor([1.0, 1.0])), "priority is not"),
        (bad(max_priority=torch.tensor(2.0)), "below a stored priority"),
        (bad(max_priority=torch.tensor(float("inf"))), "not a positive number"),
        ({k: v for k, v in state.items() if k != "max_priority"}, "not td3lab's"),
    ]:
        with pytest.raises(StateError, match=message):
            target.load_state_dict(broken)
        assert target.state_dict().keys() == before.keys() and target.size == 0
    # A buffer without LAP refuses priorities, and one with LAP needs them.
    with pytest.raises(StateError, match="not td3lab's"):
        ReplayBuffer(6, 2, 1, CPU, 0).load_state_dict(state)


def test_the_loop_samples_each_batch_after_the_last_priorities(tmp_path, monkeypatch):
    cfg = resolve(
        algo="td3",
        env_id="Pendulum-v1",
        seed=0,
        total_steps=260,
        sets=[
            "network.hidden=[16,16]",
            "learning_starts=200",
            "batch_size=16",
            "buffer_size=1000",
            "log_every=20",
            "eval_every=1000",
            "eval_episodes=0",
            "compile=false",
            "lap=true",
            "target_update_every=25",
            "tau=1.0",
        ],
    )
    events = []
    sample, update, reset = (
        ReplayBuffer.sample,
        ReplayBuffer.update_priority,
        ReplayBuffer.reset_max_priority,
    )

    def logged(name, fn):
        def call(self, *args):
            events.append(name)
            return fn(self, *args)

        return call

    monkeypatch.setattr(ReplayBuffer, "sample", logged("sample", sample))
    monkeypatch.setattr(ReplayBuffer, "update_priority", logged("update", update))
    monkeypatch.setattr(ReplayBuffer, "reset_max_priority", logged("reset", reset))
    t = Trainer(dataclasses.replace(cfg, train_freq=2), tmp_path / "run", progress=False)
    t.run()
    n = t.agent.updates
    assert n == 62  # train_freq 2 from step 200 to 260
    assert [e for e in events if e != "reset"] == ["sample", "update"] * n
    # A reset right after each 25th update's priorities.
    resets = [i for i, e in enumerate(events) if e == "reset"]
    assert len(resets) == 2 and all(events[i - 1] == "update" for i in resets)
    p = t.buffer.priority[: t.buffer.size]
    assert (p >= 1.0).all() and (p > 1.0).any()


def test_a_population_writes_row_k_of_its_priorities_into_member_ks_buffer(tmp_path):
    from td3lab.train.member import Member
    from td3lab.train.population import Population

    cfg = resolve(
        algo="td3",
        env_id="Pendulum-v1",
        total_steps=230,
        sets=[
            "network.hidden=[16,16]",
            "learning_starts=200",
            "batch_size=16",
            "buffer_size=1000",
            "log_every=10",
            "eval_episodes=0",
            "compile=false",
            "lap=true",
        ],
    )
    members = [
        Member(dataclasses.replace(cfg, seed=s), tmp_path / f"m{s}", progress=False) for s in (0, 1)
    ]
    pop = Population(members, progress=False)
    written = []
    for i, m in enumerate(members):
        write = m.write_priorities

        def record(p, target_updated, i=i, write=write, m=m):
            assert torch.equal(p, pop.population.priorities[i])
            written.append((i, m.buffer.indices.clone(), p.clone()))
            write(p, target_updated)

        m.write_priorities = record
    pop.run()
    assert [i for i, *_ in written] == [0, 1] * 31
    for i, idx, p in written[-2:]:
        assert torch.equal(members[i].buffer.priority[idx], p) or len(set(idx.tolist())) < 16
    assert not torch.equal(written[-1][2], written[-2][2])

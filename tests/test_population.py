"""Populations (`algo.population`, `train.population`): K agents as one computation give
each agent the update it would make alone, and a population run is exact and resumable."""

import numpy as np
import pytest
import torch

from td3lab.algo.agent import TD3Agent
from td3lab.algo.population import PopulationAgent
from td3lab.algo.td3 import Batch
from td3lab.config import resolve

OBS, ACT, B = 6, 3, 32


def make_agents(algo, seeds_lrs, *sets, mode=("fp32", False)):
    agents = []
    for seed, lr, tau in seeds_lrs:
        cfg = resolve(
            algo=algo,
            seed=seed,
            sets=[
                "network.hidden=[32,24]",
                f"precision='{mode[0]}'",
                f"compile={'true' if mode[1] else 'false'}",
                f"actor_lr={lr}",
                f"critic_lr={lr * 2}",
                f"tau={tau}",
                *sets,
            ],
        )
        torch.manual_seed(seed)
        agents.append(TD3Agent(cfg, OBS, ACT, torch.device("cpu")))
    return agents


def batches(k, seed):
    g = torch.Generator().manual_seed(seed)
    return [
        Batch(
            torch.randn(B, OBS, generator=g),
            torch.rand(B, ACT, generator=g) * 2 - 1,
            torch.randn(B, generator=g),
            torch.randn(B, OBS, generator=g),
            (torch.rand(B, generator=g) < 0.1).float(),
        )
        for _ in range(k)
    ]


def stack(bs):
    return Batch(*(torch.stack(f) for f in zip(*bs, strict=True)))


MEMBERS = [(0, 1e-3, 0.005), (1, 3e-4, 0.01), (2, 2e-3, 0.05)]


@pytest.mark.parametrize(
    "algo,sets,updates",
    [
        ("td3", [], 4),
        ("ddpg", [], 4),
        ("td3-3c", [], 4),
        ("td3", ["gamma=0.9", "target_policy_noise=0.3", "target_noise_clip=0.4"], 4),
        ("td3-new-layers", ["network.hidden=[32,24]"], 1),
    ],
)
def test_population_update_equals_separate_updates(algo, sets, updates):
    """fp32 eager: population updates on given batches = each agent's updates alone.

    With batch norm, one update: the biases of the layers that batch norm follows have a
    gradient that is zero but for rounding, which Adam turns into steps of up to lr in
    either direction, so they are held to lr and everything else to 1e-5."""
    solo = make_agents(algo, MEMBERS, *sets)
    pop_agents = make_agents(algo, MEMBERS, *sets)
    pop = PopulationAgent(pop_agents)
    for u in range(updates):
        bs = batches(len(MEMBERS), seed=u)
        for agent, b in zip(solo, bs, strict=True):
            agent.update(b)
        pop.update(stack(bs))
    hidden = len(solo[0].cfg.network.hidden)
    norm_biases = (
        {f"net.biases.{j}" for j in range(hidden)} if solo[0].cfg.network.batch_norm else set()
    )
    for i, (alone, member) in enumerate(zip(solo, pop_agents, strict=True)):
        pop.write_member(i)
        a, m = alone.state_dict(), member.state_dict()
        for name in ("actor", "critics", "actor_target", "critics_target"):
            for key, t in a[name].items():
                lr = alone.cfg.actor_lr if name.startswith("actor") else alone.cfg.critic_lr
                atol = 1.01 * lr if key in norm_biases else 1e-5
                assert torch.allclose(m[name][key].float(), t.float(), atol=atol, rtol=0), (
                    i,
                    name,
                    key,
                )
        for opt in ("actor_optimizer", "critic_optimizer"):
            for key, s in a[opt].items():
                if key == "param_groups":
                    continue
                assert torch.equal(m[opt][key]["step"], s["step"])
                assert torch.allclose(m[opt][key]["exp_avg"], s["exp_avg"], atol=1e-5)
        assert m["updates"] == a["updates"] == updates
        assert m["actor_updates"] == a["actor_updates"]
        assert torch.allclose(m["stats"]["sums"], a["stats"]["sums"], rtol=1e-5)
        assert torch.equal(m["generator"], a["generator"])
        # The member's state is a valid single agent's state, loadable by a fresh agent.
        fresh = make_agents(algo, [MEMBERS[i]], *sets)[0]
        fresh.load_state_dict(m)


def test_population_acts_as_each_agent():
    agents = make_agents("td3-new-layers", MEMBERS)
    pop = PopulationAgent(agents)
    obs = np.random.default_rng(0).normal(size=(len(MEMBERS), 5, OBS)).astype(np.float32)
    actions = pop.policy(obs)
    for i, agent in enumerate(agents):
        for e in range(5):
            np.testing.assert_allclose(actions[i, e], agent.policy(obs[i, e]), atol=1e-6)

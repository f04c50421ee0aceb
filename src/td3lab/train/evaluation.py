"""The evaluation protocol: deterministic episodes on their own environment, with the
critics' estimate at each episode's first state beside the discounted return it earned."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from td3lab.algo.agent import TD3Agent
from td3lab.algo.population import PopulationAgent
from td3lab.errors import StateError
from td3lab.train.divergence import check_action
from td3lab.train.envs import ActionScaler, episode_env


@dataclass
class EvalResult:
    returns: np.ndarray
    lengths: np.ndarray
    q_estimates: np.ndarray  # Q_1(s0, μ(s0)) per episode
    q_min_estimates: np.ndarray  # min_i Q_i(s0, μ(s0)) per episode
    discounted_returns: np.ndarray  # Σ γ^t r_t from s0 per episode
    truncated: np.ndarray  # per episode: ended by the time limit, not by termination

    def row(self) -> dict[str, float]:
        return {
            "return_mean": float(self.returns.mean()),
            "return_std": float(self.returns.std()),
            "return_min": float(self.returns.min()),
            "return_max": float(self.returns.max()),
            "length_mean": float(self.lengths.mean()),
            "truncated_fraction": float(self.truncated.mean()),
            "q_estimate": float(self.q_estimates.mean()),
            "q_min_estimate": float(self.q_min_estimates.mean()),
            "discounted_return": float(self.discounted_returns.mean()),
        }


def evaluate(
    agent: TD3Agent, env_id: str, seeds: list[int], gamma: float, step: int | None = None
) -> EvalResult:
    """One deterministic episode per seed, with no exploration noise, each in a fresh
    environment (see `envs.episode_env`), by the agent's evaluated policy (`eval_policy`:
    the kept policy with policy checkpoints); the critics are the current ones. A
    non-finite action is never taken: in training (at `step`) the run has diverged, else
    (a policy file's weights) it is refused (`check_policy_action`)."""
    returns, lengths, q1s, qmins, discounted, cut = [], [], [], [], [], []
    for seed in seeds:
        env, obs = episode_env(env_id, seed)
        scale = ActionScaler(env.action_space)
        total, disc, weight, length = 0.0, 0.0, 1.0, 0
        first = True
        while True:
            action = agent.eval_policy(obs)
            if step is not None:
                check_action(action, step)
            else:
                check_policy_action(action)
            if first and not agent.has_critics:
                q1s.append(float("nan"))
                qmins.append(float("nan"))
                first = False
            if first:
                obs_t = torch.as_tensor(obs, dtype=torch.float32, device=agent.device)
                act_t = torch.as_tensor(action, dtype=torch.float32, device=agent.device)
                q = agent.q_values(obs_t.unsqueeze(0), act_t.unsqueeze(0))[:, 0]
                q1s.append(float(q[0]))
                qmins.append(float(q.min()))
                first = False
            obs, reward, terminated, truncated, _ = env.step(scale(action))
            total += float(reward)
            disc += weight * float(reward)
            weight *= gamma
            length += 1
            if terminated or truncated:
                break
        env.close()
        cut.append(bool(truncated and not terminated))
        returns.append(total)
        lengths.append(length)
        discounted.append(disc)
    return EvalResult(
        np.array(returns),
        np.array(lengths),
        np.array(q1s),
        np.array(qmins),
        np.array(discounted),
        np.array(cut, dtype=bool),
    )


def check_policy_action(action: np.ndarray) -> None:
    """A loaded policy's action is finite: huge but finite weights (a damaged or crafted
    file) can make NaN actions, on which Box2D asserts."""
    if not np.isfinite(action).all():
        raise StateError("its policy gives a non-finite action: its weights are no working policy")


def evaluate_population(
    pop: PopulationAgent, env_id: str, seeds: list[list[int]], gammas: list[float]
) -> list[EvalResult]:
    """`evaluate` for every agent of a population at once: the K × E episodes (E seeds
    per agent, the seeds each agent's run would use alone) step together, so that each
    step's actions are one batched forward of all K actors."""
    k, e = len(seeds), len(seeds[0])
    envs, first = [], []
    for agent_seeds in seeds:
        for seed in agent_seeds:
            env, obs = episode_env(env_id, seed)
            envs.append((env, ActionScaler(env.action_space)))
            first.append(obs)
    obs = np.stack(first).astype(np.float32).reshape(k, e, -1)
    actions = pop.policy(obs)
    # The critics' estimates at each episode's first state, before any step.
    with torch.no_grad():
        q = pop.q_values(
            torch.as_tensor(obs, device=pop.device),
            torch.as_tensor(actions, dtype=torch.float32, device=pop.device),
        )  # [N, K, E]
    q1s, qmins = q[0].cpu().numpy(), q.min(dim=0).values.cpu().numpy()
    n = k * e
    returns, discounted, weights = np.zeros(n), np.zeros(n), np.ones(n)
    gamma = np.repeat(np.asarray(gammas, dtype=np.float64), e)
    lengths = np.zeros(n, dtype=np.int64)
    live = np.ones(n, dtype=bool)
    cut = np.zeros(n, dtype=bool)
    flat_obs = obs.reshape(n, -1)
    while live.any():
        flat_actions = actions.reshape(n, -1)
        for j in np.flatnonzero(live):
            env, scale = envs[j]
            o, reward, terminated, truncated, _ = env.step(scale(flat_actions[j]))
            flat_obs[j] = o
            returns[j] += float(reward)
            discounted[j] += weights[j] * float(reward)
            weights[j] *= gamma[j]
            lengths[j] += 1
            if terminated or truncated:
                live[j] = False
                cut[j] = bool(truncated and not terminated)
                env.close()
        if live.any():
            actions = pop.policy(flat_obs.reshape(k, e, -1))
    return [
        EvalResult(
            returns[i * e : (i + 1) * e],
            lengths[i * e : (i + 1) * e],
            q1s[i].astype(np.float64),
            qmins[i].astype(np.float64),
            discounted[i * e : (i + 1) * e],
            cut[i * e : (i + 1) * e],
        )
        for i in range(k)
    ]


def is_solved(returns: np.ndarray, threshold: float | None, window: int = 100) -> bool | None:
    """Gymnasium's rule: solved once the mean over `window` consecutive episodes reaches the
    threshold. None when there is no threshold or too few episodes to judge."""
    if threshold is None or len(returns) < window:
        return None
    means = np.convolve(np.asarray(returns, dtype=np.float64), np.ones(window) / window, "valid")
    return bool(means.max() >= threshold)

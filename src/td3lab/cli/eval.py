"""`td3lab eval`: a trained policy's deterministic episodes, and whether the environment is
solved by its own rule."""

from __future__ import annotations

import argparse

from td3lab.cli import acting_policy, add_policy_arguments
from td3lab.errors import UsageError

# More episodes than anyone waits for; the episodes' seeds are made up front.
MAX_EPISODES = 1_000_000


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="evaluate a trained policy; says whether the env is solved")
    add_policy_arguments(p)
    p.add_argument("--episodes", type=int, default=100, help="deterministic episodes (default 100)")
    p.add_argument("--seed", type=int, default=0, help="seed of the evaluation episodes")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json

    from td3lab.train.envs import CLI_EVAL_STREAM, episode_seed, reward_threshold
    from td3lab.train.evaluation import evaluate, is_solved
    from td3lab.train.policies import load_agent, policy_file

    if not 1 <= args.episodes <= MAX_EPISODES:
        raise UsageError(f"--episodes must be from 1 to {MAX_EPISODES:,}")
    if args.seed < 0:
        raise UsageError("--seed must be 0 or more")
    path = policy_file(args.run, args.checkpoint)
    cfg, agent, _ = load_agent(path, env_id=args.env_id)
    seeds = [episode_seed(args.seed, CLI_EVAL_STREAM, i) for i in range(args.episodes)]
    with acting_policy(path):
        result = evaluate(agent, cfg.env_id, seeds, cfg.gamma)
    threshold = reward_threshold(cfg.env_id)
    r = result.returns
    solved = is_solved(r, threshold)
    summary = {
        "checkpoint": str(path),
        "env_id": cfg.env_id,
        "episodes": len(r),
        "return_mean": float(r.mean()),
        "return_std": float(r.std()),
        "return_min": float(r.min()),
        "return_max": float(r.max()),
        "length_mean": float(result.lengths.mean()),
        "truncated_fraction": float(result.truncated.mean()),
        # The critics' estimate at each episode's first state against what it earned
        # (an exported policy has no critics: null)
        "q_estimate": float(result.q_estimates.mean()) if agent.has_critics else None,
        "q_min_estimate": float(result.q_min_estimates.mean()) if agent.has_critics else None,
        "discounted_return": float(result.discounted_returns.mean()),
        "reward_threshold": threshold,
        "solved": solved,
    }
    if args.json:
        print(json.dumps(summary))
        return 0
    print(f"{cfg.env_id}: {len(r)} episodes from {path}")
    print(f"return {r.mean():.1f} ± {r.std():.1f}  (min {r.min():.1f}, max {r.max():.1f})")
    if summary["q_estimate"] is not None:
        q, disc = summary["q_estimate"], summary["discounted_return"]
        print(f"Q1(s0) estimate {q:.1f}, discounted return {disc:.1f} (bias {q - disc:+.1f})")
    if threshold is None:
        print("this environment registers no solved threshold")
    elif solved is None:
        print(f"solved threshold {threshold:g}: needs 100 episodes to judge (got {len(r)})")
    else:
        verdict = "SOLVED" if solved else "not solved"
        print(f"{verdict}: threshold {threshold:g} over 100 consecutive episodes")
    return 0

"""`td3lab record`: the policy's episodes rendered to an .mp4 or .gif (docs/record.md)."""

from __future__ import annotations

import argparse
from pathlib import Path

from td3lab.cli import acting_policy, add_policy_arguments
from td3lab.errors import UsageError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("record", help="render the policy walking to an .mp4 or .gif")
    add_policy_arguments(p)
    p.add_argument("--out", type=Path, required=True, help="FILE.mp4 or FILE.gif")
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-frames", type=int, help="stop after this many frames")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from td3lab.runfolder.paths import check_output_folder, refuse_run_files
    from td3lab.train.policies import load_agent, policy_file
    from td3lab.train.record import record_video

    if args.episodes < 1:
        raise UsageError("--episodes must be at least 1")
    if args.out.is_dir():
        raise UsageError(f"--out {args.out} is a folder; name a .mp4 or .gif file")
    refuse_run_files([args.out, args.out.with_name(args.out.name + ".json")])
    check_output_folder(args.out.parent)
    if args.seed < 0:
        raise UsageError("--seed must be 0 or more")
    path = policy_file(args.run, args.checkpoint)
    cfg, agent, _ = load_agent(path, env_id=args.env_id)
    with acting_policy(path):
        result = record_video(
            agent,
            cfg.env_id,
            args.out,
            episodes=args.episodes,
            seed=args.seed,
            max_frames=args.max_frames,
        )
    returns = ", ".join(f"{x:.1f}" for x in result.returns)
    print(f"wrote {result.path} ({result.frames} frames); episode returns: {returns}")
    return 0

"""`td3lab export`: the actor alone, as safetensors and JSON, loadable without td3lab
(docs/checkpoints.md)."""

from __future__ import annotations

import argparse
from pathlib import Path

from td3lab.cli import add_policy_arguments
from td3lab.errors import UsageError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="the actor alone: safetensors + JSON, no td3lab needed")
    add_policy_arguments(p)
    p.add_argument("--out", type=Path, required=True, help="FILE.safetensors (FILE.json beside)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from td3lab.runfolder.paths import check_output_folder, refuse_run_files
    from td3lab.train.envs import make_env
    from td3lab.train.policies import export_policy, load_agent, policy_file

    if args.out.suffix != ".safetensors":
        raise UsageError("--out must end in .safetensors")
    if args.out.is_dir():
        raise UsageError(f"--out {args.out} is a folder; name a .safetensors file")
    spec = args.out.with_suffix(".json")
    if spec.is_dir():  # else the tensors would be written and their spec not
        raise UsageError(f"--out {args.out}: its spec's path {spec} is a folder")
    refuse_run_files([args.out, spec])
    check_output_folder(args.out.parent)
    cfg, agent, _ = load_agent(policy_file(args.run, args.checkpoint), env_id=args.env_id)
    env = make_env(cfg.env_id)
    low, high = env.action_space.low.tolist(), env.action_space.high.tolist()
    out = export_policy(agent, cfg, low, high, args.out)
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return 0

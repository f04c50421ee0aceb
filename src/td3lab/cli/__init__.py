"""`td3lab` command line: presets, train, eval, record, export; compare and report are
in their own modules here."""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path
from typing import Any

from td3lab.cli import compare, report
from td3lab.errors import Diverged, RunFailed, UsageError


class _Parser(argparse.ArgumentParser):
    """argparse whose errors are one line on stderr and exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        command = self.prog.partition(" ")[2]
        raise UsageError(f"{command}: {message}" if command else message)


def _width() -> int:
    return max(60, min(shutil.get_terminal_size().columns, 120) - 2)


def _wrap(text: str) -> str:
    import textwrap

    return textwrap.fill(text, width=_width())


def _field_lines() -> str:
    """The --set reference, each help wrapped to the terminal beside its field's name."""
    import textwrap

    from td3lab.config import field_help

    width = _width()
    lines = []
    for name, text, default in field_help():
        wrapped = textwrap.wrap(
            f"{text} (default {default!r})",
            width=width,
            initial_indent=f"  {name:26s} ",
            subsequent_indent=" " * 29,
        )
        lines += wrapped
    return "\n".join(lines)


def _add_train(sub: argparse._SubParsersAction) -> None:
    fields = _field_lines()
    p = sub.add_parser(
        "train",
        help="train one agent into a run folder",
        description=_wrap(
            "Train one agent. Config: defaults < --algo preset < --config file "
            "< --env/--seed/--total-steps < --set FIELD=VALUE."
        ),
        epilog="config fields for --set:\n" + fields,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--algo", help="preset: ddpg, td3-1c, td3, td3-3c, td3-new-layers")
    p.add_argument("--config", type=Path, help="TOML config file (see configs/)")
    p.add_argument(
        "--env",
        dest="env_id",
        help="Gymnasium environment id; with --resume, the run's own id, needed when it "
        "names a module to import (module:Env)",
    )
    p.add_argument("--seed", type=int)
    p.add_argument(
        "--total-steps",
        type=int,
        help="environment steps to train for; with --resume, a larger number extends the "
        "run (exactly as if it had been asked for from the start)",
    )
    p.add_argument("--device", help="cpu, cuda or auto")
    p.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a config field (dotted for nested, e.g. network.hidden=[256,256])",
    )
    p.add_argument("--out", type=Path, help="run folder (default runs/ALGO-ENV-sSEED)")
    p.add_argument(
        "--resume",
        type=Path,
        nargs="+",
        metavar="RUN",
        help="carry on RUN from its latest checkpoint; several RUNs whose configs differ "
        "only in per-agent fields (seed, learning rates, tau, gamma, noise) carry on as one "
        "population, trained as one batched computation (what td3lab compare starts)",
    )
    p.add_argument("--force", action="store_true", help="replace an existing run folder")
    p.add_argument("--threads", type=int, help="PyTorch intra-op threads")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_train)


def _train(args: argparse.Namespace) -> int:
    import torch

    from td3lab.config import resolve, warnings_for
    from td3lab.runfolder.layout import lock_run
    from td3lab.runfolder.paths import check_output_folder
    from td3lab.train.loop import Trainer

    if args.threads is not None:
        if args.threads < 1:
            raise UsageError("--threads must be at least 1")
        torch.set_num_threads(args.threads)
    if args.resume is not None:
        given = [
            f for f in ("algo", "config", "seed", "device", "out") if getattr(args, f) is not None
        ] + (["set"] if args.sets else [])
        if given or args.force:
            raise UsageError(
                "--resume takes its config from the run folder (--total-steps aside, which "
                "extends it); drop the other options"
            )
        runs = args.resume
        seen: dict[Path, Path] = {}
        for run in runs:
            if run.resolve() in seen:
                raise UsageError(f"--resume names {run} twice")
            seen[run.resolve()] = run
        if len(runs) > 1:
            return _train_population(runs, args)
        (run,) = runs
        trainer = Trainer.resume(
            run, progress=not args.no_progress, env_id=args.env_id, total_steps=args.total_steps
        )
        for note in trainer.notes:
            print(f"td3lab: warning: {note}", file=sys.stderr)
        if trainer.extended_from is not None:
            print(
                f"td3lab: extending {run} from {trainer.extended_from:,} to "
                f"{trainer.cfg.total_steps:,} steps",
                file=sys.stderr,
            )
        if trainer.step >= trainer.cfg.total_steps:
            trainer.complete()
            print(f"td3lab: {run} already finished ({trainer.step} steps)", file=sys.stderr)
            return 0
        print(f"td3lab: resuming {run} at step {trainer.step}", file=sys.stderr)
    else:
        cfg = resolve(
            algo=args.algo,
            config_file=args.config,
            sets=args.sets,
            env_id=args.env_id,
            seed=args.seed,
            total_steps=args.total_steps,
            device=args.device,
        )
        out = args.out or Path("runs") / f"{cfg.algo}-{cfg.env_id}-s{cfg.seed}"
        check_output_folder(out, force=args.force)
        if out.is_dir() and any(out.iterdir()) and not args.force:
            raise UsageError(
                f"run folder {out} already exists; use --resume {out} to carry on "
                "or --force to replace it"
            )
        # Everything that can be refused (the environment too) is checked before the folder exists.
        trainer = Trainer(cfg, out, progress=not args.no_progress)
        for warning in warnings_for(cfg):
            print(f"td3lab: warning: {warning}", file=sys.stderr)
        if args.force and out.exists():
            lock_run(out).close()  # refuses to delete a folder that is training
            shutil.rmtree(out)
        print(
            f"td3lab: training {cfg.algo} on {cfg.env_id} (seed {cfg.seed}) into {out}",
            file=sys.stderr,
        )
    return _run(trainer, [trainer], "checkpoint saved", str(trainer.out))


def _run(job: Any, trainers: list[Any], saved: str, resume: str) -> int:
    """Train a run or a population; its exit status, and what to do next."""
    from td3lab.train.loop import Interrupted

    try:
        job.run()
    except RunFailed as e:
        print(f"td3lab: error: {e}", file=sys.stderr)
        return 1
    except Diverged as e:  # run.json says diverged; its last checkpoint is finite
        print(f"td3lab: error: {e}", file=sys.stderr)
        return 3
    except Interrupted as e:
        print(
            f"td3lab: stopped at step {e.step}; {saved}, resume with "
            f"td3lab train --resume {resume}",
            file=sys.stderr,
        )
        return 128 + e.signum
    for trainer in trainers:
        _summary(trainer)
    return 0


def _train_population(runs: list[Path], args: argparse.Namespace) -> int:
    from td3lab.train.population import Population

    for run in runs:
        if not run.is_dir():
            raise UsageError(f"{run} is not a run folder")
    population = Population.resume(
        runs, progress=not args.no_progress, env_id=args.env_id, total_steps=args.total_steps
    )
    for note in population.notes:
        print(f"td3lab: warning: {note}", file=sys.stderr)
    names = ", ".join(str(r) for r in runs)
    extended = population.members[0].extended_from
    if extended is not None:
        print(
            f"td3lab: extending {names} from {extended:,} to {population.cfg.total_steps:,} steps",
            file=sys.stderr,
        )
    if population.step >= population.cfg.total_steps:
        population.complete()
        print(f"td3lab: {names} already finished ({population.step} steps)", file=sys.stderr)
        return 0
    print(
        f"td3lab: training {len(runs)} runs as one population from step {population.step}: {names}",
        file=sys.stderr,
    )
    resume = " ".join(str(r) for r in runs)
    return _run(population, population.members, "checkpoints saved", resume)


def _summary(trainer: Any) -> None:
    """What a finished run gave and where to look next."""
    from td3lab.runfolder import layout
    from td3lab.text import duration

    out, wall = trainer.out, trainer.wall_time()
    best = trainer.counters.best_eval
    lines = [f"td3lab: finished {trainer.step:,} steps in {duration(wall)} into {out}"]
    if trainer.counters.last_eval is not None and best is not None:
        lines.append(
            f"  evaluation return: final {trainer.counters.last_eval:.1f}, best {best[0]:.1f} "
            f"at step {best[1]:,}"
        )
    files = [f"{name}.csv" for name in layout.LOGS]
    files += [layout.BEST] if best is not None else []
    which = "" if best is not None else " --checkpoint last"
    lines += [
        f"  files: {out}/{', '.join(files)}, {layout.CHECKPOINTS}/",
        f"  next: td3lab eval {out}{which} --episodes 100 | td3lab record {out}{which} "
        f"--out video.mp4 | td3lab report {out}",
    ]
    print("\n".join(lines), file=sys.stderr)


def _add_presets(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("presets", help="list the presets and every value they set")
    p.add_argument("name", nargs="?", help="print this preset's TOML file")
    p.set_defaults(func=_presets)


def _presets(args: argparse.Namespace) -> int:
    from td3lab.config import PRESETS, preset_path, resolve

    if args.name:
        print(preset_path(args.name).read_text(), end="")
        return 0
    cfgs = {name: resolve(algo=name) for name in PRESETS}
    columns = [
        ("critics", lambda c: c.n_critics),
        ("delay", lambda c: c.policy_delay),
        (
            "target noise",
            lambda c: (
                f"{c.target_policy_noise}±{c.target_noise_clip}"
                if c.target_policy_noise
                else "none"
            ),
        ),
        ("hidden", lambda c: "-".join(map(str, c.network.hidden))),
        ("activation", lambda c: c.network.activation),
        ("batch norm", lambda c: "yes" if c.network.batch_norm else "no"),
    ]
    rows = [["preset", *(name for name, _ in columns)]]
    rows += [[name, *(str(f(c)) for _, f in columns)] for name, c in cfgs.items()]
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        print("  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)).rstrip())
    shared = cfgs["td3"].to_dict()
    differing = {k for k in shared if any(c.to_dict()[k] != shared[k] for c in cfgs.values())}
    print("\nshared by all presets:")
    for k, v in shared.items():
        if k not in differing:
            print(f"  {k} = {v}")
    print("\nfull values: td3lab presets NAME")
    return 0


def _add_policy_commands(sub: argparse._SubParsersAction) -> None:
    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("run", type=Path, help="run folder, or a checkpoint/policy file")
        p.add_argument("--checkpoint", default="best", help="best (default), last, or a file path")
        p.add_argument(
            "--env",
            dest="env_id",
            help="the file's own environment id, needed when it names a module to import "
            "(module:Env): a file alone never makes td3lab import code",
        )

    p = sub.add_parser("eval", help="evaluate a trained policy; says whether the env is solved")
    common(p)
    p.add_argument("--episodes", type=int, default=100, help="deterministic episodes (default 100)")
    p.add_argument("--seed", type=int, default=0, help="seed of the evaluation episodes")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_eval)

    p = sub.add_parser("record", help="render the policy walking to an .mp4 or .gif")
    common(p)
    p.add_argument("--out", type=Path, required=True, help="FILE.mp4 or FILE.gif")
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-frames", type=int, help="stop after this many frames")
    p.set_defaults(func=_record)

    p = sub.add_parser("export", help="the actor alone: safetensors + JSON, no td3lab needed")
    common(p)
    p.add_argument("--out", type=Path, required=True, help="FILE.safetensors (FILE.json beside)")
    p.set_defaults(func=_export)


def _eval(args: argparse.Namespace) -> int:
    import json

    from td3lab.train.envs import CLI_EVAL_STREAM, episode_seed, reward_threshold
    from td3lab.train.evaluation import evaluate, is_solved
    from td3lab.train.policies import load_agent, policy_file

    if args.episodes < 1:
        raise UsageError("--episodes must be at least 1")
    path = policy_file(args.run, args.checkpoint)
    cfg, agent, _ = load_agent(path, env_id=args.env_id)
    seeds = [episode_seed(args.seed, CLI_EVAL_STREAM, i) for i in range(args.episodes)]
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
        "reward_threshold": threshold,
        "solved": solved,
    }
    if args.json:
        print(json.dumps(summary))
        return 0
    print(f"{cfg.env_id}: {len(r)} episodes from {path}")
    print(f"return {r.mean():.1f} ± {r.std():.1f}  (min {r.min():.1f}, max {r.max():.1f})")
    if threshold is None:
        print("this environment registers no solved threshold")
    elif solved is None:
        print(f"solved threshold {threshold:g}: needs 100 episodes to judge (got {len(r)})")
    else:
        verdict = "SOLVED" if solved else "not solved"
        print(f"{verdict}: threshold {threshold:g} over 100 consecutive episodes")
    return 0


def _record(args: argparse.Namespace) -> int:
    from td3lab.runfolder.paths import refuse_run_files
    from td3lab.train.policies import load_agent, policy_file
    from td3lab.train.record import record_video

    if args.episodes < 1:
        raise UsageError("--episodes must be at least 1")
    if args.out.is_dir():
        raise UsageError(f"--out {args.out} is a folder; name a .mp4 or .gif file")
    refuse_run_files([args.out, args.out.with_name(args.out.name + ".json")])
    cfg, agent, _ = load_agent(policy_file(args.run, args.checkpoint), env_id=args.env_id)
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


def _export(args: argparse.Namespace) -> int:
    from td3lab.runfolder.paths import refuse_run_files
    from td3lab.train.envs import make_env
    from td3lab.train.policies import export_policy, load_agent, policy_file

    if args.out.suffix != ".safetensors":
        raise UsageError("--out must end in .safetensors")
    if args.out.is_dir():
        raise UsageError(f"--out {args.out} is a folder; name a .safetensors file")
    refuse_run_files([args.out, args.out.with_suffix(".json")])
    cfg, agent, _ = load_agent(policy_file(args.run, args.checkpoint), env_id=args.env_id)
    env = make_env(cfg.env_id)
    low, high = env.action_space.low.tolist(), env.action_space.high.tolist()
    out = export_policy(agent, cfg, low, high, args.out)
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    import td3lab

    parser = _Parser(prog="td3lab", description="DDPG and TD3-family agents for continuous control")
    parser.add_argument("--version", action="version", version=f"td3lab {td3lab.__version__}")
    sub = parser.add_subparsers(dest="command", parser_class=_Parser)
    _add_presets(sub)
    _add_train(sub)
    _add_policy_commands(sub)
    compare.register(sub)
    report.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    if argv is None:  # run as a program, not called from Python: jemalloc, if found
        from td3lab.train import allocator

        allocator.reexec_with_jemalloc(sys.argv[1:])
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        args.argv = list(sys.argv[1:] if argv is None else argv)  # what compare records
        if args.command is None:  # bare `td3lab`: what it can do
            parser.print_help()
            return 0
        return args.func(args)
    except UsageError as e:
        message = str(e).splitlines()[0] if str(e) else "invalid input"
        print(f"td3lab: error: {message}", file=sys.stderr)
        return 2
    except OSError as e:  # the machine's, not the user's input: a full disk, a permission
        where = f" ({e.filename})" if e.filename else ""
        print(f"td3lab: error: {e.strerror or e}{where}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())

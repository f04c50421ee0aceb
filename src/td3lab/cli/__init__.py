"""`td3lab` command line: `main`, and what the commands' parsers share. Each command's parser
and handler are in a module of their own here (`presets`, `train`, `eval`, `record`,
`export`, `compare`, `report`), imported when the parser is built."""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import signal
import sys
from collections.abc import Iterator
from pathlib import Path

from td3lab.errors import UsageError


class Parser(argparse.ArgumentParser):
    """argparse whose errors are one line on stderr and exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        command = self.prog.partition(" ")[2]
        raise UsageError(f"{command}: {message}" if command else message)


def width() -> int:
    """The width of help text: the terminal's, within 60 to 118 columns."""
    return max(60, min(shutil.get_terminal_size().columns, 120) - 2)


def wrap(text: str) -> str:
    import textwrap

    return textwrap.fill(text, width=width())


@contextlib.contextmanager
def acting_policy(path: Path) -> Iterator[None]:
    """Around `eval`'s and `record`'s episodes: a policy whose action is not finite
    (`evaluation.check_policy_action`) is the file's fault, one line naming it; numpy's
    overflow warnings on the way there are no news."""
    import numpy as np

    from td3lab.errors import StateError

    try:
        with np.errstate(over="ignore", invalid="ignore"):
            yield
    except StateError as e:
        raise UsageError(f"{path}: {e}") from None


def add_policy_arguments(p: argparse.ArgumentParser) -> None:
    """What eval, record and export take first: the policy, and its environment's id."""
    p.add_argument("run", type=Path, help="run folder, or a checkpoint/policy file")
    p.add_argument("--checkpoint", help="in a run folder: best (default), last, or a file path")
    p.add_argument(
        "--env",
        dest="env_id",
        help="the file's own environment id, needed when it names a module to import "
        "(module:Env): a file alone never makes td3lab import code",
    )


def build_parser() -> argparse.ArgumentParser:
    import td3lab
    from td3lab.cli import compare, export, presets, record, report, train
    from td3lab.cli import eval as evaluate

    parser = Parser(prog="td3lab", description="DDPG and TD3-family agents for continuous control")
    parser.add_argument("--version", action="version", version=f"td3lab {td3lab.__version__}")
    sub = parser.add_subparsers(dest="command", parser_class=Parser)
    for command in (presets, train, evaluate, record, export, compare, report):
        command.register(sub)
    return parser


# What each command imports that a KeyboardInterrupt must not land in: torch's import
# can abort the process on one (a C++ exception), NumPy's half-imported module breaks.
HEAVY = {
    "train": ("torch", "torch._dynamo", "gymnasium"),  # compile's, read as the agent is built
    "eval": ("torch", "gymnasium"),
    "record": ("torch", "gymnasium"),
    "export": ("torch",),
    "report": ("numpy", "matplotlib.figure", "matplotlib.backends.backend_agg"),
}


def import_quietly(command: str | None) -> None:
    """The command's heavy imports with Ctrl-C ending the process as SIGTERM does, then
    Python's Ctrl-C back: from there a KeyboardInterrupt removes any half-written file
    (`runfolder.files`) and `main` says so in one line; training catches it itself
    (`train.signals`) to checkpoint. `compare` keeps Python's Ctrl-C throughout, to stop
    its trainings, and imports torch only where it must (`--workers auto`, populations)."""
    import importlib

    if signal.getsignal(signal.SIGINT) in (signal.SIG_IGN, None):  # `td3lab ... &` from a
        return  # script, or a handler not set from Python: left as it is
    default = signal.signal(signal.SIGINT, signal.SIG_DFL)
    for module in HEAVY.get(command or "", ()):
        importlib.import_module(module)
    signal.signal(signal.SIGINT, default)


def main(argv: list[str] | None = None) -> int:
    if argv is None:  # run as a program, not called from Python: jemalloc, if found
        from td3lab.train import allocator

        allocator.reexec_with_jemalloc(sys.argv[1:])
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        if argv is None:
            import_quietly(args.command)
        args.argv = list(sys.argv[1:] if argv is None else argv)  # what compare records
        if args.command is None:  # bare `td3lab`: what it can do
            parser.print_help()
            return 0
        return args.func(args)
    except UsageError as e:
        message = str(e).splitlines()[0] if str(e) else "invalid input"
        print(f"td3lab: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C before training caught signals, or after: no traceback
        print("td3lab: interrupted", file=sys.stderr)
        return 130  # 128 + SIGINT, as a shell reports it
    except BrokenPipeError:  # `td3lab ... | head`: the reader has what it wanted
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no flush error at exit
        return 141  # 128 + SIGPIPE, as a program killed by it
    except OSError as e:  # the machine's, not the user's input: a full disk, a permission
        where = f" ({e.filename})" if e.filename else ""
        print(f"td3lab: error: {e.strerror or e}{where}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())

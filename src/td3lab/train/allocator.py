"""jemalloc for the `td3lab` command on Linux.

Every PyTorch CPU operator allocates its output, and every oneDNN matrix product its
descriptors and scratchpad: with glibc's malloc that bookkeeping is a large share of a
small product (docs/speed.md has the measurements).

A process cannot change its allocator once it runs, so the command line executes itself
again, once, with jemalloc in LD_PRELOAD: what PyTorch's own launcher does with
`python -m torch.backends.xeon.run_cpu --enable-jemalloc`. The library is the one Ray ships
(td3lab's `ray` and `dev` extras install it) or a system one. `TD3LAB_JEMALLOC=0` keeps
glibc's malloc; `TD3LAB_JEMALLOC=/path/libjemalloc.so` names the library.
"""

from __future__ import annotations

import functools
import importlib.util
import os
import sys
from pathlib import Path

SETTING = "TD3LAB_JEMALLOC"
# Set in the environment of the process that was executed again, so that it never loops.
MARK = "TD3LAB_ALLOCATOR"

SYSTEM_PATHS = (
    "/usr/lib/x86_64-linux-gnu/libjemalloc.so.2",
    "/usr/lib/aarch64-linux-gnu/libjemalloc.so.2",
    "/usr/lib64/libjemalloc.so.2",
    "/usr/local/lib/libjemalloc.so.2",
    "/usr/local/lib/libjemalloc.so",
)


def find_jemalloc() -> str | None:
    """The jemalloc library to preload, or None (disabled, or none found)."""
    setting = os.environ.get(SETTING, "")
    if setting == "0":
        return None
    if setting:
        return setting if os.path.isfile(setting) else None
    prefix = Path(sys.prefix) / "lib"  # a conda environment's own
    candidates = [prefix / "libjemalloc.so.2", prefix / "libjemalloc.so"]
    try:
        spec = importlib.util.find_spec("ray")  # finds the package without importing it
    except (ImportError, ValueError):
        spec = None
    if spec is not None and spec.submodule_search_locations:
        candidates += [Path(p) / "core" / "libjemalloc.so" for p in spec.submodule_search_locations]
    candidates += [Path(p) for p in SYSTEM_PATHS]
    return next((str(p) for p in candidates if p.is_file()), None)


def reexec_with_jemalloc(argv: list[str]) -> None:
    """Replace this process by `python -m td3lab ARGV` with jemalloc preloaded, when that is
    possible and not done yet; otherwise return and run as is."""
    if os.environ.get(MARK):
        return
    env = preload_env()
    if env.get("LD_PRELOAD") == os.environ.get("LD_PRELOAD"):
        return  # no library found, disabled, not Linux, or an allocator preloaded already
    env[MARK] = "1"
    try:
        os.execve(sys.executable, [sys.executable, "-m", "td3lab", *argv], env)
    except OSError:
        return  # run with the system allocator rather than not at all


@functools.cache
def current() -> str:
    """`jemalloc` or `tcmalloc` if that allocator is loaded into this process, else `system`."""
    try:
        maps = Path("/proc/self/maps").read_text()
    except OSError:
        return "system"
    for name in ("jemalloc", "tcmalloc"):
        if f"lib{name}" in maps:
            return name
    return "system"


def preload_env(env: dict[str, str] | None = None) -> dict[str, str]:
    """A copy of `env` (default: this process's) whose processes get jemalloc as the
    `td3lab` command does: unchanged where no library is found, it is disabled, this is not
    Linux, or `LD_PRELOAD` already names jemalloc or tcmalloc."""
    env = dict(os.environ if env is None else env)
    preload = env.get("LD_PRELOAD", "")
    if not sys.platform.startswith("linux") or "jemalloc" in preload or "tcmalloc" in preload:
        return env
    lib = find_jemalloc()
    if lib is not None:
        env["LD_PRELOAD"] = f"{lib}:{preload}" if preload else lib
    return env

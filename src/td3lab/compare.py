"""`td3lab compare`: train every (preset, grid values, seed) into its own run folder.

Each run is a `td3lab train` subprocess. With `--backend local` (the default) they run
here, `--workers` at a time; each limits its PyTorch threads so that workers × threads never
exceeds the cores, because oversubscribed trainings slow each other down far more than they
gain (two 2-thread trainings on 2 cores ran about 10x slower than one). With `--backend ray`
each run is one Ray task on a cluster (`td3lab.ray_backend`). Rerunning the same command
skips finished runs and resumes unfinished ones with `td3lab train --resume`.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from td3lab.errors import UsageError
from td3lab.report.format import duration

# How a run is trained: `td3lab train` in a fresh interpreter. Tests point this elsewhere.
TRAIN_COMMAND = [sys.executable, "-m", "td3lab", "train"]
POLL_S = 0.2
INTERRUPT_GRACE_S = 30.0
DEFAULT_PROGRESS_S = 60.0


@dataclass
class Planned:
    """One run of the comparison and what its folder holds now."""

    algo: str
    seed: int
    grid: list[tuple[str, str]]  # (field, value as given on the command line)
    folder: Path
    config: dict[str, Any]
    state: str = "new"  # new, finished or unfinished

    @property
    def label(self) -> str:
        grid = f" ({', '.join(f'{k}={v}' for k, v in self.grid)})" if self.grid else ""
        return f"{self.algo}{grid} seed {self.seed}"

    @property
    def total_steps(self) -> int:
        total = self.config.get("total_steps", 0)
        return total if isinstance(total, int) else 0

    @property
    def sets(self) -> list[str]:
        return [f"{k}={v}" for k, v in self.grid]


def cpu_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def split_values(text: str) -> list[str]:
    """Split `v1,v2,...` on the commas that are not inside [...], {...} or quotes."""
    values, depth, quote, current = [], 0, "", []
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            values.append("".join(current).strip())
            current = []
            continue
        current.append(ch)
    values.append("".join(current).strip())
    return values


def parse_grid(items: list[str], sets: list[str]) -> list[tuple[str, list[str]]]:
    """`--grid FIELD=v1,v2` options as (field, [values]), rejecting what cannot be crossed."""
    grid: list[tuple[str, list[str]]] = []
    set_fields = {s.split("=", 1)[0].strip() for s in sets}
    for item in items:
        name, sep, raw = item.partition("=")
        name = name.strip()
        if not sep or not name or not raw.strip():
            raise UsageError(f"--grid expects FIELD=v1,v2,..., got '{item}'")
        if name in ("algo", "seed"):
            raise UsageError(f"--grid {name}: use --{name}s for that")
        if name in (g[0] for g in grid):
            raise UsageError(f"--grid {name} is given twice")
        if name in set_fields:
            raise UsageError(f"'{name}' is in both --set and --grid")
        values = split_values(raw)
        if any(not v for v in values):
            raise UsageError(f"--grid {name}: empty value in '{raw}'")
        if len(set(values)) != len(values):
            raise UsageError(f"--grid {name}: a value is repeated in '{raw}'")
        grid.append((name, values))
    return grid


def parse_seeds(text: str) -> list[int]:
    """`0,1,2` or `0-4` (inclusive) or a mix; seeds are non-negative and distinct."""
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        try:
            if "-" in part[1:]:
                lo, hi = part.split("-", 1)
                seeds += range(int(lo), int(hi) + 1)
            else:
                seeds.append(int(part))
        except ValueError:
            raise UsageError(f"--seeds expects numbers like 0,1,2 or 0-4, got '{text}'") from None
    if not seeds or any(s < 0 for s in seeds):
        raise UsageError(f"--seeds expects non-negative seeds, got '{text}'")
    if len(set(seeds)) != len(seeds):
        raise UsageError(f"--seeds repeats a seed: '{text}'")
    return seeds


def _slug(value: str) -> str:
    text = value.strip().strip("[]").replace(",", "-").replace(" ", "")
    return "".join(c if c.isalnum() or c in "._+-" else "_" for c in text) or "_"


def folder_name(algo: str, grid: list[tuple[str, str]], seed: int) -> str:
    """`td3-3c__seed0`, or with grid values `td3__actor_lr=0.0003__seed0`."""
    return "__".join([algo, *(f"{k}={_slug(v)}" for k, v in grid), f"seed{seed}"])


def _crossed(grid: list[tuple[str, list[str]]]) -> list[list[tuple[str, str]]]:
    combos: list[list[tuple[str, str]]] = [[]]
    for name, values in grid:
        combos = [c + [(name, v)] for c in combos for v in values]
    return combos


def plan(args: argparse.Namespace) -> list[Planned]:
    """Every run of the comparison, each config resolved (so validated) before any starts."""
    from td3lab.config import PRESETS, resolve

    algos = [a.strip() for a in args.algos.split(",") if a.strip()]
    if not algos:
        raise UsageError("--algos names no preset")
    unknown = [a for a in algos if a not in PRESETS]
    if unknown:
        raise UsageError(
            f"unknown preset(s) {', '.join(unknown)} (choose from {', '.join(PRESETS)})"
        )
    if len(set(algos)) != len(algos):
        raise UsageError("--algos repeats a preset")
    seeds = parse_seeds(args.seeds)
    grid = parse_grid(args.grid, args.sets)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is a file; name a folder for the run folders")
    planned, names = [], set()
    for algo in algos:
        for combo in _crossed(grid):
            for seed in seeds:
                cfg = resolve(
                    algo=algo,
                    config_file=args.config,
                    sets=[*args.sets, *(f"{k}={v}" for k, v in combo)],
                    env_id=args.env_id,
                    seed=seed,
                    total_steps=args.total_steps,
                    device=getattr(args, "device", None),
                )
                name = folder_name(algo, combo, seed)
                if name in names:
                    raise UsageError(f"two grid values give the same run folder name '{name}'")
                names.add(name)
                planned.append(Planned(algo, seed, combo, out / name, _json(cfg.to_dict())))
    for p in planned:
        p.state = _folder_state(p)
    return planned


def config_warnings(runs: list[Planned]) -> list[str]:
    """Each config warning (`config.warnings_for`) once, with how many runs it concerns."""
    from td3lab.config import from_dict, warnings_for

    found: dict[str, int] = {}
    for p in runs:
        for w in warnings_for(from_dict(p.config)):
            found[w] = found.get(w, 0) + 1
    return [f"{w} ({n} of {len(runs)} runs)" for w, n in found.items()]


def _json(value: Any) -> Any:
    """The value as config.json stores it (tuples become lists, and so on)."""
    return json.loads(json.dumps(value))


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def _folder_state(p: Planned) -> str:
    folder = p.folder
    if not folder.exists() or (folder.is_dir() and not any(folder.iterdir())):
        return "new"
    if not folder.is_dir():
        raise UsageError(f"{folder} exists and is not a folder")
    try:
        with open(folder / "config.json", encoding="utf-8") as f:
            existing = json.load(f)
    except FileNotFoundError:
        raise UsageError(
            f"{folder} exists but holds no config.json: not a run folder; move it away"
        ) from None
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise UsageError(
            f"{folder / 'config.json'} is not valid JSON; move the folder away"
        ) from None
    old, new = _flat(existing), _flat(p.config)
    # Only fields both know are compared, so that a td3lab that adds a field can still resume.
    for key in sorted(old.keys() & new.keys()):
        if old[key] != new[key]:
            raise UsageError(
                f"{folder} holds a run with {key}={json.dumps(old[key])}, this comparison asks "
                f"for {json.dumps(new[key])}; use another --out or move the folder away"
            )
    status = _status(folder)
    done = status.get("status") == "finished" and status.get("steps_done") == p.config.get(
        "total_steps"
    )
    return "finished" if done else "unfinished"


def _status(folder: Path) -> dict[str, Any]:
    try:
        with open(folder / "run.json", encoding="utf-8") as f:
            status = json.load(f)
    except (OSError, ValueError, RecursionError):
        return {}
    return status if isinstance(status, dict) else {}


def last_row(path: Path) -> dict[str, str] | None:
    """The last complete row of a CSV, read from its end (the file may be growing)."""
    try:
        with open(path, "rb") as f:
            header = f.readline().decode(errors="replace")
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - 8192))
            tail = f.read().decode(errors="replace")
    except OSError:
        return None
    lines = tail.split("\n")[:-1]  # the part after the last newline is not a row yet
    if not lines or (len(lines) == 1 and size <= len(header)):
        return None
    names = next(csv.reader([header]), [])
    values = next(csv.reader([lines[-1]]), [])
    if len(values) != len(names) or values == names:
        return None
    return dict(zip(names, values, strict=True))


def number(value: Any) -> float | None:
    """A finite number, or None."""
    try:
        x = float(value)
    except (TypeError, ValueError, OverflowError):
        return None
    return x if math.isfinite(x) else None


# A checkpoint's file name (td3lab.checkpoint writes them; importing it would import torch).
CHECKPOINT_NAME = re.compile(r"^step-(\d+)\.safetensors$")


def resume_step(folder: Path) -> int:
    """The step a run carries on from: its latest checkpoint's (0 without one). Read from
    the file names alone: the rows after it are written again."""
    steps = [
        int(m.group(1))
        for p in (folder / "checkpoints").glob("step-*.safetensors")
        if (m := CHECKPOINT_NAME.match(p.name))
    ]
    return max(steps, default=0)


def read_progress(folder: Path) -> dict[str, Any]:
    """Steps done, and the last evaluation, from what the training has written so far."""
    steps = 0
    for name in ("episodes.csv", "train.csv"):
        row = last_row(folder / name)
        if row and number(row.get("step")) is not None:
            steps = max(steps, int(number(row["step"]) or 0))
    status = _status(folder)
    if isinstance(status.get("steps_done"), int):
        steps = max(steps, status["steps_done"])
    row = last_row(folder / "evals.csv")
    return {
        "steps": steps,
        "eval": number(row.get("return_mean")) if row else None,
        "eval_step": int(number(row.get("step")) or 0) if row else None,
    }


def train_args(
    p: Planned,
    args: argparse.Namespace,
    threads: int,
    folder: Path | str | None = None,
    config: Path | str | None = None,
    state: str | None = None,
) -> list[str]:
    """The arguments of `td3lab train` for this run (after `train`). `folder`, `config` and
    `state` stand in for the run folder, the --config file and the folder's state where the
    run trains somewhere else (a Ray node); by default they are this machine's."""
    folder = p.folder if folder is None else folder
    config = args.config if config is None else config
    common = ["--threads", str(threads), "--no-progress"]
    if (state or p.state) == "unfinished":
        # The folder's config.json is the config; train refuses any other option with it
        # but --env, which a module:Env id needs (the user's word, not the folder's).
        env = ["--env", args.env_id] if args.env_id is not None else []
        return ["--resume", str(folder), *env, *common]
    argv = ["--algo", p.algo, "--seed", str(p.seed), "--out", str(folder)]
    if config is not None:
        argv += ["--config", str(config)]
    if args.env_id is not None:
        argv += ["--env", args.env_id]
    if args.total_steps is not None:
        argv += ["--total-steps", str(args.total_steps)]
    if getattr(args, "device", None) is not None:
        argv += ["--device", args.device]
    for item in [*args.sets, *p.sets]:
        argv += ["--set", item]
    return argv + common


def train_argv(p: Planned, args: argparse.Namespace, threads: int) -> list[str]:
    return [*TRAIN_COMMAND, *train_args(p, args, threads)]


def _child_env(threads: int) -> dict[str, str]:
    env = dict(os.environ)
    # Every thread pool of the child, not only PyTorch's intra-op one, gets the same limit.
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        env[var] = str(threads)
    # The child must import the same td3lab as this process, installed or not.
    src = str(Path(__file__).resolve().parent.parent)
    env["PYTHONPATH"] = os.pathsep.join([src, *filter(None, [env.get("PYTHONPATH")])])
    return env


def _last_line(path: Path) -> str:
    try:
        lines = [ln.strip() for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    return lines[-1][:200] if lines else ""


def _steps(p: Planned) -> str:
    status = _status(p.folder)
    done = status.get("steps_done", 0)
    total = p.config.get("total_steps", "?")
    return f"{done:,}/{total:,}" if isinstance(done, int) and isinstance(total, int) else "?"


def _threads(args: argparse.Namespace, cores: int, workers: int) -> int:
    """Threads per training: --threads, else the cores split among the workers that run."""
    if args.workers < 1:
        raise UsageError("--workers must be at least 1")
    if args.workers > cores:
        raise UsageError(
            f"--workers {args.workers} exceeds the {cores} CPU core(s) this process may use"
        )
    if args.threads is None:
        return max(1, cores // workers)
    if args.threads < 1:
        raise UsageError("--threads must be at least 1")
    if args.workers * args.threads > cores:
        raise UsageError(
            f"--workers {args.workers} × --threads {args.threads} exceeds the {cores} CPU "
            "core(s); oversubscribed trainings run many times slower"
        )
    return args.threads


class JobProgress:
    """What a long comparison shows while it runs: for each running run its steps, steps/s,
    last evaluation and ETA, and for the whole job the steps done, the rate and the ETA.
    A bar on a terminal; otherwise (a log, `make train > job.log`) one block of lines
    every `every` seconds. Rates are measured from what each run has written so far."""

    def __init__(self, runs: list[Planned], every: float) -> None:
        self.every = every
        self.todo = [p for p in runs if p.state != "finished"]
        self.start = {p.folder: resume_step(p.folder) for p in self.todo}
        self.total = sum(p.total_steps - self.start[p.folder] for p in self.todo)
        # (time, steps) of each run when first seen and when first seen to have moved on
        self.seen: dict[Path, tuple[float, int]] = {}
        self.moving: dict[Path, tuple[float, int]] = {}
        self.job_first: tuple[float, int] | None = None  # (time, steps) of the job's first step
        self.last = time.monotonic()
        self.projected = False
        self.bar = None
        if every > 0 and sys.stdout.isatty():
            from tqdm import tqdm

            self.bar = tqdm(
                total=self.total, unit="step", dynamic_ncols=True, smoothing=0.1, file=sys.stdout
            )

    def _run(self, p: Planned, now: float) -> dict[str, Any]:
        """A run's progress; its rate from the first step it was seen to take (so that the
        start of a process, its imports and compiling, do not count as training)."""
        progress = read_progress(p.folder)
        first = self.seen.setdefault(p.folder, (now, progress["steps"]))
        if progress["steps"] != first[1] and p.folder not in self.moving:
            self.moving[p.folder] = (now, progress["steps"])
        since, base = self.moving.get(p.folder, (now, progress["steps"]))
        done = progress["steps"] - base
        progress["steps_per_s"] = done / (now - since) if done > 0 and now > since else None
        return progress

    def tick(self, running: list[Planned]) -> None:
        """Called from the loop; draws when the interval has passed (a bar: every second).
        What the runs write is read as it is being written: nothing it holds may stop the
        job, so a row that cannot be read shows as no progress."""
        try:
            self._tick(running)
        except Exception:  # noqa: BLE001 - a display, never a reason to abandon trainings
            pass

    def _tick(self, running: list[Planned]) -> None:
        """The job's rate is over the whole job so far, starts and evaluations included."""
        now = time.monotonic()
        interval = 1.0 if self.bar is not None else self.every
        if not self.every or now - self.last < interval:
            return
        self.last = now
        states = {p.folder: self._run(p, now) for p in running}
        steps = {
            p.folder: (states[p.folder] if p.folder in states else read_progress(p.folder))["steps"]
            for p in self.todo
        }
        done = sum(max(0, steps[p.folder] - self.start[p.folder]) for p in self.todo)
        if done and self.job_first is None:
            self.job_first = (now, done)
        rate = None
        if self.job_first is not None and now > self.job_first[0] and done > self.job_first[1]:
            rate = (done - self.job_first[1]) / (now - self.job_first[0])
        measured = now - self.job_first[0] if self.job_first else 0.0
        if rate and not self.projected and measured >= min(30.0, 2 * self.every):
            self.projected = True
            self.say(projection_line(done, self.total, rate))
        runs = [self._line(p, states[p.folder]) for p in running]
        if self.bar is not None:
            self.bar.n = min(done, self.total)
            self.bar.set_postfix_str(" | ".join(runs), refresh=False)
            self.bar.refresh()
            return
        print(job_line(done, self.total, rate), flush=True)
        for line in runs:
            print(f"  {line}", flush=True)

    @staticmethod
    def _line(p: Planned, s: dict[str, Any]) -> str:
        total, rate = p.total_steps, s["steps_per_s"]
        line = f"{p.label}: {s['steps']:,}/{total:,} steps"
        line += f", {rate:,.0f} steps/s" if rate else ", — steps/s"
        if s["eval"] is not None:
            line += f", last eval {s['eval']:.1f} at step {s['eval_step']:,}"
        else:
            line += ", no evaluation yet"
        eta = (total - s["steps"]) / rate if rate else None
        return f"{line}, ETA {duration(eta)}"

    def say(self, text: str) -> None:
        """A line that must not be drawn over by the bar."""
        if self.bar is not None:
            self.bar.write(text, file=sys.stdout)
        else:
            print(text, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def job_line(done: int, total: int, rate: float | None) -> str:
    """`progress: 12,000/3,000,000 steps (0.4%), 395 steps/s, ETA 2 h 06 min`."""
    share = f"{100 * done / total:.1f}%" if total else "—"
    line = f"progress: {done:,}/{total:,} steps ({share})"
    line += f", {rate:,.0f} steps/s" if rate else ", — steps/s"
    eta = (total - done) / rate if rate else None
    return f"{line}, ETA {duration(eta)}"


def projection_line(done: int, total: int, rate: float) -> str:
    """Said once, at the job's first measured rate: how long the whole job will take."""
    return (
        f"td3lab compare: projected total {duration(total / rate)} for {total:,} steps at "
        f"the first measured {rate:,.0f} steps/s; ETA now {duration((total - done) / rate)}"
    )


class Tally:
    """What became of each run: one line as each ends, then the summary and exit status."""

    def __init__(self, runs: list[Planned], out: Path) -> None:
        self.total = len(runs)
        self.out = out
        self.logs = out / "logs"
        self.done = 0
        self.results: dict[str, list[Planned]] = {
            "finished": [],
            "skipped": [],
            "stopped": [],
            "failed": [],
        }
        self.notes: list[str] = []  # extra summary lines (the Ray backend's retries)
        self.say = lambda text: print(text, flush=True)  # a progress bar's, while there is one

    def report(self, p: Planned, text: str) -> None:
        self.done += 1
        self.say(f"[{self.done}/{self.total}] {p.label}: {text}")

    def skip_finished(self, runs: list[Planned]) -> None:
        for p in runs:
            if p.state == "finished":
                self.results["skipped"].append(p)
                self.report(p, f"already finished ({_steps(p)} steps), skipped")

    def ended(
        self, p: Planned, ok: bool, elapsed: str, why: str, exit_text: str, suffix: str = ""
    ) -> None:
        """Judge a run that ended by its run.json, as `td3lab train` left it."""
        status = _status(p.folder)
        if ok and status.get("status") == "finished":
            self.results["finished"].append(p)
            self.report(p, f"finished ({_steps(p)} steps) in {elapsed}{suffix}")
        elif status.get("status") == "interrupted":
            # Stopped by a signal after a checkpoint: the next compare resumes it.
            self.results["stopped"].append(p)
            self.report(p, f"stopped by a signal at {_steps(p)} steps after {elapsed}{suffix}")
        else:
            self.results["failed"].append(p)
            log = self.logs / f"{p.folder.name}.log"
            self.report(
                p,
                f"FAILED ({exit_text}, {status.get('status', 'no run.json')}, "
                f"{_steps(p)} steps) after {elapsed}{suffix}: {why} [log: {log}]",
            )

    def summary(self) -> int:
        r = self.results
        print(
            f"td3lab compare: {len(r['finished'])} trained, {len(r['skipped'])} skipped "
            f"(already finished), {len(r['stopped'])} stopped, {len(r['failed'])} failed",
            flush=True,
        )
        for line in self.notes:
            print(f"  {line}")
        for p in r["failed"]:
            log = self.logs / (p.folder.name + ".log")
            print(f"  failed: {p.label} -> {p.folder} (log: {log})")
        if r["stopped"] or r["failed"]:
            print("  rerun the same command to resume unfinished runs")
        print(f"  report: td3lab report {self.out}", flush=True)
        return 1 if r["stopped"] or r["failed"] else 0


RAY_ONLY = {
    "address": "--address",
    "max_concurrent": "--max-concurrent",
    "max_retries": "--max-retries",
    "transfer": "--transfer",
}


def _check_backend_options(args: argparse.Namespace) -> None:
    backend = getattr(args, "backend", "local")
    if backend == "local":
        given = [flag for key, flag in RAY_ONLY.items() if getattr(args, key, None) is not None]
        if given:
            raise UsageError(f"{given[0]} applies to --backend ray only")
    elif getattr(args, "workers", None) is not None:
        raise UsageError("--workers applies to --backend local; with Ray use --max-concurrent")


def run_compare(args: argparse.Namespace) -> int:
    _check_backend_options(args)
    if getattr(args, "backend", "local") == "ray":
        return ray_backend().run_compare_ray(args)
    return _run_local(args)


RAY_INSTALL_HINT = "--backend ray needs Ray, an optional extra: pip install 'td3lab[ray]'"


def ray_backend() -> Any:
    """td3lab.ray_backend, imported only here: Ray is an optional extra (and slow to import)."""
    try:
        import ray  # noqa: F401
    except ImportError:
        raise UsageError(RAY_INSTALL_HINT) from None
    from td3lab import ray_backend as backend

    return backend


def _run_local(args: argparse.Namespace) -> int:
    if args.workers is None:
        args.workers = 1
    cores = cpu_cores()
    _threads(args, cores, args.workers)  # refuse an impossible split before planning
    every = progress_every(args)
    runs = plan(args)
    out = Path(args.out)
    todo = [p for p in runs if p.state != "finished"]
    counts = {s: sum(p.state == s for p in runs) for s in ("finished", "unfinished", "new")}
    workers = max(1, min(args.workers, len(todo)))
    threads = _threads(args, cores, workers)
    plan_text = f"{workers} worker(s) × {threads} thread(s) on {cores} core(s)"
    print(
        f"td3lab compare: {len(runs)} run(s) into {out}: {counts['finished']} finished, "
        f"{counts['unfinished']} unfinished, {counts['new']} new; "
        + (plan_text if todo else "nothing to run"),
        flush=True,
    )
    for warning in config_warnings(runs):
        print(f"td3lab compare: warning: {warning}", file=sys.stderr, flush=True)
    if args.dry_run:
        for p in runs:
            print(f"  {p.label}: {p.state} -> {p.folder}")
        return 0

    env = _child_env(threads)
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    lock = _lock(out)  # held until this process exits
    if todo:
        shown = f"progress every {every:g} s" if every else "no progress lines"
        print(f"  each run's log: {logs}/RUN.log; {shown}", flush=True)

    tally = Tally(runs, out)
    progress = JobProgress(runs, every)
    tally.say = progress.say
    tally.skip_finished(runs)

    pending = deque(todo)
    running: dict[subprocess.Popen, tuple[Planned, float, Path]] = {}
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        while pending or running:
            while pending and len(running) < workers:
                p = pending.popleft()
                log = logs / f"{p.folder.name}.log"
                argv = train_argv(p, args, threads)
                with open(log, "a", encoding="utf-8") as f:
                    f.write(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(argv)}\n")
                    f.flush()
                    proc = subprocess.Popen(
                        argv,
                        stdout=f,
                        stderr=subprocess.STDOUT,
                        stdin=subprocess.DEVNULL,
                        env=env,
                    )
                running[proc] = (p, time.monotonic(), log)
            time.sleep(POLL_S)
            progress.tick([p for p, _, _ in running.values()])
            for proc in [q for q in running if q.poll() is not None]:
                p, started, log = running.pop(proc)
                elapsed = duration(time.monotonic() - started)
                tally.ended(
                    p, proc.returncode == 0, elapsed, _last_line(log), f"exit {proc.returncode}"
                )
    except KeyboardInterrupt:
        _stop(running)
        print(
            f"td3lab compare: interrupted; {len(running)} run(s) stopped. "
            "Rerun the same command to continue.",
            file=sys.stderr,
        )
        return 130
    finally:
        progress.close()
        signal.signal(signal.SIGTERM, previous)
        if lock is not None:
            lock.close()
    return tally.summary()


def progress_every(args: argparse.Namespace) -> float:
    every = getattr(args, "progress_every", None)
    every = DEFAULT_PROGRESS_S if every is None else every
    if not (math.isfinite(every) and every >= 0):
        raise UsageError("--progress-every must be a number of seconds, 0 or more")
    return every


def _lock(out: Path) -> Any:
    """An exclusive lock on OUT: two compares resuming the same run would both write it."""
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        return None
    f = open(out / "logs" / "compare.lock", "w")  # kept open: the lock lives as long as the file
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        raise UsageError(f"another td3lab compare is running on {out}") from None
    return f


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def _stop(running: dict[subprocess.Popen, Any]) -> None:
    """Let the trainings stop themselves (they record their status on SIGINT), then kill."""
    deadline = time.monotonic() + 2.0
    # A Ctrl-C in the terminal has reached the children already; give them a moment first.
    while time.monotonic() < deadline and any(p.poll() is None for p in running):
        time.sleep(POLL_S)
    for proc in running:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
    deadline = time.monotonic() + INTERRUPT_GRACE_S
    for proc in running:
        try:
            proc.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "compare",
        help="train several presets (and grid values) over several seeds",
        description="Train every (preset, grid values, seed) into its own run folder under "
        "--out, with --workers local processes (--backend local) or as tasks on a Ray "
        "cluster (--backend ray). Rerun the same command to skip finished runs and continue "
        "unfinished ones. Then: td3lab report OUT.",
    )
    p.add_argument("--algos", required=True, help="comma-separated presets, e.g. ddpg,td3,td3-3c")
    p.add_argument("--seeds", default="0", help="seeds: 0,1,2 or 0-4 (default 0)")
    p.add_argument("--env", dest="env_id", help="Gymnasium environment id (default: the preset's)")
    p.add_argument("--total-steps", type=int, help="environment steps per run")
    p.add_argument("--config", type=Path, help="TOML config file applied to every run")
    p.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="config override for every run (repeatable)",
    )
    p.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="FIELD=V1,V2,...",
        help="cross these values of a config field with the presets and seeds (repeatable); "
        "list values keep their brackets: network.hidden=[64,64],[256,256]",
    )
    p.add_argument("--device", help="cpu, cuda or auto for every new run (default: the preset's)")
    p.add_argument(
        "--out", type=Path, default=Path("runs/compare"), help="parent of the run folders"
    )
    p.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="local: a pool of processes on this machine (default); ray: one Ray task per run",
    )
    p.add_argument("--workers", type=int, help="local: trainings at once (default 1)")
    p.add_argument(
        "--threads",
        type=int,
        help="PyTorch threads per training (local default: cores // workers; ray default 1, "
        "and the CPUs each task declares)",
    )
    ray = p.add_argument_group("--backend ray (docs/ray.md)")
    ray.add_argument(
        "--address",
        help="auto, or HOST:PORT of the head node (default: RAY_ADDRESS, else the cluster "
        "started on this machine, else a Ray instance on this machine alone)",
    )
    ray.add_argument("--max-concurrent", type=int, help="at most this many runs at once")
    ray.add_argument(
        "--max-retries",
        type=int,
        help="retries of a run whose process or node dies (default 3); each resumes from "
        "the last checkpoint that reached --out",
    )
    ray.add_argument(
        "--transfer",
        choices=("auto", "stream", "shared"),
        help="how run folders reach --out: stream (sent back at each checkpoint and at the "
        "end), shared (every node sees --out at the same path), auto (default: shared where "
        "the node sees it)",
    )
    p.add_argument(
        "--progress-every",
        type=float,
        metavar="SECONDS",
        help="progress of the job and of each running run this often, when not on a terminal "
        "(default 60; a terminal gets a bar; 0: none)",
    )
    p.add_argument("--dry-run", action="store_true", help="print the plan and start nothing")
    p.set_defaults(func=run_compare)

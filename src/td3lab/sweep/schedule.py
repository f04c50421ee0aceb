"""When and where a sweep's jobs train: their order (the most work left first, from each
step's cost), and this machine's cores and memory shared among the workers."""

from __future__ import annotations

import contextlib
import functools
import math
import os
from typing import Any

from td3lab.errors import UsageError
from td3lab.runfolder import layout
from td3lab.sweep.options import CompareOptions
from td3lab.sweep.plan import Planned

DEFAULT_PROGRESS_S = 60.0


def cpu_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def longest_first(
    jobs: list[list[Planned]], todo: list[Planned], local: bool
) -> list[list[Planned]]:
    """Seed by seed as `plan` orders the runs, and within a seed the job with the most work
    left first: the slowest trainings start early instead of running alone at the end of
    the sweep beside idle workers (a population's seed is its first member's). `local`:
    the environments' sizes count too; a Ray driver, which need not have the nodes'
    environments, counts the hidden layers alone."""
    from td3lab.config import from_dict

    rank: dict[int, int] = {}
    for p in todo:
        rank.setdefault(p.seed, len(rank))
    dims: dict[str, tuple[int, int]] = {}

    def work(p: Planned) -> float:
        cfg = from_dict(p.config)
        if cfg.env_id not in dims:
            dims[cfg.env_id] = (0, 0)
            if local:
                # An order is no reason to refuse a sweep: a training reports a broken
                # environment itself.
                with contextlib.suppress(Exception):
                    dims[cfg.env_id] = env_dims(cfg.env_id)
        left = max(0, p.total_steps - layout.resume_step(p.folder))
        return left * step_cost(cfg, *dims[cfg.env_id])

    def key(job: list[Planned]) -> tuple[int, float, int]:
        return rank[job[0].seed], -sum(work(p) for p in job), todo.index(job[0])

    return sorted(jobs, key=key)


def step_cost(cfg: Any, obs_dim: int, act_dim: int) -> float:
    """Multiply-adds of one environment step's update, counted from the network sizes: it
    orders the dear presets as their measured speeds do (docs/speed.md). Each critic update
    runs the target actor, every target critic, and every critic forward and backward;
    every `policy_delay` updates the actor goes forward and backward through a critic."""
    from td3lab.train.memory import network_parameters

    actor, critic = network_parameters(cfg, obs_dim, act_dim)
    critic_update = actor + 4 * cfg.n_critics * critic
    actor_update = 3 * (actor + critic) / cfg.policy_delay
    return cfg.batch_size * (critic_update + actor_update)


@functools.cache
def env_dims(env_id: str) -> tuple[int, int]:
    """Observation and action sizes of the user's own environment (--env, --config), made
    once per process however many plans ask."""
    from td3lab.train.envs import make_env

    env = make_env(env_id)
    try:
        return env.observation_space.shape[0], env.action_space.shape[0]
    finally:
        env.close()


def auto_workers(jobs: list[list[Planned]], cores: int, threads: int | None) -> int:
    """`--workers auto`: up to one training per core (per --threads cores), no more than
    there are jobs or than fit in memory together; one where a job trains on a GPU, as
    several processes sharing one were not measured (docs/speed.md, "Trainings side by
    side"). The configs are the user's own (--env, --config), so their envs may be made."""
    import torch

    from td3lab.config import from_dict
    from td3lab.train.memory import PROCESS, available_host, need
    from td3lab.train.runinfo import resolve_device

    cpu = torch.device("cpu")
    largest = 0
    for job in jobs:
        cfg = from_dict(job[0].config)
        if resolve_device(cfg.device).type != "cpu":
            return 1
        one = need(cfg, *env_dims(cfg.env_id))
        largest = max(largest, one.times(len(job)).host(cpu) + PROCESS)
    n = max(1, min(len(jobs), cores // (threads or 1)))
    room = available_host()
    if room is not None and largest:
        n = min(n, max(1, room // largest))
    return n


def threads_per_run(options: CompareOptions, cores: int, workers: int) -> int:
    """Threads per training: --threads, else the cores split among the workers that run.
    `--workers auto` asks for no more workers than --threads leaves cores for."""
    auto = options.workers == "auto"
    if not auto and options.workers < 1:
        raise UsageError("--workers must be at least 1")
    if not auto and options.workers > cores:
        raise UsageError(
            f"--workers {options.workers} exceeds the {cores} CPU core(s) this process may use"
        )
    if options.threads is None:
        return max(1, cores // workers)
    if options.threads < 1:
        raise UsageError("--threads must be at least 1")
    if (1 if auto else options.workers) * options.threads > cores:
        asked = (
            f"--threads {options.threads}"
            if auto
            else (f"--workers {options.workers} × --threads {options.threads}")
        )
        raise UsageError(
            f"{asked} exceeds the {cores} CPU core(s); oversubscribed trainings run many "
            "times slower"
        )
    return options.threads


def progress_every(options: CompareOptions) -> float:
    every = options.progress_every
    every = DEFAULT_PROGRESS_S if every is None else every
    if not (math.isfinite(every) and every >= 0):
        raise UsageError("--progress-every must be a number of seconds, 0 or more")
    return every

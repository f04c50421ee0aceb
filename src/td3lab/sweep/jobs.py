"""The jobs of a sweep: its runs to train, alone or grouped into populations (K runs as one
batched computation, docs/populations.md), in the order they start (`schedule`)."""

from __future__ import annotations

import math
from typing import Any

from td3lab.errors import UsageError
from td3lab.runfolder import layout
from td3lab.sweep import schedule
from td3lab.sweep.options import CompareOptions
from td3lab.sweep.plan import Planned


def populations(
    todo: list[Planned], options: CompareOptions, local: bool = True
) -> list[list[Planned]]:
    """The jobs of a sweep: its unfinished runs grouped into populations (one job each),
    or each run alone with `--population off`. `auto` forms new populations where they
    pay (`population_pays`), `on` wherever they can be formed.

    Runs share a population when their configs differ only in `config.PER_AGENT`; every
    other difference makes separate populations, never a wrong one. A population that has
    started (its members' run.json name it) is formed again exactly, so that it resumes
    exactly; a run started alone stays alone. New runs are split into populations of
    sizes as even as possible, at most `--max-population` or as many as fit in memory
    (`local`: this machine's; a Ray cluster's nodes check their own)."""
    from td3lab.config import from_dict, population_key

    mode = options.population or "auto"
    cap = options.max_population
    if cap is not None and cap < 1:
        raise UsageError("--max-population must be at least 1")
    if mode == "off" or not todo:
        _check_alone_fits(todo, local)
        return schedule.longest_first([[p] for p in todo], todo, local)
    groups: dict[str, list[Planned]] = {}
    for p in todo:
        groups.setdefault(population_key(p.config), []).append(p)
    jobs = []
    for group in groups.values():
        fresh, started = _started(group)
        jobs += started
        if not fresh:
            continue
        cfg = from_dict(fresh[0].config)
        if cfg.policy_checkpoints and len(fresh) > 1:  # each run trains alone
            if mode == "on":
                raise UsageError(
                    "--population on: policy_checkpoints trains each run alone (its "
                    "episodes end at different steps); use --population auto or off"
                )
            jobs += [[p] for p in fresh]
            continue
        if mode == "auto" and not population_pays(cfg):
            jobs += [[p] for p in fresh]
            continue
        jobs += _split(fresh, _fits(cfg, len(fresh), cap, local))
    _check_alone_fits([job[0] for job in jobs if len(job) == 1], local)
    return schedule.longest_first(jobs, todo, local)


def _check_alone_fits(runs: list[Planned], local: bool) -> None:
    """Refuse with one line, before anything trains, a run that alone would not fit in
    this machine's memory (a Ray cluster's nodes check their own)."""
    if not local or not runs:
        return
    import json

    from td3lab.config import from_dict
    from td3lab.train.memory import check_fits
    from td3lab.train.runinfo import resolve_device

    seen = set()
    for p in runs:
        key = json.dumps({**p.config, "seed": 0}, sort_keys=True, default=str)  # any seed
        if key in seen:
            continue
        seen.add(key)
        cfg = from_dict(p.config)
        try:
            obs_dim, act_dim = schedule.env_dims(cfg.env_id)
        except Exception:  # noqa: BLE001 - a training reports a broken environment itself
            continue
        try:
            check_fits(cfg, obs_dim, act_dim, resolve_device(cfg.device))
        except UsageError as e:
            raise UsageError(f"{p.folder.name}: {e}") from None


def _split(fresh: list[Planned], limit: int) -> list[list[Planned]]:
    """New runs in populations of at most `limit`, of sizes as even as possible."""
    n = math.ceil(len(fresh) / limit)
    size, extra = divmod(len(fresh), n)
    jobs, start = [], 0
    for i in range(n):
        end = start + size + (i < extra)
        jobs.append(fresh[start:end])
        start = end
    return jobs


def _started(group: list[Planned]) -> tuple[list[Planned], list[list[Planned]]]:
    """The runs of a group that have not started, and the jobs of those that have: each
    started population whose members are all here, as it was; every other started run
    alone."""
    fresh: list[Planned] = []
    alone: list[list[Planned]] = []
    by_population: dict[tuple[str, ...], list[Planned]] = {}
    for p in group:
        status = layout.read_status(p.folder)
        if status.values is None and not layout.list_checkpoints(p.folder):
            fresh.append(p)
        elif status.population is not None:
            by_population.setdefault(tuple(status.population), []).append(p)
        else:
            alone.append([p])
    jobs = []
    for names, members in by_population.items():
        if sorted(p.folder.name for p in members) == sorted(names):
            jobs.append(sorted(members, key=lambda p: names.index(p.folder.name)))
        else:  # some members finished, are elsewhere, or went on alone
            alone += [[p] for p in members]
    return fresh, jobs + alone


def population_pays(cfg: Any) -> bool:
    """Whether runs of `cfg` train faster as one population than one at a time: on a GPU,
    where one agent uses a sliver of the chip. No CPU kind has measured faster, fp32 or
    bf16 (docs/speed.md, "Populations"), so a CPU forms them only with `--population on`.
    Judged from the config and this machine (for Ray: the driver's)."""
    import torch

    device = str(cfg.device)
    return device.startswith("cuda") or (device == "auto" and torch.cuda.is_available())


def _fits(cfg: Any, size: int, cap: int | None, local: bool) -> int:
    """The largest population of `cfg`'s runs to form: `cap`, refused here with one line
    when that many would not fit in this machine's memory; else as many as fit (on a Ray
    cluster, whose nodes this machine cannot measure: all of them, each node's training
    refusing what does not fit there)."""
    if not local:
        return cap or size
    from td3lab.train.memory import check_fits, max_population
    from td3lab.train.runinfo import resolve_device

    obs_dim, act_dim = schedule.env_dims(cfg.env_id)
    device = resolve_device(cfg.device)
    if cap is not None:
        check_fits(cfg, obs_dim, act_dim, device, agents=min(cap, size))
        return cap
    fits = max_population(cfg, obs_dim, act_dim, device)
    return max(1, fits) if fits is not None else size


def job_name(job: list[Planned]) -> str:
    """The log name of a job: its run's folder, or the first member's and how many more."""
    first = job[0].folder.name
    return first if len(job) == 1 else f"{first}+{len(job) - 1}"

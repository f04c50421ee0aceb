"""Training a population: the runs of K configs that differ only in per-agent scalars, in
lockstep, with one batched update for all K agents (`algo.population`).

Each member is a `Member` of its own run folder, which does everything it does alone
(its environment and episode seeds, buffer, exploration, CSVs, TensorBoard, best policy,
checkpoints in the single-run format) except what the population does for all at once:
acting (one batched forward of the K actors), the update, and evaluation (the K × E
episodes stepped together). The loop is the single run's, `train.loop.Loop`, over K
members.

A population resumes exactly: every member checkpoints at the same steps, older
checkpoints are pruned only once all have written theirs, and a population killed between
two members' writes resumes every member from the last step all of them have.
"""

from __future__ import annotations

import contextlib
from dataclasses import replace
from pathlib import Path

from td3lab.algo.population import POLICY_CHECKPOINTS_ALONE, PopulationAgent, can_share
from td3lab.config import Config, from_dict
from td3lab.errors import UsageError
from td3lab.runfolder import layout
from td3lab.train.envs import env_id_from_file, make_env
from td3lab.train.loop import Loop
from td3lab.train.member import Member
from td3lab.train.memory import check_fits
from td3lab.train.runinfo import resolve_device


class Population(Loop):
    """K ≥ 2 members in lockstep (the loop, `Loop.run`) and the PopulationAgent that acts
    for, updates and evaluates them."""

    def __init__(self, members: list[Member], progress: bool = True) -> None:
        steps = {m.step for m in members}
        if len(steps) != 1:
            raise ValueError(f"a population's members must be at one step, not {sorted(steps)}")
        names = population_names([m.out for m in members])
        for m in members:
            m.population = names
        super().__init__(members, PopulationAgent([m.agent for m in members]), progress)

    @classmethod
    def resume(
        cls,
        runs: list[Path],
        progress: bool = True,
        env_id: str | None = None,
        total_steps: int | None = None,
    ) -> Population:
        """The population of these run folders, each from the latest checkpoint that all of
        them have (a kill between two members' checkpoints leaves one member ahead). Every
        folder is checked before any is changed, and runs that did not train together in
        exactly this population are refused: rolling one back would lose its work.
        `total_steps`: extend every member to it (`Trainer.open_run`)."""
        runs = [Path(r) for r in runs]
        configs = [from_dict(layout.read_config(run)) for run in runs]
        for run, cfg in zip(runs, configs, strict=True):  # before any environment is made
            env_id_from_file(cfg.env_id, run / layout.CONFIG, env_id)
        if any(c.policy_checkpoints for c in configs):
            raise UsageError(
                f"these runs cannot train as one population: {POLICY_CHECKPOINTS_ALONE}; "
                "resume them one by one"
            )
        # Extended, every member trains to the new total (a kill between two members'
        # config.json writes may have left some of them at it already).
        shared = [
            c if total_steps is None else replace(c, total_steps=total_steps) for c in configs
        ]
        if not can_share(shared):
            totals = sorted({c.total_steps for c in configs})
            longest = [replace(c, total_steps=totals[-1]) for c in configs]
            if total_steps is None and len(totals) > 1 and can_share(longest):
                raise UsageError(
                    f"these runs train to {' and '.join(f'{t:,}' for t in totals)} steps: "
                    "their extension was interrupted; finish it with --total-steps "
                    f"{totals[-1]}"
                )
            raise UsageError(
                "these runs cannot train as one population: their configs differ in more "
                "than the per-agent fields (seed, learning rates, tau, gamma, noise)"
            )
        check_population_fits(configs)
        steps = [
            {layout.checkpoint_step(p.name) for p in layout.list_checkpoints(run)} for run in runs
        ]
        until = _common_step(runs, steps, configs)
        members: list[Member] = []
        try:
            while True:
                members = [
                    Member.open_run(run, False, env_id, until=until, total_steps=total_steps)
                    for run in runs
                ]
                at = {m.step for m in members}
                if len(at) == 1:
                    break
                until = min(at)  # a damaged checkpoint sent one member further back
                for m in members:
                    m.close_logs()  # their locks, before the folders are opened again
        except BaseException:
            for m in members:
                m.close_logs()
            raise
        for m in members:
            m.settle()
        return cls(members, progress)

    @property
    def notes(self) -> list[str]:
        return [f"{m.out}: {note}" for m in self.members for note in m.notes]

    def complete(self) -> None:
        for m in self.members:
            m.complete()

    def wall_time(self) -> float:
        return max(m.wall_time() for m in self.members)


def population_names(runs: list[Path]) -> list[str]:
    """What a member's run.json records of its population: the members' folder names."""
    return [Path(r).name for r in runs]


def _common_step(runs: list[Path], steps: list[set[int]], configs: list[Config]) -> int:
    """The step the members resume from: the latest checkpoint every one of them has (0
    when one has none yet). Refused, with nothing changed, when they did not train
    together as exactly this population (their run.json says which), or when the step
    that the latest of them needs is gone from another."""
    names = population_names(runs)
    for run, have in zip(runs, steps, strict=True):
        status = layout.read_status(run)
        started = bool(have) or status.values is not None
        if started and status.get("population") != names:
            raise UsageError(
                f"{run} did not train in a population of exactly these runs "
                f"({', '.join(names)}); resume them one by one"
            )
    # Each at its own config's total: an extension killed part-way leaves some members'
    # config.json at the new one.
    finished = [
        layout.read_status(r).finished(c.total_steps) for r, c in zip(runs, configs, strict=True)
    ]
    if any(finished):
        done, total = runs[finished.index(True)], configs[finished.index(True)].total_steps
        if not all(max(s, default=0) == total for s in steps):
            raise UsageError(f"{done} has finished and the others have not; resume them one by one")
    common = set.intersection(*steps)
    if common:
        return max(common)
    if all(steps):  # each has checkpoints, none in common: not a kill between two writes
        raise UsageError(
            f"{', '.join(map(str, runs))} have no checkpoint step in common; resume them one by one"
        )
    return 0


def check_population_fits(configs: list[Config]) -> None:
    """One UsageError before anything is allocated when K buffers would not fit."""
    cfg = configs[0]
    env = make_env(cfg.env_id)
    try:
        obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    finally:
        with contextlib.suppress(Exception):
            env.close()
    check_fits(cfg, obs_dim, act_dim, resolve_device(cfg.device), agents=len(configs))

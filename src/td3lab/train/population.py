"""Training a population: the runs of K configs that differ only in per-agent scalars, in
lockstep, with one batched update for all K agents (`algo.population`).

Each member is a `Trainer` of its own run folder, which does everything it does alone
(its environment and episode seeds, buffer, exploration, CSVs, TensorBoard, best policy,
checkpoints in the single-run format) except what the population does for all at once:
acting (one batched forward of the K actors), the update, and evaluation (the K × E
episodes stepped together). The loop below is `Trainer.run`'s, member by member.

A population resumes exactly: every member checkpoints at the same steps, older
checkpoints are pruned only once all have written theirs, and a population killed between
two members' writes resumes every member from the last step all of them have.
"""

from __future__ import annotations

import contextlib
import signal
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from td3lab.algo.population import PopulationAgent, can_share
from td3lab.algo.td3 import Batch
from td3lab.config import Config, from_dict
from td3lab.errors import Diverged, RunFailed, UsageError
from td3lab.runfolder import layout
from td3lab.train.envs import env_id_from_file, make_env
from td3lab.train.evaluation import evaluate, evaluate_population
from td3lab.train.loop import Trainer
from td3lab.train.memory import check_fits
from td3lab.train.signals import Interrupted, catch_signals


class Population:
    """K member Trainers in lockstep and the PopulationAgent that updates them."""

    def __init__(self, members: list[Trainer], progress: bool = True) -> None:
        steps = {m.step for m in members}
        if len(steps) != 1:
            raise ValueError(f"a population's members must be at one step, not {sorted(steps)}")
        self.members = members
        names = population_names([m.out for m in members])
        for m in members:
            m.population = names
        self.cfg = members[0].cfg
        self.agent = PopulationAgent([m.agent for m in members])
        self.progress = progress
        self.stop_signal: int | None = None
        self.diverged: dict[int, Diverged] = {}  # the members that diverged, by index

    @property
    def lead(self) -> Trainer:
        """The member whose schedule answers for all (every member has the same): one
        that has not diverged, since a diverged member stops stepping."""
        live = (m for i, m in enumerate(self.members) if i not in self.diverged)
        return next(live, self.members[0])

    @property
    def step(self) -> int:
        return self.lead.step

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
        # Extended, every member trains to the new total (a kill between two members'
        # config.json writes may have left some of them at it already).
        shared = [
            c if total_steps is None else replace(c, total_steps=total_steps) for c in configs
        ]
        if not can_share(shared):
            raise UsageError(
                "these runs cannot train as one population: their configs differ in more "
                "than the per-agent fields (seed, learning rates, tau, gamma, noise)"
            )
        check_population_fits(configs)
        steps = [
            {layout.checkpoint_step(p.name) for p in layout.list_checkpoints(run)} for run in runs
        ]
        until = _common_step(runs, steps, configs)
        members: list[Trainer] = []
        try:
            while True:
                members = [
                    Trainer.open_run(run, False, env_id, until=until, total_steps=total_steps)
                    for run in runs
                ]
                at = {m.step for m in members}
                if len(at) == 1:
                    break
                until = min(at)  # a damaged checkpoint sent one member further back
                for m in members:
                    m._close_logs()  # their locks, before the folders are opened again
        except BaseException:
            for m in members:
                m._close_logs()
            raise
        for m in members:
            m.settle()
        return cls(members, progress)

    @property
    def notes(self) -> list[str]:
        return [f"{m.out}: {note}" for m in self.members for note in m.notes]

    # ---------------------------------------------------------------- the loop
    def run(self) -> None:
        cfg, members = self.cfg, self.members
        started = time.perf_counter()
        for m in members:
            m.started = started
        bar = tqdm(
            total=cfg.total_steps * len(members),
            initial=self.step * len(members),
            unit="agent-step",
            unit_scale=True,
            desc=f"{len(members)} agents",
            disable=not self.progress,
            dynamic_ncols=True,
            smoothing=0.05,
        )

        def collect() -> None:
            self._collect()
            bar.update(len(members))

        handlers: dict[int, Any] = {}
        try:
            for m in members:
                m._open_logs()
                m.write_status("running")
                m._begin_episode()
                m.last_log = (time.perf_counter(), m.agent.updates)
            handlers = catch_signals(self)
            while self.step < cfg.total_steps:
                self._stop_if_diverged()
                if self.stop_signal is not None:
                    self.save_checkpoints()
                    for m in members:
                        m.write_status("interrupted")
                    raise Interrupted(self.stop_signal, self.step)
                if self.lead._checkpoint_due(self.step):
                    self.save_checkpoints()

                collect()

                # Learn: as one run does, with the K agents' batches stacked into one.
                step = self.step
                if step >= cfg.learning_starts and step % cfg.train_freq == 0:
                    batches = [(step, self._sample()) for _ in range(cfg.train_freq)]
                    if self.lead._can_collect_ahead() and self.stop_signal is None:
                        collect()
                        batches.append((self.step, self._sample()))
                    for at, batch in batches:
                        self.agent.update(batch)
                        self._each(lambda i, m, at=at: m._train_row(at))

                if self.lead._eval_due(self.step):
                    self._evaluate()
            self._stop_if_diverged()
            self.save_checkpoints()
            for m in members:
                m.tb.close()
            for m in members:
                m.write_status("finished")
        except OSError as e:
            raise self._failed(e) from None
        finally:
            for signum, handler in handlers.items():
                signal.signal(signum, handler)
            bar.close()
            for m in members:
                m._close_logs(quiet=True)

    def _collect(self) -> None:
        """One environment step of every member, μ(s) of all K computed at once if asked."""
        members = self.members
        actions: list[np.ndarray] = []

        def mu(i: int) -> np.ndarray:
            if not actions:
                obs = np.stack([m.episode.obs for m in members])[:, None]
                actions.append(self.agent.policy(obs)[:, 0])
            return actions[0][i]

        self._each(lambda i, m: m._collect(lambda: mu(i)))

    def _sample(self) -> Batch:
        """Each member's batch from its own buffer and generator, stacked `[K, B, ·]`."""
        size = self.cfg.batch_size
        batches = [m.buffer.sample(size) for m in self.members]
        return Batch(*(torch.stack(field) for field in zip(*batches, strict=True)))

    def _evaluate(self) -> None:
        members = self.members
        for i in range(len(members)):
            self.agent.write_member(i)  # checked, and saved as the best policy, from its agent
        self._each(lambda i, m: m.check_networks())
        if self.diverged:  # its actor must not step environments: the others one by one
            results = [
                evaluate(m.agent, m.cfg.env_id, m.eval_seeds(), m.cfg.gamma)
                if i not in self.diverged
                else None
                for i, m in enumerate(members)
            ]
        else:
            results = evaluate_population(
                self.agent,
                self.cfg.env_id,
                [m.eval_seeds() for m in members],
                [m.cfg.gamma for m in members],
            )
        self._each(lambda i, m: m._record_eval(results[i]))

    def save_checkpoints(self) -> None:
        """Every member's checkpoint at this step; then, and only then, the pruning. A
        checkpoint refused (not finite) stops the population here."""

        def save(i: int, m: Trainer) -> None:
            self.agent.write_member(i)
            m.save_checkpoint(prune=False)

        self._each(save)
        self._each(lambda i, m: m._prune())
        self._stop_if_diverged()

    def _each(self, do: Callable[[int, Trainer], None]) -> None:
        """`do(i, member)` for every member that has not diverged. One that diverges now
        is set aside, nothing more of it written, and the others go on to the end of the
        loop's iteration, where they can be checkpointed (`_stop_if_diverged`)."""
        for i, m in enumerate(self.members):
            if i in self.diverged:
                continue
            try:
                do(i, m)
            except Diverged as e:
                self.diverged[i] = e

    def _stop_if_diverged(self) -> None:
        """A member that diverged stops the population, whose one computation it shares:
        its run.json says diverged, and every other member is checkpointed here and
        interrupted, to resume alone (the population it trained in is gone)."""
        if not self.diverged:
            return

        def save(i: int, m: Trainer) -> None:
            if m.last_checkpoint != m.step:
                self.agent.write_member(i)
                m.save_checkpoint(prune=False)
            m._prune()

        self._each(save)  # a member whose checkpoint is refused joins the diverged
        self._each(lambda i, m: m.write_status("interrupted"))
        errors = [self.members[i]._diverged(e) for i, e in sorted(self.diverged.items())]
        first = sorted(self.diverged)[0]
        message = f"{self.members[first].out.name}: {errors[0]}"
        if len(errors) > 1:
            others = [self.members[i].out.name for i in sorted(self.diverged)[1:]]
            message += f"; {', '.join(others)} diverged too"
        rest = len(self.members) - len(self.diverged)
        if rest:
            message += (
                f"; the other {rest} member(s) are checkpointed at step {self.step:,}: "
                "resume each alone with td3lab train --resume RUN"
            )
        raise Diverged(message, errors[0].step)

    def _failed(self, error: OSError) -> RunFailed:
        failures = [m._failed(error) for m in self.members]
        return failures[0]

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
    from td3lab.train.loop import resolve_device

    check_fits(cfg, obs_dim, act_dim, resolve_device(cfg.device), agents=len(configs))

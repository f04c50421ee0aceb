"""The training loop: act, step every member's environment, update, log, evaluate,
checkpoint.

`Loop.run` reads top to bottom, for K ≥ 1 members (`train.member.Member`, each one run's
record and files): a single run is a population of one. Acting is the agent's own policy
for one run and one batched forward of all K actors for a population; the update is
`TD3Agent.update` on the run's batch, or `PopulationAgent.update` on the K members' batches
stacked `[K, B, ·]`; evaluation likewise. `Trainer` is a single run: a `Member` whose `run`
is the loop over itself.

A population resumes exactly: every member checkpoints at the same steps, older
checkpoints are pruned only once all have written theirs (`save_checkpoints`).
"""

from __future__ import annotations

import signal
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from td3lab.algo.agent import TD3Agent, target_update_due
from td3lab.algo.population import PopulationAgent
from td3lab.algo.td3 import Batch
from td3lab.errors import Diverged, RunFailed
from td3lab.train.evaluation import evaluate_population
from td3lab.train.member import Member
from td3lab.train.signals import Interrupted, catch_signals

__all__ = ["Interrupted", "Loop", "Member", "Trainer"]


class Loop:
    """K ≥ 1 members trained in lockstep. `population`: the PopulationAgent that acts for
    and updates all K at once; None for a single run, whose own agent does both."""

    def __init__(
        self, members: list[Member], population: PopulationAgent | None, progress: bool = True
    ) -> None:
        steps = {m.step for m in members}
        if len(steps) != 1:
            raise ValueError(f"a population's members must be at one step, not {sorted(steps)}")
        if population is None and len(members) != 1:
            raise ValueError("K > 1 members need a PopulationAgent to train them")
        self.members = members
        self.population = population
        self.agent: TD3Agent | PopulationAgent = population or members[0].agent
        self.cfg = members[0].cfg
        self.progress = progress
        self.stop_signal: int | None = None
        self.diverged: dict[int, Diverged] = {}  # the members that diverged, by index

    @property
    def lead(self) -> Member:
        """The member whose schedule answers for all (every member has the same): one
        that has not diverged, since a diverged member stops stepping."""
        live = (m for i, m in enumerate(self.members) if i not in self.diverged)
        return next(live, self.members[0])

    @property
    def step(self) -> int:
        return self.lead.step

    # ---------------------------------------------------------------- the loop
    def run(self) -> None:
        cfg, members = self.cfg, self.members
        started = time.perf_counter()
        bar = self._progress_bar()
        handlers: dict[int, Any] = {}
        try:
            handlers = catch_signals(self)  # first: a stop while starting is one too
            for m in members:
                m.start(started)
            while self.step < cfg.total_steps or self._batch_cut_short():
                self._stop_if_diverged()
                if self.stop_signal is not None:
                    self.save_checkpoints()
                    for m in members:
                        m.write_status("interrupted")
                    raise Interrupted(self.stop_signal, self.step)
                if self._batch_cut_short():  # resumed in the middle of a batch: its rest first
                    learned = self._train_batch()
                else:
                    if self._checkpoint_due(self.step):
                        self.save_checkpoints()
                    ended = self._collect(bar)
                    learned = self._learn(bar, ended[0])
                if not learned:  # a stop cut the batch short: checkpointed as it is, above
                    continue

                if self._eval_due(self.step):
                    self._evaluate()
                    self._postfix(bar)
            self._stop_if_diverged()
            self.save_checkpoints()
            for m in members:  # the last flush of TensorBoard: its errors count before "finished"
                m.close_tensorboard()
            for m in members:
                m.write_status("finished")
        except Diverged as e:  # NaN or inf in a single run: stopped before any of it was written
            if self.population is not None:
                raise  # a population's own message (`_stop_if_diverged`)
            raise members[0].diverged(e) from None
        except OSError as e:  # a full disk, a folder removed under the run: one line
            raise self._failed(e) from None
        finally:
            for signum, handler in handlers.items():
                signal.signal(signum, handler)
            bar.close()
            for m in members:
                m.close_logs(quiet=True)

    def _learn(self, bar: tqdm, ended: tuple[int, float] | None) -> bool:
        """One update per environment step once past the random phase (with train_freq
        K > 1: K updates back to back every K steps); with policy checkpoints, at episode
        ends (`_train_at_episode_end`). `ended`: the lead member's episode that just ended.
        Whether this step's updates are all made (a stop may cut TD7's batch short)."""
        cfg, step = self.cfg, self.step
        if cfg.policy_checkpoints:
            return self._train_at_episode_end(ended)
        if step < cfg.learning_starts or step % cfg.train_freq != 0:
            return True
        if cfg.lap:  # each batch sampled after the last update's priorities
            for _ in range(cfg.train_freq):
                self._update(step, self._sample())
            return True
        batches = [(step, self._sample()) for _ in range(cfg.train_freq)]
        # A critic-only update leaves the actor as it is, so the next step's action does
        # not wait for it: collect that step first and run both updates back to back. The
        # same run in another order, which switches half as often between updates and
        # environment steps (docs/speed.md).
        if self._can_collect_ahead():
            self._collect(bar)
            batches.append((self.step, self._sample()))
        for at, batch in batches:
            self._update(at, batch)
        return True

    def _progress_bar(self) -> tqdm:
        cfg, k = self.cfg, len(self.members)
        if self.population is None:
            unit: dict[str, Any] = {"unit": "step"}
        else:
            unit = {"unit": "agent-step", "unit_scale": True, "desc": f"{k} agents"}
        return tqdm(
            total=cfg.total_steps * k,
            initial=self.step * k,
            **unit,
            disable=not self.progress,
            dynamic_ncols=True,
            smoothing=0.05,
        )

    def _postfix(self, bar: tqdm) -> None:
        """A single run's progress bar shows its latest returns."""
        if self.population is None:
            bar.set_postfix_str(self.members[0].counters.postfix(), refresh=False)

    def _collect(self, bar: tqdm) -> list[tuple[int, float] | None]:
        """One environment step of every member; μ(s) of all K computed at once if asked.
        Each member's ended episode's (length, return), None where none ended."""
        members = self.members
        actions: list[np.ndarray] = []

        def mu(i: int) -> np.ndarray:
            if not actions:
                actions.append(self._act())
            return actions[0][i]

        ended: list[tuple[int, float] | None] = []
        self._each(lambda i, m: ended.append(m.collect(lambda: mu(i))))
        if any(ended):  # an episode ended
            self._postfix(bar)
        bar.update(len(members))
        return ended

    def _train_at_episode_end(self, ended: tuple[int, float] | None) -> bool:
        """TD7's policy checkpoints (a single run): at an episode's end, its assessment
        (`Assessment.end_episode`) says whether to keep the policy and how many updates to
        run now, one per step collected since the last training (`_train_batch`). Training
        starts at the first episode end past `learning_starts` (that episode is not
        assessed). Whether the batch ran to its end."""
        (m,) = self.members
        assessment = m.assessment
        if ended is None:
            return True
        if not assessment.training_started:
            if self.step > self.cfg.learning_starts:
                assessment.start(self.step)
            return True
        assessment.pending = assessment.end_episode(*ended, m.agent.keep_policy)
        return self._train_batch()

    def _batch_cut_short(self) -> bool:
        """Whether a stop cut this step's batch of TD7's updates short."""
        assessment = self.members[0].assessment
        return assessment is not None and assessment.pending > 0

    def _train_batch(self) -> bool:
        """The updates of this step's batch not made yet (`Assessment.pending`): thousands
        of them late in a run, minutes, so a stop is seen between any two, and the
        checkpoint keeps the rest for the resumed run. Whether the batch ran to its end."""
        (m,) = self.members
        assessment = m.assessment
        while assessment.pending:
            if self.stop_signal is not None:
                return False
            assessment.before_update(m.agent.updates)
            self._update(self.step, self._sample())
            assessment.pending -= 1
        return True

    def _act(self) -> list[np.ndarray] | np.ndarray:
        """μ(s) of every member: its own agent's for a single run, else all K at once."""
        if self.population is None:
            (m,) = self.members
            return [m.agent.policy(m.obs)]
        obs = np.stack([m.obs for m in self.members])[:, None]
        return self.population.policy(obs)[:, 0]

    def _sample(self) -> Batch:
        """A single run's batch; a population's, each member's from its own buffer and
        generator, stacked `[K, B, ·]`."""
        size = self.cfg.batch_size
        if self.population is None:
            return self.members[0].sample(size)
        batches = [m.sample(size) for m in self.members]
        return Batch(*(torch.stack(field) for field in zip(*batches, strict=True)))

    def _update(self, at: int, batch: Batch) -> None:
        """One update on `batch` (every member's at once), made at step `at`; with LAP the
        batch's new priorities into each member's buffer (row k of a population's)."""
        agent = self.agent
        agent.update(batch)
        if self.cfg.lap:
            single = self.population is None

            def write(i: int, m: Member) -> None:
                p = agent.priorities if single else agent.priorities[i]
                m.write_priorities(p, agent.target_updated)

            self._each(write)
        self._each(lambda i, m: m.train_row(at))

    def _can_collect_ahead(self) -> bool:
        """Whether the next step may be collected before this step's update: the update
        leaves the policy as it is (not an actor update, nor with SALE a target update,
        which refreshes the encoder the actor acts through), and nothing between the two
        steps reads the critics or saves the run (an evaluation, a checkpoint, a stop).
        Never with LAP: a batch is sampled only after the last update wrote its
        priorities."""
        cfg, step, agent = self.cfg, self.step, self.agent
        return (
            not cfg.lap
            and cfg.train_freq == 1
            and not agent.actor_update_due()
            and not (cfg.sale and target_update_due(cfg, agent.updates + 1, False))
            and step < cfg.total_steps
            and not self._eval_due(step)
            and not self._checkpoint_due(step)
            and self.stop_signal is None
        )

    def _checkpoint_due(self, step: int) -> bool:
        """Whether a checkpoint follows step `step`'s update (not the one resumed from)."""
        every = self.cfg.checkpoint_every
        return bool(every) and step % every == 0 and step > (self.lead.resumed_from or 0)

    def _eval_due(self, step: int) -> bool:
        """Whether an evaluation follows step `step`'s update."""
        cfg = self.cfg
        return cfg.eval_episodes > 0 and (step % cfg.eval_every == 0 or step == cfg.total_steps)

    def _evaluate(self) -> None:
        """Every member's evaluation: the K × E episodes of a population stepped together,
        unless one has diverged (its actor must not step environments: the others one by
        one)."""
        members, population = self.members, self.population
        if population is not None:
            for i in range(len(members)):
                population.write_member(i)  # checked, and saved as the best policy, from its agent
        self._each(lambda i, m: m.check_networks())
        if population is None or self.diverged:
            results = [
                m.evaluate() if i not in self.diverged else None for i, m in enumerate(members)
            ]
        else:
            results = evaluate_population(
                population,
                self.cfg.env_id,
                [m.eval_seeds() for m in members],
                [m.cfg.gamma for m in members],
            )
        self._each(lambda i, m: m.record_eval(results[i]))

    def save_checkpoints(self) -> None:
        """Every member's checkpoint at this step; then, and only then, the pruning. A
        checkpoint refused (not finite) stops the population here."""
        self._each(self._save)
        self._each(lambda i, m: m.prune())
        self._stop_if_diverged()

    def _save(self, i: int, m: Member) -> None:
        if self.population is not None:
            self.population.write_member(i)
        m.save_checkpoint(prune=False)

    def _each(self, do: Callable[[int, Member], None]) -> None:
        """`do(i, member)` for every member that has not diverged. In a population, one
        that diverges now is set aside, nothing more of it written, and the others go on to
        the end of the loop's iteration, where they can be checkpointed
        (`_stop_if_diverged`); a single run stops there."""
        for i, m in enumerate(self.members):
            if i in self.diverged:
                continue
            try:
                do(i, m)
            except Diverged as e:
                if self.population is None:
                    raise
                self.diverged[i] = e

    def _stop_if_diverged(self) -> None:
        """A member that diverged stops the population, whose one computation it shares:
        its run.json says diverged, and every other member is checkpointed here and
        interrupted, to resume alone (the population it trained in is gone)."""
        if not self.diverged:
            return

        def save(i: int, m: Member) -> None:
            if m.last_checkpoint != m.step:
                self._save(i, m)
            m.prune()

        self._each(save)  # a member whose checkpoint is refused joins the diverged
        self._each(lambda i, m: m.write_status("interrupted"))
        errors = [self.members[i].diverged(e) for i, e in sorted(self.diverged.items())]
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
        failures = [m.failed(error) for m in self.members]
        return failures[0]


class Trainer(Member):
    """A single run: a `Member` that trains itself, as a population of one."""

    def run(self) -> None:
        Loop([self], None, self.progress).run()

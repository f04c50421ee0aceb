"""TD7's policy checkpoints (docs/td7.md, "Policy checkpoints"): the assessment of the
current policy over the episodes it collects, which decides when the agent keeps it (the
*kept policy*, TD7's "checkpoint policy"; td3lab's checkpoint is the resume file) and
when to train.

`Assessment.end_episode` is the reference's `maybe_train_and_checkpoint`; it returns how
many updates to run now, one per environment step collected since the last training,
before each of which the loop calls `before_update` (the reference's switch inside
`train_and_reset`). Its state is a part of the checkpoint, with the updates of a batch
that a stop cut short (`pending`), which the resumed run makes first.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from td3lab.checks import is_count, is_finite, need
from td3lab.config import Config

# The reference's initial values: no episode assessed yet, no policy kept yet.
NO_RETURN = 1e8
NO_BEST = -1e8
KEYS = ("eps_since_update", "steps_since_update", "max_eps", "min_return",
        "best_min_return", "training_started", "started_at", "pending")  # fmt: skip
# Checkpoints written before a batch could stop part-way have no `pending`: none then.
OPTIONAL = {"pending": 0}


class Assessment:
    """The episodes since the last training, their minimum return, and the kept policy's."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self.eps_since_update = 0
        self.steps_since_update = 0
        self.max_eps = cfg.checkpoint_episodes
        self.min_return = NO_RETURN
        self.best_min_return = NO_BEST
        self.training_started = False
        self.started_at = 0  # the step at whose episode end training started
        self.pending = 0  # the updates of this step's batch not made yet (a stop cut it short)

    def start(self, step: int) -> None:
        """Training starts: the next episode is the policy's first assessed one."""
        self.training_started, self.started_at = True, step

    def end_episode(self, length: int, ret: float, keep: Callable[[], None]) -> int:
        """An episode of `length` steps and return `ret` ended: the number of updates to
        run now (0 while the policy is still being assessed). `keep` keeps the current
        policy, called when it survived all its assessment episodes."""
        self.eps_since_update += 1
        self.steps_since_update += length
        self.min_return = min(self.min_return, ret)
        if self.min_return < self.best_min_return:  # cannot beat the kept policy: stop early
            return self._reset()
        if self.eps_since_update == self.max_eps:  # survived: kept (ties keep)
            self.best_min_return = self.min_return
            keep()
            return self._reset()
        return 0

    def _reset(self) -> int:
        n = self.steps_since_update
        self.eps_since_update, self.steps_since_update = 0, 0
        self.min_return = NO_RETURN
        return n

    def before_update(self, updates: int) -> None:
        """Before an update, after `updates` of them: the switch to the late phase once
        `checkpoint_switch_updates` updates are done (exactly once)."""
        cfg = self.cfg
        if updates == cfg.checkpoint_switch_updates:
            self.best_min_return *= cfg.checkpoint_reset_weight
            self.max_eps = cfg.checkpoint_episodes_late

    # ---------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Any]:
        return {key: getattr(self, key) for key in KEYS}

    def check_state_dict(self, state: Any, step: int, episode_length: int) -> tuple[int, int]:
        """The assessment's state at `step`, whose episode in progress is `episode_length`
        steps long, against the rules that make it; the updates it says were made, and
        those of this step's batch still to make."""
        cfg = self.cfg
        need(
            isinstance(state, dict) and set(KEYS) - set(OPTIONAL) <= set(state) <= set(KEYS),
            "the policy assessment's state is not td3lab's",
        )
        state = {**OPTIONAL, **state}
        started, at = state["training_started"], state["started_at"]
        eps, steps = state["eps_since_update"], state["steps_since_update"]
        low, best = state["min_return"], state["best_min_return"]
        need(isinstance(started, bool), f"training_started {started!r} is not true or false")
        need(
            is_count(at, 0, step - episode_length)
            and (at > cfg.learning_starts if started else at == 0),
            f"training started at step {at!r}, impossible at step {step}",
        )
        need(
            is_count(eps)
            and is_count(steps, eps, step)
            and (eps > 0 or steps == 0)
            and (started or eps == 0),
            f"{eps!r} episodes of {steps!r} steps since the last training are impossible",
        )
        need(is_finite(best), f"best_min_return {best!r} is not finite")
        need(
            is_finite(low) and (low == NO_RETURN if eps == 0 else best <= low < NO_RETURN),
            f"min_return {low!r} is impossible after {eps} episodes (best {best!r})",
        )
        pending = state["pending"]
        need(
            is_count(pending, 0, step)
            and (pending == 0 or (started and eps == 0 and episode_length == 0)),
            f"{pending!r} updates still to make at step {step} are impossible: a batch "
            "runs at an episode's end, after its assessment",
        )
        updates = (step - at - steps - episode_length - pending) if started else 0
        need(
            updates >= 0,
            f"{steps} steps not trained yet, {pending} updates still to make and "
            f"{episode_length} steps in progress, but training started at step {at} and the "
            f"checkpoint is at step {step}",
        )
        switched = updates > cfg.checkpoint_switch_updates
        want = cfg.checkpoint_episodes_late if switched else cfg.checkpoint_episodes
        need(
            state["max_eps"] == want and eps < want,
            f"max_eps {state['max_eps']!r} with {eps} episodes assessed should be {want} "
            f"after {updates} updates",
        )
        return updates, pending

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Load a state that `check_state_dict` has passed."""
        state = {**OPTIONAL, **state}
        for key in KEYS:
            value = state[key]
            setattr(self, key, float(value) if key.endswith("return") else value)

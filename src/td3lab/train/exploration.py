"""Exploration: uniformly random actions until learning starts, then μ(s) plus Gaussian
noise whose σ follows the config's schedule, clipped to the actor's [-1, 1]."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from td3lab.checks import need
from td3lab.config import Config
from td3lab.errors import StateError


def exploration_sigma(cfg: Config, step: int) -> float:
    """σ of the exploration noise at a given environment step (0 before learning starts)."""
    if step < cfg.learning_starts:
        return 0.0
    start, final = cfg.exploration_noise, cfg.exploration_noise_final
    frac = min(1.0, (step - cfg.learning_starts) / cfg.noise_decay_steps)
    if cfg.noise_schedule == "linear":
        return start + frac * (final - start)
    if cfg.noise_schedule == "exponential":
        return start * (final / start) ** frac
    return start


class Exploration:
    """The behaviour policy's randomness, from a generator of its own."""

    def __init__(self, cfg: Config, act_dim: int) -> None:
        self.cfg = cfg
        self.act_dim = act_dim
        self.rng = np.random.default_rng([cfg.seed, 3])

    def sigma(self, step: int, started: bool | None = None) -> float:
        """σ at `step`; `started`: whether learning has started, where that does not
        follow from the step (with policy checkpoints it starts at an episode end)."""
        if started is False:
            return 0.0
        return exploration_sigma(self.cfg, step)

    def action(
        self, step: int, policy: Callable[[], np.ndarray], started: bool | None = None
    ) -> np.ndarray:
        """The action to take at `step`; `policy` gives μ(s), asked only once learning starts
        (at `learning_starts`, or where `started` says)."""
        if not (step >= self.cfg.learning_starts if started is None else started):
            return self.rng.uniform(-1.0, 1.0, self.act_dim)
        action = policy() + self.rng.normal(0.0, self.sigma(step), self.act_dim)
        return np.clip(action, -1.0, 1.0)

    def state_dict(self) -> dict[str, Any]:
        return {"rng": self.rng.bit_generator.state}

    def check_state_dict(self, state: Any) -> None:
        """A state of this generator's kind, which a scratch generator takes."""
        rng = state.get("rng") if isinstance(state, dict) else None
        own = self.rng.bit_generator.state
        need(
            isinstance(state, dict)
            and set(state) == {"rng"}
            and isinstance(rng, dict)
            and rng.get("bit_generator") == own["bit_generator"]
            and set(rng) == set(own),
            "the exploration generator's state is not a state of this generator",
        )
        try:
            type(self.rng.bit_generator)().state = rng
        except (TypeError, ValueError, KeyError, OverflowError) as e:
            raise StateError(f"the exploration generator's state is damaged ({e})") from None
        # PCG64's increment is odd in every state it reaches; with an even one (all zeros,
        # say) it draws one value for ever: noise that silently stops exploring.
        inc = rng["state"].get("inc") if isinstance(rng.get("state"), dict) else None
        need(
            not isinstance(inc, int) or inc % 2 == 1,
            "the exploration generator's state is damaged (an even PCG64 increment)",
        )

    def load_state_dict(self, state: dict[str, Any], check: bool = True) -> None:
        if check:
            self.check_state_dict(state)
        self.rng.bit_generator.state = state["rng"]

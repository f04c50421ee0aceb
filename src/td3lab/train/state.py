"""The loop's state, part by part: a checkpoint is the trainer's `state_dict()`, made of
parts that each own, check and load their own (docs/architecture.md, State).

Here are the loop's own parts, `Counters` and `Episode`, the process-wide generators, what
the loop's schedule gives at a step (`expected_counts`), and `Parts`, which joins every
part into the trainer's state and checks all of them before it loads any.
"""

from __future__ import annotations

import random
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from td3lab.algo.agent import TD3Agent
from td3lab.checks import check_generator, is_count, is_finite, need
from td3lab.config import Config
from td3lab.errors import StateError
from td3lab.runfolder import layout
from td3lab.train.assessment import Assessment
from td3lab.train.buffer import ReplayBuffer
from td3lab.train.exploration import Exploration

PARTS = {"loop", "episode", "agent", "buffer", "exploration", "rng"}


def parts(cfg: Config) -> set[str]:
    """The parts of a checkpoint of `cfg`: `PARTS`, and TD7's policy assessment with
    policy checkpoints."""
    return PARTS | {"assessment"} if cfg.policy_checkpoints else PARTS


@dataclass
class Counters:
    """Where the loop is, and what it has seen: its part of a checkpoint."""

    step: int = 0
    episode: int = 0
    evaluations: int = 0
    best_eval: tuple[float, int] | None = None  # (mean return, step)
    last_return: float | None = None
    last_eval: float | None = None
    wall_time: float = 0.0  # seconds trained by the processes before this one
    csv_rows: dict[str, int] = field(default_factory=lambda: dict.fromkeys(layout.LOGS, 0))

    def state_dict(self) -> dict[str, Any]:
        return {
            "step": self.step,
            "episode": self.episode,
            "evaluations": self.evaluations,
            "best_eval": list(self.best_eval) if self.best_eval else None,
            "last_return": self.last_return,
            "last_eval": self.last_eval,
            "wall_time": self.wall_time,
            "csv_rows": dict(self.csv_rows),
        }

    def check_state_dict(
        self, state: Any, cfg: Config, updates: int | None = None, mid_batch: bool = False
    ) -> None:
        """The counters against the config's schedule and against each other; `updates`:
        the updates made, where they do not follow from the step, `mid_batch`: a stop cut
        this step's batch short (`expected_counts`)."""
        keys = {"step", "episode", "evaluations", "best_eval", "last_return", "last_eval",
                "wall_time", "csv_rows"}  # fmt: skip
        need(
            isinstance(state, dict) and set(state) == keys,
            "the loop's counters are not td3lab's",
        )
        step = state["step"]
        need(
            is_count(step, 0, cfg.total_steps),
            f"step {step!r} is not in [0, {cfg.total_steps}]",
        )
        episode = state["episode"]
        need(is_count(episode, 0, step), f"episode {episode!r} is impossible")
        counts = expected_counts(cfg, step, updates, mid_batch)
        evaluations = state["evaluations"]
        need(
            is_count(evaluations) and evaluations == counts["evaluations"],
            f"evaluations {evaluations!r} should be {counts['evaluations']} at step {step}",
        )
        rows = state["csv_rows"]
        want = {
            "episodes": episode,
            "evals": evaluations,
            "train": counts["train_rows"],
        }
        need(
            isinstance(rows, dict) and all(is_count(x) for x in rows.values()) and rows == want,
            f"csv_rows {rows!r} do not match the run's counters",
        )
        evaluated = evaluations > 0
        best = state["best_eval"]
        need(
            best is None
            if not evaluated
            else isinstance(best, list)
            and len(best) == 2
            and is_finite(best[0])
            and is_count(best[1], 1, step),
            f"best_eval {best!r} is impossible",
        )
        last_eval, last_return = state["last_eval"], state["last_return"]
        need(
            last_eval is None if not evaluated else is_finite(last_eval),
            f"last_eval {last_eval!r} is impossible",
        )
        # The best is an evaluation's, at least the last one's (a planted best would keep
        # the run's best policy from ever being saved again).
        need(
            not evaluated
            and best is None
            or (best[1] % cfg.eval_every == 0 or best[1] == cfg.total_steps)
            and best[0] >= last_eval,
            f"best_eval {best!r} is not one of the run's evaluations (the last: {last_eval!r})",
        )
        need(
            last_return is None if episode == 0 else is_finite(last_return),
            f"last_return {last_return!r} is impossible",
        )
        wall = state["wall_time"]
        need(is_finite(wall) and wall >= 0, f"wall_time {wall!r} is not a duration")

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Load counters that `check_state_dict` has passed."""
        best = state["best_eval"]
        self.step, self.episode = state["step"], state["episode"]
        self.evaluations = state["evaluations"]
        self.best_eval = (float(best[0]), best[1]) if best else None
        self.last_return, self.last_eval = state["last_return"], state["last_eval"]
        self.wall_time = float(state["wall_time"])
        self.csv_rows = dict(state["csv_rows"])

    def postfix(self) -> str:
        """The last episode's return and the last evaluation's, for the progress bar."""
        parts = []
        if self.last_return is not None:
            parts.append(f"ep {self.episode} ret {self.last_return:.1f}")
        if self.last_eval is not None:
            parts.append(f"eval {self.last_eval:.1f}")
        return ", ".join(parts)


class Episode:
    """The episode in progress: replayed from its seed and its actions on resume."""

    def __init__(self, obs_dim: int, act_dim: int) -> None:
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.obs: np.ndarray | None = None
        self.ret = 0.0
        self.actions: list[np.ndarray] = []

    def state_dict(self) -> dict[str, Any]:
        actions = np.array(self.actions, dtype=np.float64).reshape(-1, self.act_dim)
        return {
            "return": self.ret,
            "actions": torch.as_tensor(actions),
            "obs": torch.as_tensor(np.asarray(self.obs)),
        }

    def check_state_dict(self, state: Any, step: int, started: int | None = None) -> None:
        """At most `step` actions in [-1, 1], a finite return, an observation of this
        environment's shape; given `started` (the step the episode began at), exactly one
        action per step since: the replay must arrive where the checkpoint was."""
        need(isinstance(state, dict) and set(state) == {"return", "actions", "obs"},
             "the episode in progress is not td3lab's")  # fmt: skip
        actions, obs = state["actions"], state["obs"]
        need(
            is_finite(state["return"]),
            f"the episode's return {state['return']!r} is not finite",
        )
        need(
            isinstance(actions, torch.Tensor)
            and actions.dim() == 2
            and actions.shape[1] == self.act_dim
            and actions.shape[0] <= step
            and actions.dtype == torch.float64
            and bool(torch.isfinite(actions).all())
            and bool((actions.abs() <= 1).all()),
            "the episode's actions are not actions of this environment",
        )
        need(
            started is None or actions.shape[0] == step - started,
            f"the episode in progress has {actions.shape[0]} actions, but it began at step "
            f"{started} and the checkpoint is at step {step}",
        )
        need(
            isinstance(obs, torch.Tensor)
            and tuple(obs.shape) == (self.obs_dim,)
            and obs.dtype in (torch.float32, torch.float64)
            and bool(torch.isfinite(obs).all()),
            "the episode's observation is not one of this environment",
        )

    def load_state_dict(self, state: dict[str, Any]) -> np.ndarray:
        """Load the actions and return so far; the observation the checkpoint saw, which
        the replay must reach."""
        self.ret = float(state["return"])
        self.actions = list(state["actions"].numpy())
        return state["obs"].numpy()


def global_rng_state() -> dict[str, Any]:
    """Python's and torch's process-wide generators (nothing of a run should draw from
    them, but a checkpoint keeps them so that anything that does is exact too)."""
    version, internal, gauss = random.getstate()
    return {"python": [version, list(internal), gauss], "torch": torch.get_rng_state()}


def check_global_rng_state(state: Any) -> None:
    py = state.get("python") if isinstance(state, dict) else None
    need(
        isinstance(state, dict)
        and set(state) == {"python", "torch"}
        and isinstance(py, list)
        and len(py) == 3
        and py[0] == 3
        and isinstance(py[1], list)
        and len(py[1]) == 625
        and all(is_count(x, 0, 2**32 - 1) for x in py[1])
        and (py[2] is None or is_finite(py[2])),
        "the process generators' state is not Python's and torch's",
    )
    # Mersenne Twister's state is the top bit of its first word and the 623 words after it:
    # all zero, it draws zeros forever. CPython's setstate takes it; torch refuses its own.
    need(
        py[1][0] >= 2**31 or any(py[1][1:624]),
        "Python's generator state is all zeros, which no seeding gives",
    )
    check_generator(state["torch"], torch.default_generator, "torch's generator state")
    try:
        random.Random().setstate((py[0], tuple(py[1]), py[2]))
    except (TypeError, ValueError) as e:
        raise StateError(f"Python's generator state is damaged ({e})") from None


def load_global_rng_state(state: dict[str, Any]) -> None:
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    torch.set_rng_state(state["torch"])


def expected_counts(
    cfg: Config, step: int, updates: int | None = None, mid_batch: bool = False
) -> dict[str, int]:
    """What a run's counters are after `step` steps: the loop's schedule, counted.
    `updates`: the updates made, where they do not follow from the step (with policy
    checkpoints, `Assessment.check_state_dict` gives them); `mid_batch`: a stop cut this
    step's batch short, so this step's evaluation, if one is due, is still to come."""
    if updates is None:
        first = max(cfg.learning_starts, 1)  # the first step whose update may run
        rounds = step // cfg.train_freq - (first - 1) // cfg.train_freq if step >= first else 0
        updates = rounds * cfg.train_freq
    evaluations = 0
    if cfg.eval_episodes > 0:
        evaluations = step // cfg.eval_every
        evaluations += step == cfg.total_steps and step % cfg.eval_every != 0
        evaluations -= mid_batch and (step % cfg.eval_every == 0 or step == cfg.total_steps)
    return {
        "updates": updates,
        "train_rows": updates // cfg.log_every,
        "evaluations": evaluations,
        "buffer_size": min(step, cfg.buffer_size),
        "buffer_pos": step % cfg.buffer_size,
    }


@dataclass(frozen=True)
class Parts:
    """The trainer's parts, each the owner of its part of a checkpoint."""

    counters: Counters
    episode: Episode
    agent: TD3Agent
    buffer: ReplayBuffer
    exploration: Exploration
    assessment: Assessment | None = None  # TD7's, with policy checkpoints

    def state_dict(
        self, wall_time: float, csv_rows: dict[str, int], rng: dict[str, Any] | None = None
    ) -> dict[str, Any]:
        """Everything needed to continue as if never stopped, part by part. `rng`: the
        process generators' state as this run left them, where the process is not its own
        (a population's members share it); else the process's now."""
        extra = {} if self.assessment is None else {"assessment": self.assessment.state_dict()}
        return {
            "loop": {
                **self.counters.state_dict(),
                "wall_time": wall_time,
                "csv_rows": csv_rows,
            },
            "episode": self.episode.state_dict(),
            "agent": self.agent.state_dict(),
            "buffer": self.buffer.state_dict(),
            "exploration": self.exploration.state_dict(),
            "rng": global_rng_state() if rng is None else rng,
            **extra,
        }

    def check_state_dict(
        self,
        state: Any,
        cfg: Config,
        bounds: tuple[np.ndarray, np.ndarray],
        episode_start: Callable[[int], int | None],
    ) -> None:
        """Every part checks its own state, against what the loop's schedule says its
        counters are at the checkpoint's step (`expected_counts`). `bounds`: the
        observation space's; `episode_start`: the step at which the episode in progress
        of a checkpoint that saw that many episodes end began. With policy checkpoints the
        updates follow from the assessment's state and the episode in progress instead
        (`Assessment.check_state_dict`), which are checked first."""
        need(isinstance(state, dict), "no checkpoint state")
        wrong = sorted(set(state) ^ parts(cfg))
        need(not wrong, f"checkpoint state has the parts {wrong} wrong")
        updates, pending = None, 0
        if self.assessment is not None:
            loop = state["loop"]
            need(
                isinstance(loop, dict)
                and is_count(loop.get("step"), 0, cfg.total_steps)
                and is_count(loop.get("episode"), 0, loop["step"]),
                "the loop's counters are not td3lab's",
            )
            step = loop["step"]
            self.episode.check_state_dict(state["episode"], step, episode_start(loop["episode"]))
            length = state["episode"]["actions"].shape[0]
            updates, pending = self.assessment.check_state_dict(state["assessment"], step, length)
        self.counters.check_state_dict(state["loop"], cfg, updates, pending > 0)
        step = state["loop"]["step"]
        counts = expected_counts(cfg, step, updates, pending > 0)
        started = episode_start(state["loop"]["episode"])
        self.episode.check_state_dict(state["episode"], step, started)
        self.agent.check_state_dict(state["agent"], updates=counts["updates"])
        self.buffer.check_state_dict(
            state["buffer"],
            size=counts["buffer_size"],
            pos=counts["buffer_pos"],
            bounds=bounds,
        )
        self.exploration.check_state_dict(state["exploration"])
        check_global_rng_state(state["rng"])

    def load_state_dict(self, state: dict[str, Any]) -> np.ndarray:
        """Load a state that `check_state_dict` has passed; the observation the checkpoint
        saw, where the replayed episode must arrive."""
        self.counters.load_state_dict(state["loop"])
        obs = self.episode.load_state_dict(state["episode"])
        self.agent.load_state_dict(state["agent"], check=False)
        self.buffer.load_state_dict(state["buffer"], check=False)
        self.exploration.load_state_dict(state["exploration"], check=False)
        if self.assessment is not None:
            self.assessment.load_state_dict(state["assessment"])
        load_global_rng_state(state["rng"])
        return obs

"""The training loop: collect a step, store it, update, log, evaluate, checkpoint.

The loop in `Trainer.run` reads top to bottom. Everything it carries between steps lives
on the Trainer, so that a checkpoint can hold it and `resume` can put it back.
"""

from __future__ import annotations

import contextlib
import errno
import functools
import os
import platform
import random
import signal
import subprocess
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch
from tqdm import tqdm

import td3lab
from td3lab.algo import fast
from td3lab.algo.agent import TD3Agent
from td3lab.algo.td3 import Batch
from td3lab.checks import check_generator, is_count, is_finite, need
from td3lab.config import Config, from_dict
from td3lab.errors import Diverged, RunFailed, StateError, UsageError
from td3lab.runfolder import checkpoint as ckpt
from td3lab.runfolder import layout
from td3lab.runfolder.files import CsvLog, TensorBoard, complete_rows, read_csv, truncate_rows
from td3lab.train import allocator
from td3lab.train.buffer import ReplayBuffer
from td3lab.train.divergence import check_action, check_row, check_state
from td3lab.train.envs import (
    EVAL_STREAM,
    TRAIN_STREAM,
    ActionScaler,
    env_id_from_file,
    episode_env,
    episode_seed,
    make_env,
)
from td3lab.train.evaluation import EvalResult, evaluate
from td3lab.train.exploration import Exploration
from td3lab.train.memory import check_fits
from td3lab.train.policies import save_policy


class Interrupted(Exception):
    """Training stopped by SIGINT/SIGTERM after writing a checkpoint."""

    def __init__(self, signum: int, step: int) -> None:
        super().__init__(f"stopped by signal {signum} at step {step}")
        self.signum = signum
        self.step = step


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise UsageError(f"device '{name}' requested but no CUDA device is available")
    return torch.device(name)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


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

    def check_state_dict(self, state: Any, cfg: Config) -> None:
        """The counters against the config's schedule and against each other."""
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
        counts = expected_counts(cfg, step)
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


class Trainer:
    """One run: its environments, agent, buffer, exploration, counters and run folder."""

    def __init__(
        self,
        cfg: Config,
        out: Path,
        progress: bool = True,
        precision: str | None = None,
        compile: bool | None = None,
    ) -> None:
        """`precision` and `compile`: the arithmetic a resumed run trained with, which it
        keeps (`open_run`); None: the config's."""
        self.cfg = cfg
        self.out = Path(out)
        self.progress = progress
        self.device = resolve_device(cfg.device)
        self.env = make_env(cfg.env_id)
        self.scale = ActionScaler(self.env.action_space)
        obs_dim = self.env.observation_space.shape[0]
        act_dim = self.env.action_space.shape[0]
        check_fits(cfg, obs_dim, act_dim, self.device)  # before the buffer is allocated
        fast.prepare_process(self.device)
        seed_everything(cfg.seed)
        self.agent = TD3Agent(cfg, obs_dim, act_dim, self.device, precision, compile)
        self.buffer = ReplayBuffer(cfg.buffer_size, obs_dim, act_dim, self.device, cfg.seed + 2)
        self.exploration = Exploration(cfg, act_dim)
        self.counters = Counters()
        self.episode = Episode(obs_dim, act_dim)
        self.resumed_from: int | None = None
        self.extended_from: int | None = None  # the total_steps a resume extends the run from
        self.resumed_obs: np.ndarray | None = None  # where the replayed episode must arrive
        self.stop_signal: int | None = None
        self.started = time.perf_counter()
        self.last_log = (self.started, 0)  # (time, updates) at the last train row
        self.lock: IO[str] | None = None
        self.logs: dict[str, CsvLog] = {}
        self.tb: TensorBoard | None = None
        self.last_checkpoint: int | None = None  # step of the latest checkpoint on disk
        self.notes: list[str] = []  # one line each, for the user: what resume fell back from
        # The member folders' names when this run trains in a population (run.json says
        # so: a population resumes only with exactly the runs it trained with).
        self.population: list[str] | None = None
        # What resuming leaves to change in the folder: damaged and later checkpoints.
        self._settle: tuple[list[tuple[Path, str]], list[Path]] = ([], [])

    @property
    def step(self) -> int:
        return self.counters.step

    # ---------------------------------------------------------------- the loop
    def run(self) -> None:
        cfg, buffer, counters = self.cfg, self.buffer, self.counters
        self.started = time.perf_counter()
        bar = tqdm(
            total=cfg.total_steps,
            initial=counters.step,
            unit="step",
            disable=not self.progress,
            dynamic_ncols=True,
            smoothing=0.05,
        )
        handlers: dict[int, Any] = {}

        def collect() -> None:
            if self._collect():  # an episode ended
                bar.set_postfix_str(self._postfix(), refresh=False)
            bar.update(1)

        try:
            self._open_logs()
            self.write_status("running")
            self._begin_episode()
            self.last_log = (time.perf_counter(), self.agent.updates)
            handlers = self._catch_signals()
            while counters.step < cfg.total_steps:
                if self.stop_signal is not None:
                    self.save_checkpoint()
                    self.write_status("interrupted")
                    raise Interrupted(self.stop_signal, counters.step)
                if self._checkpoint_due(counters.step):
                    self.save_checkpoint()

                collect()

                # Learn: one update per environment step once past the random phase
                # (with train_freq K > 1: K updates back to back every K steps).
                step = counters.step
                if step >= cfg.learning_starts and step % cfg.train_freq == 0:
                    batches = [(step, buffer.sample(cfg.batch_size)) for _ in range(cfg.train_freq)]
                    # A critic-only update leaves the actor as it is, so the next step's
                    # action does not wait for it: collect that step first and run both
                    # updates back to back. The same run in another order, which switches
                    # half as often between updates and environment steps (docs/speed.md).
                    if self._can_collect_ahead():
                        collect()
                        batches.append((counters.step, buffer.sample(cfg.batch_size)))
                    for at, batch in batches:
                        self._learn(at, batch)

                if self._eval_due(counters.step):
                    self._evaluate()
                    bar.set_postfix_str(self._postfix(), refresh=False)
            self.save_checkpoint()
            self.tb.close()  # the last flush of TensorBoard: its errors count before "finished"
            self.write_status("finished")
        except Diverged as e:  # NaN or inf: stopped before anything of it was written
            raise self._diverged(e) from None
        except OSError as e:  # a full disk, a folder removed under the run: one line
            raise self._failed(e) from None
        finally:
            for signum, handler in handlers.items():
                signal.signal(signum, handler)
            bar.close()
            self._close_logs(quiet=True)

    def _failed(self, error: OSError) -> RunFailed:
        """run.json says why the run stopped; the error says it in one line."""
        if error.errno == errno.ENOSPC:
            reason = "no space left on device"
        else:
            reason = error.strerror or str(error) or type(error).__name__
        where = f" writing {error.filename}" if error.filename else ""
        kept = (
            f"the last checkpoint at step {self.last_checkpoint} is intact"
            if self.last_checkpoint is not None
            else "no checkpoint had been written"
        )
        message = f"{reason}{where}; {kept}"
        with contextlib.suppress(OSError):  # the disk may still be full
            self.write_status("failed", reason=message)
        return RunFailed(message)

    def _diverged(self, error: Diverged) -> Diverged:
        """run.json says where the run diverged and which checkpoint is the last finite one;
        the error says it in one line."""
        kept = (
            f"the last finite checkpoint is step {self.last_checkpoint:,}"
            if self.last_checkpoint is not None
            else "no checkpoint had been written"
        )
        message = f"{error}; {kept}"
        self.write_status("diverged", reason=message, diverged_at=error.step)
        return Diverged(message, error.step)

    def _collect(self, policy: Callable[[], np.ndarray] | None = None) -> bool:
        """One environment step, stored; the episode's row when it ends (then True).
        `policy` gives μ(s) where another computes it (a population, for all its agents)."""
        counters, episode = self.counters, self.episode
        if policy is None:
            policy = lambda: self.agent.policy(episode.obs)  # noqa: E731
        # Act: uniform random actions until learning starts, then μ(s) + Gaussian noise.
        action = self.exploration.action(counters.step, policy)
        check_action(action, counters.step + 1)  # before the environment or buffer sees it
        next_obs, reward, terminated, truncated, _ = self.env.step(self.scale(action))
        self.buffer.add(episode.obs, action, reward, next_obs, terminated)
        episode.obs = next_obs
        episode.ret += float(reward)
        episode.actions.append(action)
        counters.step += 1
        if terminated or truncated:
            row = {
                "step": counters.step,
                "episode": counters.episode,
                "return": episode.ret,
                "length": len(episode.actions),
                "exploration_sigma": self.exploration.sigma(counters.step - 1),
                "wall_time": self.wall_time(),
            }
            check_row(row, counters.step)
            self.logs["episodes"].write(row)
            self.tb.scalars("episode", row, counters.step)
            counters.last_return = episode.ret
            counters.episode += 1
            self._begin_episode()
            return True
        return False

    def _learn(self, step: int, batch: Batch) -> None:
        """One update on `batch`, sampled at `step`; every `log_every` updates, a train row."""
        self.agent.update(batch)
        self._train_row(step)

    def _train_row(self, step: int) -> None:
        """The train row of the update just made at `step`, when one is due."""
        agent = self.agent
        if agent.updates % self.cfg.log_every != 0:
            return
        now = time.perf_counter()
        last_time, last_updates = self.last_log
        row = {
            "step": step,
            "updates": agent.updates,
            **agent.stats.read(self.cfg.n_critics),
            "updates_per_s": (agent.updates - last_updates) / (now - last_time),
            "wall_time": self.wall_time(),
        }
        check_row(row, step)
        self.last_log = (now, agent.updates)
        self.logs["train"].write(row)
        self.tb.scalars("train", row, step)

    def _can_collect_ahead(self) -> bool:
        """Whether the next step may be collected before this step's update: the update
        leaves the actor as it is (not an actor update), and nothing between the two steps
        reads the critics or saves the run (an evaluation, a checkpoint, a stop)."""
        cfg, step = self.cfg, self.counters.step
        return (
            cfg.train_freq == 1
            and not self.agent.actor_update_due()
            and step < cfg.total_steps
            and not self._eval_due(step)
            and not self._checkpoint_due(step)
            and self.stop_signal is None
        )

    def _checkpoint_due(self, step: int) -> bool:
        """Whether a checkpoint follows step `step`'s update (not the one resumed from)."""
        every = self.cfg.checkpoint_every
        return bool(every) and step % every == 0 and step > (self.resumed_from or 0)

    def _eval_due(self, step: int) -> bool:
        """Whether an evaluation follows step `step`'s update."""
        cfg = self.cfg
        return cfg.eval_episodes > 0 and (step % cfg.eval_every == 0 or step == cfg.total_steps)

    def _begin_episode(self) -> None:
        """Reset with the episode's own seed; on resume, replay its actions so far."""
        episode = self.episode
        self.env.close()
        seed = episode_seed(self.cfg.seed, TRAIN_STREAM, self.counters.episode)
        self.env, episode.obs = episode_env(self.cfg.env_id, seed)
        checkpoint_obs, self.resumed_obs = self.resumed_obs, None
        if checkpoint_obs is None or not episode.actions:
            episode.ret, episode.actions = 0.0, []
            return
        for action in episode.actions:
            episode.obs, *_ = self.env.step(self.scale(action))
        if not np.array_equal(episode.obs, checkpoint_obs):
            warnings.warn(
                f"{self.cfg.env_id} did not replay to the checkpoint's state: "
                "the resumed run is valid but will not match an uninterrupted one bit for bit",
                stacklevel=1,
            )
            episode.obs = checkpoint_obs

    def eval_seeds(self) -> list[int]:
        """The episode seeds of the next evaluation."""
        cfg = self.cfg
        first = self.counters.evaluations * cfg.eval_episodes
        return [episode_seed(cfg.seed, EVAL_STREAM, first + j) for j in range(cfg.eval_episodes)]

    def _evaluate(self) -> None:
        self.check_networks()
        self._record_eval(evaluate(self.agent, self.cfg.env_id, self.eval_seeds(), self.cfg.gamma))

    def _record_eval(self, result: EvalResult) -> None:
        """The evaluation's row, the best policy when it is the best so far, run.json."""
        cfg, counters = self.cfg, self.counters
        counters.evaluations += 1
        row = {"step": counters.step, **result.row(), "wall_time": self.wall_time()}
        check_row(row, counters.step)
        self.logs["evals"].write(row)
        self.tb.scalars("eval", row, counters.step)
        counters.last_eval = row["return_mean"]
        if counters.best_eval is None or row["return_mean"] > counters.best_eval[0]:
            counters.best_eval = (row["return_mean"], counters.step)
            info = {"step": counters.step, "return_mean": row["return_mean"]}
            save_policy(self.out / layout.BEST, self.agent, cfg, info)
        self.write_status("running")

    def check_networks(self) -> None:
        """The agent's networks are finite: before an evaluation steps environments with
        the actor, and saves it as the best policy."""
        networks = {name: net.state_dict() for name, net in self.agent.networks().items()}
        check_state(networks, self.counters.step, "the networks")

    def _catch_signals(self) -> dict[int, Any]:
        return catch_signals(self)

    # ---------------------------------------------------------------- run folder
    def _open_logs(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        if self.lock is None:
            self.lock = layout.lock_run(self.out)
        if self.resumed_from is None:
            layout.write_config(self.out, self.cfg.to_dict())
        self.logs = {
            name: CsvLog(layout.log_path(self.out, name), header)
            for name, header in layout.LOGS.items()
        }
        self.tb = TensorBoard(self.out / layout.TENSORBOARD, purge_step=self.resumed_from)

    def _close_logs(self, quiet: bool = False) -> None:
        """Close what is open (again is a no-op); `quiet` after a failure already reported."""
        for log in self.logs.values():
            log.close()
        if self.tb is not None:
            self.tb.close(quiet=quiet)
        if self.lock is not None:
            self.lock.close()
            self.lock = None

    def wall_time(self) -> float:
        return self.counters.wall_time + time.perf_counter() - self.started

    def write_status(
        self, status: str, reason: str | None = None, diverged_at: int | None = None
    ) -> None:
        wall = self.wall_time()
        counters, agent = self.counters, self.agent
        best = counters.best_eval
        layout.write_status(
            self.out,
            {
                "status": status,
                "reason": reason,
                "algo": self.cfg.algo,
                "env_id": self.cfg.env_id,
                "seed": self.cfg.seed,
                "total_steps": self.cfg.total_steps,
                "steps_done": counters.step,
                "episodes_done": counters.episode,
                "updates_done": agent.updates,
                "wall_time": wall,
                "steps_per_s": counters.step / wall if wall > 0 else None,
                "updates_per_s": agent.updates / wall if wall > 0 else None,
                "device": str(self.device),
                "device_name": _device_name(self.device),
                "threads": torch.get_num_threads(),
                "allocator": allocator.current(),
                "precision": agent.precision,
                "compiled": agent.compiled,
                "compile_seconds": round(agent.compile_seconds, 3),
                "torch_version": torch.__version__,
                "td3lab_version": td3lab.__version__,
                "td3lab_commit": source_commit(),
                "cpu_cores": _cpu_cores(),
                "best_eval_return": best[0] if best else None,
                "best_eval_step": best[1] if best else None,
                "resumed_from_step": self.resumed_from,
                "population": self.population,
                "diverged_at_step": diverged_at,
            },
        )

    def _postfix(self) -> str:
        parts = []
        counters = self.counters
        if counters.last_return is not None:
            parts.append(f"ep {counters.episode} ret {counters.last_return:.1f}")
        if counters.last_eval is not None:
            parts.append(f"eval {counters.last_eval:.1f}")
        return ", ".join(parts)

    # ---------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue as if never stopped, part by part."""
        return {
            "loop": {
                **self.counters.state_dict(),
                "wall_time": self.wall_time(),
                "csv_rows": {name: log.rows for name, log in self.logs.items()},
            },
            "episode": self.episode.state_dict(),
            "agent": self.agent.state_dict(),
            "buffer": self.buffer.state_dict(),
            "exploration": self.exploration.state_dict(),
            "rng": global_rng_state(),
        }

    def load_state_dict(self, state: Any) -> None:
        """Every part checks its own state, against what the loop's schedule says its
        counters are at the checkpoint's step (`expected_counts`); only then is any loaded."""
        parts = {"loop", "episode", "agent", "buffer", "exploration", "rng"}
        need(isinstance(state, dict), "no checkpoint state")
        wrong = sorted(set(state) ^ parts)
        need(not wrong, f"checkpoint state has the parts {wrong} wrong")
        self.counters.check_state_dict(state["loop"], self.cfg)
        step = state["loop"]["step"]
        counts = expected_counts(self.cfg, step)
        started = self._episode_start(state["loop"]["episode"])
        self.episode.check_state_dict(state["episode"], step, started)
        self.agent.check_state_dict(state["agent"], updates=counts["updates"])
        space = self.env.observation_space
        self.buffer.check_state_dict(
            state["buffer"],
            size=counts["buffer_size"],
            pos=counts["buffer_pos"],
            bounds=(space.low, space.high),
        )
        self.exploration.check_state_dict(state["exploration"])
        check_global_rng_state(state["rng"])
        # Everything is checked: load.
        self.counters.load_state_dict(state["loop"])
        self.resumed_obs = self.episode.load_state_dict(state["episode"])
        self.agent.load_state_dict(state["agent"], check=False)
        self.buffer.load_state_dict(state["buffer"], check=False)
        self.exploration.load_state_dict(state["exploration"], check=False)
        load_global_rng_state(state["rng"])

    def _episode_start(self, episodes: int) -> int | None:
        """The step at which the episode in progress of a checkpoint that saw `episodes`
        episodes end began: where the last of them ended, which only episodes.csv says (0
        before the first ends). None where episodes.csv lacks that row: `open_run` refuses
        a CSV shorter than its checkpoint saw, naming it."""
        if episodes == 0:
            return 0
        path = layout.log_path(self.out, "episodes")
        rows = read_csv(path) if path.is_file() else []
        if len(rows) < episodes:
            return None
        row = rows[episodes - 1]
        ended = row.get("step") or ""
        need(
            row.get("episode") == str(episodes - 1) and ended.isdigit(),
            f"{path.name} row {episodes} does not say where episode {episodes - 1} ended",
        )
        return int(ended)

    def save_checkpoint(self, prune: bool = True) -> Path:
        """Everything needed to continue as if never stopped, in one atomic file. A
        population prunes only once every member has written its own (`prune=False`)."""
        folder = layout.checkpoint_dir(self.out)
        folder.mkdir(exist_ok=True)
        path = folder / layout.checkpoint_name(self.counters.step)
        state = self.state_dict()
        check_state(state, self.counters.step, "the checkpoint")  # the last one stays finite
        ckpt.write_state(path, ckpt.FORMAT, self.cfg, state)
        self.last_checkpoint = self.counters.step
        if prune:
            self._prune()
        return path

    def _prune(self) -> None:
        for old in layout.list_checkpoints(self.out)[: -self.cfg.keep_checkpoints]:
            old.unlink(missing_ok=True)

    def complete(self) -> None:
        """Finish a run whose final checkpoint exists: a kill between that checkpoint and
        run.json leaves it "running" with a surplus checkpoint until this is done."""
        self.started = time.perf_counter()
        self._prune()
        # A run.json that says finished holds the real run's figures (rates, compile time).
        status = layout.read_status(self.out)
        if not status.finished(self.cfg.total_steps) or status.steps_done != self.counters.step:
            self.write_status("finished")
        self._close_logs()

    def load_checkpoint(self, path: Path) -> None:
        """Put the run back as the checkpoint saw it, after checking every value in it
        (`load_state_dict`): a damaged or rewritten file is refused before any file of the
        run is touched."""
        loaded = ckpt.read(path, formats=(ckpt.FORMAT,))
        # Both through this td3lab's schema: a field added since the checkpoint was written
        # takes its default, which means what the run trained with. A checkpoint from before
        # the run was extended says its shorter total_steps; the checks of its state against
        # the longer schedule (`expected_counts`) answer for the rest.
        written, here = loaded.config().to_dict(), self.cfg.to_dict()
        if written.pop("total_steps") > here.pop("total_steps") or written != here:
            raise UsageError(
                f"{path} was written by a different config than {self.out}/{layout.CONFIG}"
            )
        try:
            self.load_state_dict(ckpt.read_state(loaded))
        except UsageError:
            raise
        except StateError as e:
            raise UsageError(f"{path}: {e}") from None
        except (
            KeyError,
            TypeError,
            ValueError,
            RuntimeError,
            OverflowError,
            RecursionError,
        ) as e:
            raise UsageError(f"{path} is an incomplete or damaged checkpoint ({e!r})") from None
        self.resumed_from = self.last_checkpoint = self.counters.step

    @classmethod
    def resume(
        cls,
        run: Path,
        progress: bool = True,
        env_id: str | None = None,
        total_steps: int | None = None,
    ) -> Trainer:
        """A Trainer that carries on a run folder from its latest intact checkpoint.

        A checkpoint whose content hash fails (bit rot, a copy cut short) is set aside as
        `NAME.damaged` and the one before it is used, with a line in `notes`; any other
        fault of a checkpoint or of the folder is refused before a file is changed.
        `env_id` is the id the user gave on the command line (see `env_id_from_file`);
        `total_steps`, a longer end for the run (`open_run`)."""
        trainer = cls.open_run(run, progress, env_id, total_steps=total_steps)
        trainer.settle()
        return trainer

    @classmethod
    def open_run(
        cls,
        run: Path,
        progress: bool = True,
        env_id: str | None = None,
        until: int | None = None,
        total_steps: int | None = None,
    ) -> Trainer:
        """`resume`'s checks and loading, with no file of the run changed yet: `settle`
        makes the changes. `until`: resume from the latest checkpoint at or before this
        step (a population's members resume at the step they all have); the later ones
        are removed when it settles. `total_steps`: extend the run to it (`check_extension`
        refuses what would not be exact); `settle` writes it into config.json.

        The run keeps the arithmetic it trained with (`kept_arithmetic`): the precision and
        compile setting run.json records, whatever `precision=auto` would pick here."""
        run = Path(run)
        if not run.exists():
            raise UsageError(f"{run} does not exist")
        if not run.is_dir():
            raise UsageError(f"{run} is not a run folder (it is a file)")
        values = layout.read_config(run)
        cfg = from_dict(values)
        env_id_from_file(cfg.env_id, run / layout.CONFIG, env_id)
        old_total = cfg.total_steps
        if total_steps is not None and total_steps != old_total:
            check_extension(cfg, total_steps, layout.resume_step(run), run)
            # The new total checked as any config's is.
            cfg = from_dict({**values, "total_steps": total_steps})
        precision, compile, notes = kept_arithmetic(cfg, layout.read_status(run), run)
        trainer = cls(cfg, run, progress=progress, precision=precision, compile=compile)
        trainer.notes += notes
        if cfg.total_steps != old_total:
            trainer.extended_from = old_total
        trainer.lock = layout.lock_run(run)  # before touching any file of the run
        found = layout.list_checkpoints(run)
        later = [p for p in found if until is not None and layout.checkpoint_step(p.name) > until]
        found = [p for p in found if p not in later]
        damaged: list[tuple[Path, str]] = []
        for path in reversed(found):
            try:
                trainer.load_checkpoint(path)
                break
            except ckpt.DamagedFile as e:
                damaged.append((path, str(e)))
        else:
            if found:
                raise UsageError(f"{damaged[0][1]}, and no earlier checkpoint is intact")
            if until:  # a population's step that this run does not have
                raise UsageError(f"{run} has no checkpoint at or before step {until:,}")
            trainer.resumed_from = 0  # killed before its first checkpoint: start over
        rows = trainer.counters.csv_rows
        for name in layout.LOGS:
            on_disk = complete_rows(layout.log_path(run, name))
            if on_disk < rows[name]:
                raise UsageError(
                    f"{layout.log_path(run, name)} has {on_disk} rows, its checkpoint saw "
                    f"{rows[name]}"
                )
        trainer._settle = (damaged, later)
        return trainer

    def settle(self) -> None:
        """The changes of the run folder that `open_run` checked and left to do."""
        run, rows = self.out, self.counters.csv_rows
        damaged, later = self._settle
        for path in layout.stale_temporaries(run):
            path.unlink(missing_ok=True)
        for path, why in damaged:
            name = layout.set_aside(path)
            self.notes.append(f"{why}; set aside as {name}, resuming from step {self.step}")
        for path in later:  # the population recomputes them, exactly
            path.unlink(missing_ok=True)
        for name, header in layout.LOGS.items():
            truncate_rows(layout.log_path(run, name), header, rows[name])
        if self.extended_from is not None:  # every check has passed: the new end
            values = layout.read_config(run)
            if values.get("total_steps") != self.cfg.total_steps:
                layout.write_config(run, {**values, "total_steps": self.cfg.total_steps})
        self._settle = ([], [])


def catch_signals(owner: Any) -> dict[int, Any]:
    """SIGINT and SIGTERM set `owner.stop_signal`, which the loop checks at every step;
    the handlers they replace, to put back."""

    def stop(signum: int, frame: Any) -> None:
        owner.stop_signal = signum

    old = {}
    for signum in (signal.SIGINT, signal.SIGTERM):
        try:
            old[signum] = signal.signal(signum, stop)
        except ValueError:  # not the main thread: signals stay with the caller
            pass
    return old


def expected_counts(cfg: Config, step: int) -> dict[str, int]:
    """What a run's counters are after `step` steps: the loop's schedule, counted."""
    first = max(cfg.learning_starts, 1)  # the first step whose update may run
    rounds = step // cfg.train_freq - (first - 1) // cfg.train_freq if step >= first else 0
    updates = rounds * cfg.train_freq
    evaluations = 0
    if cfg.eval_episodes > 0:
        evaluations = step // cfg.eval_every
        evaluations += step == cfg.total_steps and step % cfg.eval_every != 0
    return {
        "updates": updates,
        "train_rows": updates // cfg.log_every,
        "evaluations": evaluations,
        "buffer_size": min(step, cfg.buffer_size),
        "buffer_pos": step % cfg.buffer_size,
    }


def check_extension(cfg: Config, total_steps: int, done: int, run: Path) -> None:
    """Refuse, in one line, to train a run of `cfg` whose latest checkpoint is at step
    `done` to `total_steps` instead, where that would not give the run trained to
    `total_steps` from the start: a shorter run (it may have trained past its new end),
    or a longer one after its final evaluation at a step that is no multiple of
    `eval_every` (`_eval_due`), which that run would not have. Nothing else of a run
    depends on its total_steps (exploration decays over `noise_decay_steps`)."""
    old = cfg.total_steps
    if total_steps < old:
        raise UsageError(
            f"{run} trains to {old:,} steps ({done:,} done); --total-steps {total_steps:,} "
            "would shorten it, and a run can only be extended"
        )
    if total_steps > old and done >= old and cfg.eval_episodes > 0 and old % cfg.eval_every:
        raise UsageError(
            f"{run} cannot be extended exactly: it evaluated at its end, step {old:,}, no "
            f"multiple of eval_every={cfg.eval_every:,}; a run trained to {total_steps:,} "
            "from the start has no evaluation there"
        )


def kept_arithmetic(
    cfg: Config, status: layout.Status, run: Path
) -> tuple[str | None, bool | None, list[str]]:
    """The precision and compile setting a resumed run of `cfg` keeps, and a line for the
    user where they differ from what this machine would pick. Where the config leaves
    them to the machine (`precision=auto`; compile=true, eager where there was no
    compiler), run.json's record of what the run trained with stands: a run started in
    fp32 goes on in fp32 on a CPU with native bfloat16. None: the config's (a run.json
    from before these were recorded, or none yet)."""
    path, recorded = run / layout.STATUS, status.values or {}
    device = resolve_device(cfg.device)
    precision, compile, notes = None, None, []
    if "precision" in recorded:
        value = recorded["precision"]
        if value not in ("fp32", "bf16"):
            raise UsageError(f"{path} says precision {value!r}, which is neither fp32 nor bf16")
        if cfg.precision == "auto":
            precision, here = value, fast.resolve_precision("auto", device)
            if value != here:
                notes.append(
                    f"trained in {value}; resuming in {value} (precision=auto would pick "
                    f"{here} on this machine)"
                )
    if "compiled" in recorded:
        value = recorded["compiled"]
        if not isinstance(value, bool):
            raise UsageError(f"{path} says compiled {value!r}, which is neither true nor false")
        if cfg.compile and not value:
            compile = False
            if fast.compiler_missing(device) is None:
                notes.append(
                    "trained with the update eager (compile=true could not compile it "
                    "there); resuming eagerly"
                )
    return precision, compile, notes


def _device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _cpu_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


@functools.cache
def source_commit() -> str | None:
    """The git commit of the td3lab source that runs, `+dirty` when it has uncommitted
    changes; None outside a git checkout (an installed wheel)."""
    here = Path(td3lab.__file__).resolve().parent
    try:

        def git(*args: str) -> str:
            return subprocess.run(
                ["git", "-C", str(here), *args],
                capture_output=True, text=True, timeout=10, check=True,
            ).stdout.strip()  # fmt: skip

        commit = git("rev-parse", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no", "--", ".")
    except (OSError, subprocess.SubprocessError):
        return None
    return f"{commit}+dirty" if dirty else commit

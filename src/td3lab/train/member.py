"""One run's record: its environment, agent, buffer, exploration, counters and run folder.

A `Member` owns everything of its run that a checkpoint holds or a file shows: it steps
its own environment with the action the loop gives it, writes its CSV rows, TensorBoard,
run.json, best policy and checkpoints. The loop (`train.loop.Loop`) drives K ≥ 1 of them;
a single run is a population of one. Its state's parts are in `train.state`, resuming in
`train.resume`, run.json's contents in `train.runinfo`.
"""

from __future__ import annotations

import contextlib
import functools
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np

from td3lab.algo import fast
from td3lab.algo.agent import TD3Agent
from td3lab.algo.td3 import Batch
from td3lab.config import Config
from td3lab.errors import Diverged, RunFailed
from td3lab.runfolder import checkpoint as ckpt
from td3lab.runfolder import layout
from td3lab.runfolder.files import CsvLog, TensorBoard
from td3lab.train import resume, runinfo
from td3lab.train.assessment import Assessment
from td3lab.train.buffer import ReplayBuffer
from td3lab.train.divergence import check_action, check_row, check_state
from td3lab.train.envs import (
    EVAL_STREAM,
    TRAIN_STREAM,
    ActionScaler,
    episode_env,
    episode_seed,
    make_env,
)
from td3lab.train.evaluation import EvalResult, evaluate
from td3lab.train.exploration import Exploration
from td3lab.train.memory import check_fits
from td3lab.train.policies import save_policy
from td3lab.train.runinfo import resolve_device, seed_everything
from td3lab.train.state import Counters, Episode, Parts, global_rng_state


class Member:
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
        self.buffer = ReplayBuffer(
            cfg.buffer_size, obs_dim, act_dim, self.device, cfg.seed + 2, prioritized=cfg.lap
        )
        self.exploration = Exploration(cfg, act_dim)
        # TD7's policy checkpoints: when to keep the policy, and when to train.
        self.assessment = Assessment(cfg) if cfg.policy_checkpoints else None
        self.counters = Counters()
        self.episode = Episode(obs_dim, act_dim)
        # The process generators as this run's own seeding left them: nothing draws from
        # them after, and a population's members, each seeded in turn, share the process.
        self.rng = global_rng_state()
        self.resumed_from: int | None = None
        self.extended_from: int | None = None  # the total_steps a resume extends the run from
        self.resumed_obs: np.ndarray | None = None  # where the replayed episode must arrive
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
        self._settle: resume.Pending = ([], [])

    @property
    def step(self) -> int:
        return self.counters.step

    @property
    def trained(self) -> bool:
        """Whether nothing is left to train: at total_steps, and no batch of TD7's updates
        cut short there by a stop (its rest and the final evaluation still to make)."""
        pending = self.assessment.pending if self.assessment is not None else 0
        return self.step >= self.cfg.total_steps and not pending

    @property
    def obs(self) -> np.ndarray:
        """The observation the next action is for."""
        return self.episode.obs

    def start(self, started: float) -> None:
        """The run folder opened for training from `started` (perf_counter), run.json
        saying running, and the episode in progress begun (replayed on resume)."""
        self.started = started
        self._open_logs()
        self.write_status("running")
        self._begin_episode()
        self.last_log = (time.perf_counter(), self.agent.updates)

    def failed(self, error: OSError) -> RunFailed:
        """run.json says why the run stopped; the error says it in one line."""
        message = runinfo.failure(error, self.last_checkpoint)
        with contextlib.suppress(OSError):  # the disk may still be full
            self.write_status("failed", reason=message)
        return RunFailed(message)

    def diverged(self, error: Diverged) -> Diverged:
        """run.json says where the run diverged and which checkpoint is the last finite one;
        the error says it in one line."""
        message = runinfo.divergence(error, self.last_checkpoint)
        self.write_status("diverged", reason=message, diverged_at=error.step)
        return Diverged(message, error.step)

    def collect(self, policy: Callable[[], np.ndarray]) -> tuple[int, float] | None:
        """One environment step, stored; the episode's row when it ends, and then its
        length and return (else None). `policy` gives μ(s) of `obs` (the loop computes it:
        the agent's own, or a population's for all its agents at once)."""
        counters, episode = self.counters, self.episode
        # Act: uniform random actions until learning starts, then μ(s) + Gaussian noise.
        started = self.assessment.training_started if self.assessment is not None else None
        action = self.exploration.action(counters.step, policy, started)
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
                "exploration_sigma": self.exploration.sigma(counters.step - 1, started),
                "wall_time": self.wall_time(),
            }
            check_row(row, counters.step)
            self.logs["episodes"].write(row)
            self.tb.scalars("episode", row, counters.step)
            counters.last_return = episode.ret
            counters.episode += 1
            ended = (len(episode.actions), episode.ret)
            self._begin_episode()
            return ended
        return None

    def sample(self, size: int) -> Batch:
        """A batch of `size` from this run's buffer, with its own generator."""
        return self.buffer.sample(size)

    def write_priorities(self, priorities: Any, target_updated: bool) -> None:
        """LAP: the priorities of the batch just trained on (sampled last, `sample`) into
        the buffer; at a target update, the max priority reset to the stored max."""
        self.buffer.update_priority(self.buffer.indices, priorities)
        if target_updated:
            self.buffer.reset_max_priority()

    def train_row(self, step: int) -> None:
        """The train row of the update just made at `step`, when one is due."""
        agent = self.agent
        if agent.updates % self.cfg.log_every != 0:
            return
        now = time.perf_counter()
        last_time, last_updates = self.last_log
        row = {
            "step": step,
            "updates": agent.updates,
            **agent.stats.read(self.cfg.n_critics, self.cfg.sale),
            "updates_per_s": (agent.updates - last_updates) / (now - last_time),
            "wall_time": self.wall_time(),
        }
        check_row(row, step)
        self.last_log = (now, agent.updates)
        self.logs["train"].write(row)
        self.tb.scalars("train", row, step)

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

    def evaluate(self) -> EvalResult:
        """This run's evaluation by its own agent (a population evaluates its K at once)."""
        return evaluate(
            self.agent, self.cfg.env_id, self.eval_seeds(), self.cfg.gamma, step=self.step
        )

    def record_eval(self, result: EvalResult) -> None:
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
        # TensorBoard drops a killed run's events from `purge_step` on: those past the
        # checkpoint. Its own step's (an evaluation, an episode's end) came before it.
        resumed = self.resumed_from
        self.tb = TensorBoard(
            self.out / layout.TENSORBOARD, None if resumed is None else resumed + 1
        )

    def close_tensorboard(self) -> None:
        """TensorBoard's last flush, whose errors count before run.json says finished."""
        self.tb.close()

    def close_logs(self, quiet: bool = False) -> None:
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
        runinfo.write_status(
            self.out,
            status,
            cfg=self.cfg,
            device=self.device,
            agent=self.agent,
            counters=self.counters,
            wall=self.wall_time(),
            resumed_from=self.resumed_from,
            population=self.population,
            reason=reason,
            diverged_at=diverged_at,
        )

    # ---------------------------------------------------------------- checkpoints
    def _parts(self) -> Parts:
        return Parts(
            self.counters, self.episode, self.agent, self.buffer, self.exploration, self.assessment
        )

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue as if never stopped, part by part."""
        wall = self.wall_time()
        rows = {name: log.rows for name, log in self.logs.items()}
        return self._parts().state_dict(wall, rows, self.rng if self.population else None)

    def load_state_dict(self, state: Any) -> None:
        """Every part checks its own state, against what the loop's schedule says its
        counters are at the checkpoint's step (`expected_counts`); only then is any loaded."""
        space = self.env.observation_space
        episode_start = functools.partial(resume.episode_start, self.out)
        parts = self._parts()
        parts.check_state_dict(state, self.cfg, (space.low, space.high), episode_start)
        self.resumed_obs = parts.load_state_dict(state)
        self.rng = state["rng"]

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
            self.prune()
        return path

    def prune(self) -> None:
        for old in layout.list_checkpoints(self.out)[: -self.cfg.keep_checkpoints]:
            old.unlink(missing_ok=True)

    def complete(self) -> None:
        """Finish a run whose final checkpoint exists: a kill between that checkpoint and
        run.json leaves it "running" with a surplus checkpoint until this is done."""
        self.started = time.perf_counter()
        self.prune()
        # A run.json that says finished holds the real run's figures (rates, compile time).
        status = layout.read_status(self.out)
        if not status.finished(self.cfg.total_steps) or status.steps_done != self.counters.step:
            self.write_status("finished")
        self.close_logs()

    @classmethod
    def resume(
        cls,
        run: Path,
        progress: bool = True,
        env_id: str | None = None,
        total_steps: int | None = None,
    ) -> Member:
        """A Member that carries on a run folder from its latest intact checkpoint
        (`resume.open_run`, then `settle`)."""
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
    ) -> Member:
        """`resume`'s checks and loading, with no file of the run changed yet
        (`resume.open_run`): `settle` makes the changes."""
        trainer, pending = resume.open_run(cls, run, progress, env_id, until, total_steps)
        trainer._settle = pending
        return trainer

    def settle(self) -> None:
        """The changes of the run folder that `open_run` checked and left to do."""
        extend_to = self.cfg.total_steps if self.extended_from is not None else None
        rows = self.counters.csv_rows
        resume.settle(self.out, rows, self._settle, self.step, extend_to, self.notes)
        self._settle = ([], [])

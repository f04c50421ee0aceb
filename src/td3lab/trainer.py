"""The training loop: collect a step, store it, update, log, evaluate, checkpoint.

The loop in `Trainer.run` reads top to bottom. Everything it carries between steps lives
on the Trainer, so that a checkpoint can hold it and `resume` can put it back.
"""

from __future__ import annotations

import fcntl
import json
import platform
import random
import signal
import time
import warnings
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch
from tqdm import tqdm

import td3lab
from td3lab import allocator
from td3lab import checkpoint as ckpt
from td3lab.agent import TD3Agent
from td3lab.buffer import Batch, ReplayBuffer
from td3lab.config import Config, exploration_sigma, from_dict, write_json
from td3lab.envs import (
    EVAL_STREAM,
    TRAIN_STREAM,
    ActionScaler,
    episode_env,
    episode_seed,
    make_env,
)
from td3lab.errors import UsageError
from td3lab.evaluation import evaluate
from td3lab.logging import (
    EPISODES_HEADER,
    EVALS_HEADER,
    TRAIN_HEADER,
    CsvLog,
    TensorBoard,
    truncate_rows,
)

LOGS = {"episodes": EPISODES_HEADER, "evals": EVALS_HEADER, "train": TRAIN_HEADER}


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


class Trainer:
    """One run: its environments, agent, buffer, counters and run folder."""

    # Collect the step after a critic-only update before running that update (the same
    # run, in a faster order; see `_can_collect_ahead`). False runs strictly in order.
    collect_ahead = True

    def __init__(self, cfg: Config, out: Path, progress: bool = True) -> None:
        self.cfg = cfg
        self.out = Path(out)
        self.progress = progress
        self.device = resolve_device(cfg.device)
        self.env = make_env(cfg.env_id)
        self.scale = ActionScaler(self.env.action_space)
        obs_dim = self.env.observation_space.shape[0]
        act_dim = self.env.action_space.shape[0]
        seed_everything(cfg.seed)
        self.agent = TD3Agent(cfg, obs_dim, act_dim, self.device)
        self.buffer = ReplayBuffer(cfg.buffer_size, obs_dim, act_dim, self.device, cfg.seed + 2)
        self.rng = np.random.default_rng([cfg.seed, 3])
        self.step = 0
        self.episode = 0
        self.evaluations = 0
        self.best_eval: tuple[float, int] | None = None
        self.last_return: float | None = None
        self.last_eval: float | None = None
        self.wall_offset = 0.0
        # The episode in progress: replayed from its seed on resume.
        self.obs: np.ndarray | None = None
        self.ep_return = 0.0
        self.ep_actions: list[np.ndarray] = []
        self.resumed_from: int | None = None
        self.resumed_obs: np.ndarray | None = None
        self.stop_signal: int | None = None
        self.last_log = (0.0, 0)  # (time, updates) at the last train row
        self.lock: IO[str] | None = None

    # ---------------------------------------------------------------- the loop
    def run(self) -> None:
        cfg, buffer = self.cfg, self.buffer
        self._open_logs()
        self.started = time.perf_counter()
        self.write_status("running")
        bar = tqdm(
            total=cfg.total_steps,
            initial=self.step,
            unit="step",
            disable=not self.progress,
            dynamic_ncols=True,
            smoothing=0.05,
        )
        self._begin_episode()
        self.last_log = (time.perf_counter(), self.agent.updates)
        handlers = self._catch_signals()

        def collect() -> None:
            if self._collect():  # an episode ended
                bar.set_postfix_str(self._postfix(), refresh=False)
            bar.update(1)

        try:
            while self.step < cfg.total_steps:
                if self.stop_signal is not None:
                    self.save_checkpoint()
                    self.write_status("interrupted")
                    raise Interrupted(self.stop_signal, self.step)
                if self._checkpoint_due(self.step):
                    self.save_checkpoint()

                collect()

                # Learn: one update per environment step once past the random phase
                # (with train_freq K > 1: K updates back to back every K steps).
                if self.step >= cfg.learning_starts and self.step % cfg.train_freq == 0:
                    batches = [
                        (self.step, buffer.sample(cfg.batch_size)) for _ in range(cfg.train_freq)
                    ]
                    # A critic-only update leaves the actor as it is, so the next step's
                    # action does not wait for it: collect that step first and run both
                    # updates back to back. The same run in another order, which switches
                    # half as often between updates and environment steps (docs/speed.md).
                    if self._can_collect_ahead():
                        collect()
                        batches.append((self.step, buffer.sample(cfg.batch_size)))
                    for step, batch in batches:
                        self._learn(step, batch)

                if self._eval_due(self.step):
                    self._evaluate()
                    bar.set_postfix_str(self._postfix(), refresh=False)
            self.save_checkpoint()
            self.write_status("finished")
        finally:
            for signum, handler in handlers.items():
                signal.signal(signum, handler)
            bar.close()
            self._close_logs()

    def _collect(self) -> bool:
        """One environment step, stored; the episode's row when it ends (then True)."""
        cfg, agent = self.cfg, self.agent
        # Act: uniform random actions until learning starts, then μ(s) + Gaussian noise.
        sigma = exploration_sigma(cfg, self.step)
        if self.step < cfg.learning_starts:
            action = self.rng.uniform(-1.0, 1.0, agent.act_dim)
        else:
            action = agent.policy(self.obs) + self.rng.normal(0.0, sigma, agent.act_dim)
            action = np.clip(action, -1.0, 1.0)
        next_obs, reward, terminated, truncated, _ = self.env.step(self.scale(action))
        self.buffer.add(self.obs, action, reward, next_obs, terminated)
        self.obs = next_obs
        self.ep_return += float(reward)
        self.ep_actions.append(action)
        self.step += 1
        if terminated or truncated:
            row = {
                "step": self.step,
                "episode": self.episode,
                "return": self.ep_return,
                "length": len(self.ep_actions),
                "exploration_sigma": sigma,
                "wall_time": self.wall_time(),
            }
            self.logs["episodes"].write(row)
            self.tb.scalars("episode", row, self.step)
            self.last_return = self.ep_return
            self.episode += 1
            self._begin_episode()
            return True
        return False

    def _learn(self, step: int, batch: Batch) -> None:
        """One update on `batch`, sampled at `step`; every `log_every` updates, a train row."""
        agent = self.agent
        agent.update(batch)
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
        self.last_log = (now, agent.updates)
        self.logs["train"].write(row)
        self.tb.scalars("train", row, step)

    def _can_collect_ahead(self) -> bool:
        """Whether the next step may be collected before this step's update: the update
        leaves the actor as it is (not an actor update), and nothing between the two steps
        reads the critics or saves the run (an evaluation, a checkpoint, a stop)."""
        cfg, step = self.cfg, self.step
        return (
            self.collect_ahead
            and cfg.train_freq == 1
            and (self.agent.updates + 1) % cfg.policy_delay != 0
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
        self.env.close()
        seed = episode_seed(self.cfg.seed, TRAIN_STREAM, self.episode)
        self.env, self.obs = episode_env(self.cfg.env_id, seed)
        checkpoint_obs, self.resumed_obs = self.resumed_obs, None
        if checkpoint_obs is None or not self.ep_actions:
            self.ep_return, self.ep_actions = 0.0, []
            return
        for action in self.ep_actions:
            self.obs, *_ = self.env.step(self.scale(action))
        if not np.array_equal(self.obs, checkpoint_obs):
            warnings.warn(
                f"{self.cfg.env_id} did not replay to the checkpoint's state: "
                "the resumed run is valid but will not match an uninterrupted one bit for bit",
                stacklevel=1,
            )
            self.obs = checkpoint_obs

    def _evaluate(self) -> None:
        cfg = self.cfg
        first = self.evaluations * cfg.eval_episodes
        seeds = [episode_seed(cfg.seed, EVAL_STREAM, first + j) for j in range(cfg.eval_episodes)]
        result = evaluate(self.agent, cfg.env_id, seeds, cfg.gamma)
        self.evaluations += 1
        row = {"step": self.step, **result.row(), "wall_time": self.wall_time()}
        self.logs["evals"].write(row)
        self.tb.scalars("eval", row, self.step)
        self.last_eval = row["return_mean"]
        if self.best_eval is None or row["return_mean"] > self.best_eval[0]:
            self.best_eval = (row["return_mean"], self.step)
            ckpt.save_policy(
                self.out / ckpt.BEST_FILE,
                self.agent,
                cfg,
                {"step": self.step, "return_mean": row["return_mean"]},
            )
        self.write_status("running")

    def _catch_signals(self) -> dict[int, Any]:
        def stop(signum: int, frame: Any) -> None:
            self.stop_signal = signum

        old = {}
        for signum in (signal.SIGINT, signal.SIGTERM):
            try:
                old[signum] = signal.signal(signum, stop)
            except ValueError:  # not the main thread: signals stay with the caller
                pass
        return old

    # ---------------------------------------------------------------- run folder
    def _open_logs(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        if self.lock is None:
            self.lock = lock_run_folder(self.out)
        if self.resumed_from is None:
            write_json(self.out / "config.json", self.cfg.to_dict())
        self.logs = {name: CsvLog(self.out / f"{name}.csv", h) for name, h in LOGS.items()}
        self.tb = TensorBoard(self.out / "tb", purge_step=self.resumed_from)

    def _close_logs(self) -> None:
        for log in self.logs.values():
            log.close()
        self.tb.close()
        self.lock.close()
        self.lock = None

    def wall_time(self) -> float:
        return self.wall_offset + time.perf_counter() - self.started

    def write_status(self, status: str) -> None:
        wall = self.wall_time()
        best = self.best_eval
        write_json(
            self.out / "run.json",
            {
                "status": status,
                "algo": self.cfg.algo,
                "env_id": self.cfg.env_id,
                "seed": self.cfg.seed,
                "total_steps": self.cfg.total_steps,
                "steps_done": self.step,
                "episodes_done": self.episode,
                "updates_done": self.agent.updates,
                "wall_time": wall,
                "steps_per_s": self.step / wall if wall > 0 else None,
                "updates_per_s": self.agent.updates / wall if wall > 0 else None,
                "device": str(self.device),
                "device_name": _device_name(self.device),
                "threads": torch.get_num_threads(),
                "allocator": allocator.current(),
                "precision": self.agent.precision,
                "compiled": self.agent.compiled,
                "compile_seconds": round(self.agent.compile_seconds, 3),
                "torch_version": torch.__version__,
                "td3lab_version": td3lab.__version__,
                "best_eval_return": best[0] if best else None,
                "best_eval_step": best[1] if best else None,
                "resumed_from_step": self.resumed_from,
            },
        )

    def _postfix(self) -> str:
        parts = []
        if self.last_return is not None:
            parts.append(f"ep {self.episode} ret {self.last_return:.1f}")
        if self.last_eval is not None:
            parts.append(f"eval {self.last_eval:.1f}")
        return ", ".join(parts)

    # ---------------------------------------------------------------- checkpoints
    def save_checkpoint(self) -> Path:
        """Everything needed to continue as if never stopped, in one atomic file."""
        agent, buf = self.agent, self.buffer
        tensors = ckpt.network_tensors(agent, tuple(agent.networks()))
        actor_opt, actor_groups = ckpt.optimizer_tensors("actor", agent.actor_optimizer)
        critic_opt, critic_groups = ckpt.optimizer_tensors("critic", agent.critic_optimizer)
        tensors |= actor_opt | critic_opt
        n = buf.size
        tensors |= {
            "buffer.obs": buf.obs[:n],
            "buffer.actions": buf.actions[:n],
            "buffer.rewards": buf.rewards[:n],
            "buffer.next_obs": buf.next_obs[:n],
            "buffer.terminated": buf.terminated[:n],
            "rng.torch": torch.get_rng_state(),
            "rng.agent": agent.generator.get_state(),
            "rng.buffer": buf.generator.get_state(),
            "stats.sums": agent.stats.sums,
            "episode.actions": torch.as_tensor(
                np.array(self.ep_actions, dtype=np.float64).reshape(-1, agent.act_dim)
            ),
            "episode.obs": torch.as_tensor(np.asarray(self.obs)),
        }
        state = {
            "step": self.step,
            "episode": self.episode,
            "evaluations": self.evaluations,
            "updates": agent.updates,
            "actor_updates": agent.actor_updates,
            "stats_counts": [agent.stats.n_critic, agent.stats.n_actor],
            "best_eval": self.best_eval,
            "last_return": self.last_return,
            "last_eval": self.last_eval,
            "wall_time": self.wall_time(),
            "ep_return": self.ep_return,
            "buffer_pos": buf.pos,
            "numpy_rng": self.rng.bit_generator.state,
            "python_rng": random.getstate(),
            "optimizer_groups": {"actor": actor_groups, "critic": critic_groups},
            "csv_rows": {name: log.rows for name, log in self.logs.items()},
        }
        folder = self.out / ckpt.CHECKPOINT_DIR
        folder.mkdir(exist_ok=True)
        path = folder / ckpt.checkpoint_name(self.step)
        ckpt.write(
            path, tensors, {"format": ckpt.FORMAT, "config": self.cfg.to_dict(), "state": state}
        )
        for old in ckpt.list_checkpoints(self.out)[: -self.cfg.keep_checkpoints]:
            old.unlink(missing_ok=True)
        return path

    def load_checkpoint(self, path: Path) -> None:
        loaded = ckpt.read(path, formats=(ckpt.FORMAT,))
        if loaded.json("config") != self.cfg.to_dict():
            raise UsageError(
                f"{path} was written by a different config than {self.out}/config.json"
            )
        state = loaded.json("state")
        t = loaded.tensors
        agent, buf = self.agent, self.buffer
        try:
            ckpt.load_networks(agent, loaded, tuple(agent.networks()))
            ckpt.load_optimizer(
                agent.actor_optimizer, "actor", loaded, state["optimizer_groups"]["actor"]
            )
            ckpt.load_optimizer(
                agent.critic_optimizer, "critic", loaded, state["optimizer_groups"]["critic"]
            )
            n = t["buffer.obs"].shape[0]
            if n > buf.capacity:
                raise UsageError(f"{path}: replay buffer larger than buffer_size")
            for name in ("obs", "actions", "rewards", "next_obs", "terminated"):
                target = getattr(buf, name)
                if (
                    t[f"buffer.{name}"].shape[1:] != target.shape[1:]
                    or t[f"buffer.{name}"].shape[0] != n
                ):
                    raise UsageError(f"{path}: replay buffer '{name}' has the wrong shape")
                target[:n] = t[f"buffer.{name}"].to(target.device)
            buf.size, buf.pos = n, int(state["buffer_pos"])
            torch.set_rng_state(t["rng.torch"])
            agent.generator.set_state(t["rng.agent"])
            buf.generator.set_state(t["rng.buffer"])
            agent.stats.sums.copy_(t["stats.sums"])
            agent.stats.n_critic, agent.stats.n_actor = state["stats_counts"]
            agent.updates, agent.actor_updates = state["updates"], state["actor_updates"]
            self.step, self.episode = state["step"], state["episode"]
            self.evaluations = state["evaluations"]
            self.best_eval = tuple(state["best_eval"]) if state["best_eval"] else None
            self.last_return, self.last_eval = state["last_return"], state["last_eval"]
            self.wall_offset = float(state["wall_time"])
            self.rng.bit_generator.state = state["numpy_rng"]
            version, internal, gauss = state["python_rng"]
            random.setstate((version, tuple(internal), gauss))
            self.ep_return = float(state["ep_return"])
            self.ep_actions = list(t["episode.actions"].numpy())
            self.resumed_obs = t["episode.obs"].numpy()
            self.csv_rows = state["csv_rows"]
        except UsageError:
            raise
        except (KeyError, TypeError, ValueError, RuntimeError) as e:
            raise UsageError(f"{path} is an incomplete or damaged checkpoint ({e!r})") from None
        self.resumed_from = self.step

    @classmethod
    def resume(cls, run: Path, progress: bool = True) -> Trainer:
        """A Trainer that carries on a run folder from its latest checkpoint."""
        run = Path(run)
        config_path = run / "config.json"
        if not config_path.is_file():
            raise UsageError(f"{run} is not a td3lab run folder (no config.json)")
        try:
            values = json.loads(config_path.read_text())
        except json.JSONDecodeError:
            raise UsageError(f"{config_path} is not valid JSON") from None
        cfg = from_dict(values)
        trainer = cls(cfg, run, progress=progress)
        trainer.lock = lock_run_folder(run)  # before touching any file of the run
        ckpt.remove_stale_temporaries(run)
        found = ckpt.list_checkpoints(run)
        if found:
            trainer.load_checkpoint(found[-1])
            rows = trainer.csv_rows
        else:  # killed before its first checkpoint: start over in the same folder
            trainer.resumed_from = 0
            rows = dict.fromkeys(LOGS, 0)
        for name, header in LOGS.items():
            truncate_rows(run / f"{name}.csv", header, rows[name])
        return trainer


def lock_run_folder(folder: Path) -> IO[str]:
    """An exclusive lock on a run folder, held while it trains: a second trainer would
    interleave rows and checkpoints."""
    handle = open(Path(folder) / ".lock", "a")  # noqa: SIM115 - held for the whole run
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.close()
        raise UsageError(f"{folder} is being trained by another process") from None
    return handle


def _device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return platform.processor() or platform.machine()

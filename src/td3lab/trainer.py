"""The training loop: collect a step, store it, update, log, evaluate, checkpoint.

The loop in `Trainer.run` reads top to bottom. Everything it carries between steps lives
on the Trainer, so that a checkpoint can hold it and `resume` can put it back.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import math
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
    env_id_from_file,
    episode_env,
    episode_seed,
    make_env,
)
from td3lab.errors import RunFailed, UsageError
from td3lab.evaluation import evaluate
from td3lab.logging import (
    EPISODES_HEADER,
    EVALS_HEADER,
    TRAIN_HEADER,
    CsvLog,
    TensorBoard,
    complete_rows,
    truncate_rows,
)
from td3lab.memory import check_fits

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
        check_fits(cfg, obs_dim, act_dim, self.device)  # before the buffer is allocated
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
        self.logs: dict[str, CsvLog] = {}
        self.tb: TensorBoard | None = None
        self.started = time.perf_counter()
        self.csv_rows = dict.fromkeys(LOGS, 0)  # rows the checkpoint resumed from had seen
        self.last_checkpoint: int | None = None  # step of the latest checkpoint on disk
        self.notes: list[str] = []  # one line each, for the user: what resume fell back from

    # ---------------------------------------------------------------- the loop
    def run(self) -> None:
        cfg, buffer = self.cfg, self.buffer
        self.started = time.perf_counter()
        bar = tqdm(
            total=cfg.total_steps,
            initial=self.step,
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
            self.tb.close()  # the last flush of TensorBoard: its errors count before "finished"
            self.write_status("finished")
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
        return self.wall_offset + time.perf_counter() - self.started

    def write_status(self, status: str, reason: str | None = None) -> None:
        wall = self.wall_time()
        best = self.best_eval
        write_json(
            self.out / "run.json",
            {
                "status": status,
                "reason": reason,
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
        tensors |= {f"buffer.{name}": getattr(buf, name)[:n] for name in BUFFER_FIELDS}
        tensors |= {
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
        self.last_checkpoint = self.step
        self._prune()
        return path

    def _prune(self) -> None:
        for old in ckpt.list_checkpoints(self.out)[: -self.cfg.keep_checkpoints]:
            old.unlink(missing_ok=True)

    def complete(self) -> None:
        """Finish a run whose final checkpoint exists: a kill between that checkpoint and
        run.json leaves it "running" with a surplus checkpoint until this is done."""
        self.started = time.perf_counter()
        self._prune()
        try:
            status = json.loads((self.out / "run.json").read_text())
        except (OSError, ValueError, RecursionError):
            status = {}
        # A run.json that says finished holds the real run's figures (rates, compile time).
        if not (
            isinstance(status, dict)
            and status.get("status") == "finished"
            and status.get("steps_done") == self.step
        ):
            self.write_status("finished")
        self._close_logs()

    def load_checkpoint(self, path: Path) -> None:
        """Put the run back as the checkpoint saw it, after checking every value in it
        against this run's config and against each other (`check_state`): a damaged or
        rewritten file is refused before any file of the run is touched."""
        loaded = ckpt.read(path, formats=(ckpt.FORMAT,))
        if loaded.json("config") != self.cfg.to_dict():
            raise UsageError(
                f"{path} was written by a different config than {self.out}/config.json"
            )
        state = loaded.json("state")
        t = loaded.tensors
        agent, buf = self.agent, self.buffer
        try:
            check_state(self, state, t, path)
            ckpt.load_networks(agent, loaded, tuple(agent.networks()))
            ckpt.load_optimizer(agent.actor_optimizer, "actor", loaded)
            ckpt.load_optimizer(agent.critic_optimizer, "critic", loaded)
            n = t["buffer.obs"].shape[0]
            for name in BUFFER_FIELDS:
                target = getattr(buf, name)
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
        except (KeyError, TypeError, ValueError, RuntimeError, OverflowError, RecursionError) as e:
            raise UsageError(f"{path} is an incomplete or damaged checkpoint ({e!r})") from None
        self.resumed_from = self.last_checkpoint = self.step

    @classmethod
    def resume(cls, run: Path, progress: bool = True, env_id: str | None = None) -> Trainer:
        """A Trainer that carries on a run folder from its latest intact checkpoint.

        A checkpoint whose content hash fails (bit rot, a copy cut short) is set aside as
        `NAME.damaged` and the one before it is used, with a line in `notes`; any other
        fault of a checkpoint or of the folder is refused before a file is changed.
        `env_id` is the id the user gave on the command line (see `env_id_from_file`)."""
        run = Path(run)
        if not run.exists():
            raise UsageError(f"{run} does not exist")
        if not run.is_dir():
            raise UsageError(f"{run} is not a run folder (it is a file)")
        config_path = run / "config.json"
        if not config_path.is_file():
            raise UsageError(f"{run} is not a td3lab run folder (no config.json)")
        try:
            values = json.loads(config_path.read_text())
        except (ValueError, RecursionError):  # JSONDecodeError and UnicodeDecodeError too
            raise UsageError(f"{config_path} is not valid JSON") from None
        if not isinstance(values, dict):
            raise UsageError(f"{config_path} holds no config")
        cfg = from_dict(values)
        env_id_from_file(cfg.env_id, config_path, env_id)
        trainer = cls(cfg, run, progress=progress)
        trainer.lock = lock_run_folder(run)  # before touching any file of the run
        found = ckpt.list_checkpoints(run)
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
            trainer.resumed_from = 0  # killed before its first checkpoint: start over
        rows = trainer.csv_rows
        for name in LOGS:
            on_disk = complete_rows(run / f"{name}.csv")
            if on_disk < rows[name]:
                raise UsageError(
                    f"{run / name}.csv has {on_disk} rows, its checkpoint saw {rows[name]}"
                )
        # Everything is checked: from here on the folder is changed.
        ckpt.remove_stale_temporaries(run)
        for path, why in damaged:
            path.rename(path.with_name(path.name + ".damaged"))
            trainer.notes.append(
                f"{why}; set aside as {path.name}.damaged, resuming from step {trainer.step}"
            )
        for name, header in LOGS.items():
            truncate_rows(run / f"{name}.csv", header, rows[name])
        return trainer


BUFFER_FIELDS = ("obs", "actions", "rewards", "next_obs", "terminated")


def expected_counts(cfg: Config, step: int) -> dict[str, int]:
    """What a run's counters are after `step` steps: the loop's schedule, counted."""
    first = max(cfg.learning_starts, 1)  # the first step whose update may run
    rounds = step // cfg.train_freq - (first - 1) // cfg.train_freq if step >= first else 0
    updates = rounds * cfg.train_freq
    actor_updates = updates // cfg.policy_delay
    logged = updates // cfg.log_every * cfg.log_every  # updates at the last train row
    evaluations = 0
    if cfg.eval_episodes > 0:
        evaluations = step // cfg.eval_every
        evaluations += step == cfg.total_steps and step % cfg.eval_every != 0
    return {
        "updates": updates,
        "actor_updates": actor_updates,
        "stats_critic": updates - logged,
        "stats_actor": actor_updates - logged // cfg.policy_delay,
        "train_rows": updates // cfg.log_every,
        "evaluations": evaluations,
        "buffer_size": min(step, cfg.buffer_size),
        "buffer_pos": step % cfg.buffer_size,
    }


def _is_int(v: Any, lo: int = 0, hi: int = 2**63 - 1) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and lo <= v <= hi


def _is_float(v: Any) -> bool:
    try:
        return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
    except OverflowError:  # an int too large for a float
        return False


def check_state(trainer: Trainer, state: Any, t: dict[str, torch.Tensor], path: Path) -> None:
    """A checkpoint's state and tensors against the trainer's config and shapes, and its
    counters against each other: one UsageError naming the first value that is wrong."""
    cfg, agent, buf = trainer.cfg, trainer.agent, trainer.buffer

    def need(ok: bool, what: str) -> None:
        if not ok:
            raise UsageError(f"{path}: {what}")

    need(isinstance(state, dict), "no checkpoint state")
    keys = {
        "step", "episode", "evaluations", "updates", "actor_updates", "stats_counts",
        "best_eval", "last_return", "last_eval", "wall_time", "ep_return", "buffer_pos",
        "numpy_rng", "python_rng", "optimizer_groups", "csv_rows",
    }  # fmt: skip
    need(set(state) == keys, f"checkpoint state has the keys {sorted(set(state) ^ keys)} wrong")
    step = state["step"]
    need(_is_int(step, 0, cfg.total_steps), f"step {step!r} is not in [0, {cfg.total_steps}]")
    need(_is_int(state["episode"], 0, step), f"episode {state['episode']!r} is impossible")
    counts = expected_counts(cfg, step)
    # Integers, not only equal values: 2.0 == 2 and True == 1 in Python.
    for key in ("updates", "actor_updates", "evaluations", "buffer_pos"):
        need(
            _is_int(state[key]) and state[key] == counts[key],
            f"{key} {state[key]!r} should be {counts[key]} at step {step}",
        )
    stats_counts = state["stats_counts"]
    need(
        isinstance(stats_counts, list)
        and all(_is_int(x) for x in stats_counts)
        and stats_counts == [counts["stats_critic"], counts["stats_actor"]],
        f"stats_counts {stats_counts!r} do not match step {step}",
    )
    rows = state["csv_rows"]
    need(
        isinstance(rows, dict)
        and all(_is_int(x) for x in rows.values())
        and rows
        == {
            "episodes": state["episode"],
            "evals": counts["evaluations"],
            "train": counts["train_rows"],
        },
        f"csv_rows {rows!r} do not match the run's counters",
    )
    evaluated = counts["evaluations"] > 0
    best = state["best_eval"]
    need(
        best is None
        if not evaluated
        else isinstance(best, list)
        and len(best) == 2
        and _is_float(best[0])
        and _is_int(best[1], 1, step),
        f"best_eval {best!r} is impossible",
    )
    need(
        state["last_eval"] is None if not evaluated else _is_float(state["last_eval"]),
        f"last_eval {state['last_eval']!r} is impossible",
    )
    need(
        state["last_return"] is None if state["episode"] == 0 else _is_float(state["last_return"]),
        f"last_return {state['last_return']!r} is impossible",
    )
    for key in ("wall_time", "ep_return"):
        need(_is_float(state[key]), f"{key} {state[key]!r} is not a finite number")
    need(state["wall_time"] >= 0, "wall_time is negative")
    np_rng = state["numpy_rng"]
    need(
        isinstance(np_rng, dict)
        and np_rng.get("bit_generator") == type(trainer.rng.bit_generator).__name__
        and set(np_rng) == set(trainer.rng.bit_generator.state),
        "numpy_rng is not a state of this generator",
    )
    py_rng = state["python_rng"]
    need(
        isinstance(py_rng, list)
        and len(py_rng) == 3
        and py_rng[0] == 3
        and isinstance(py_rng[1], list)
        and len(py_rng[1]) == 625
        and all(_is_int(x, 0, 2**32 - 1) for x in py_rng[1])
        and (py_rng[2] is None or _is_float(py_rng[2])),
        "python_rng is not a state of Python's generator",
    )
    groups = state["optimizer_groups"]
    need(isinstance(groups, dict) and set(groups) == {"actor", "critic"}, "optimizer_groups wrong")
    for name, opt in (("actor", agent.actor_optimizer), ("critic", agent.critic_optimizer)):
        fresh = json.loads(json.dumps(opt.state_dict()["param_groups"]))
        saved = groups[name]
        need(
            isinstance(saved, list)
            and len(saved) == len(fresh)
            and all(isinstance(g, dict) for g in saved),
            f"optimizer '{name}' groups are not Adam's",
        )
        plain = not any(
            g.get("amsgrad") or g.get("maximize") or g.get("weight_decay") for g in saved
        )
        need(plain, f"optimizer '{name}' is not plain Adam")
        # The settings that change the arithmetic; keys a torch version adds or drops aside.
        for g, f in zip(saved, fresh, strict=True):
            for key in ("lr", "betas", "eps"):
                need(g.get(key) == f[key], f"optimizer '{name}' {key} does not match this config")

    # Tensors: exactly the expected names, shapes and dtypes; finite where they must be.
    # (The networks' shapes and dtypes are load_module's to check, as they load.)
    n = counts["buffer_size"]
    obs_dim, act_dim = buf.obs.shape[1], agent.act_dim
    shapes = {
        f"buffer.{name}": ((n, *getattr(buf, name).shape[1:]), getattr(buf, name).dtype)
        for name in BUFFER_FIELDS
    } | {
        "rng.torch": (tuple(torch.get_rng_state().shape), torch.uint8),
        "rng.agent": (tuple(agent.generator.get_state().shape), torch.uint8),
        "rng.buffer": (tuple(buf.generator.get_state().shape), torch.uint8),
        "stats.sums": (tuple(agent.stats.sums.shape), agent.stats.sums.dtype),
        "episode.obs": ((obs_dim,), None),
    }
    for key, (shape, dtype) in shapes.items():
        need(key in t, f"tensor {key} is missing")
        need(
            tuple(t[key].shape) == shape,
            f"tensor {key} has shape {tuple(t[key].shape)}, not {shape}",
        )
        need(dtype is None or t[key].dtype == dtype, f"tensor {key} has dtype {t[key].dtype}")
    need("episode.actions" in t, "tensor episode.actions is missing")
    k = t["episode.actions"].shape[0]
    need(
        tuple(t["episode.actions"].shape) == (k, act_dim)
        and k <= step
        and t["episode.actions"].dtype == torch.float64,
        f"tensor episode.actions has shape {tuple(t['episode.actions'].shape)}",
    )
    optimizer_keys = set()
    for name, opt, stepped in (
        ("actor", agent.actor_optimizer, counts["actor_updates"] > 0),
        ("critic", agent.critic_optimizer, counts["updates"] > 0),
    ):
        params = [p for g in opt.param_groups for p in g["params"]]
        if stepped:
            for i, param in enumerate(params):
                for f, shape in (
                    ("step", ()),
                    ("exp_avg", param.shape),
                    ("exp_avg_sq", param.shape),
                ):
                    key = f"opt.{name}.{i}.{f}"
                    optimizer_keys.add(key)
                    value = t.get(key)
                    need(
                        value is not None
                        and tuple(value.shape) == tuple(shape)
                        and value.dtype == torch.float32,
                        f"optimizer tensor {key} is missing or has the wrong shape or dtype",
                    )
    network_keys = set(ckpt.network_tensors(agent, tuple(agent.networks())))
    expected = set(shapes) | {"episode.actions"} | optimizer_keys | network_keys
    need(set(t) == expected, f"tensors {sorted(set(t) ^ expected)[:3]} are unexpected or missing")
    ckpt.check_finite(t, path)
    for key in ("buffer.actions", "episode.actions"):
        need(bool((t[key].abs() <= 1).all()), f"{key} holds actions outside [-1, 1]")
    terminated = t["buffer.terminated"]
    need(bool(((terminated == 0) | (terminated == 1)).all()), "buffer.terminated is not 0 or 1")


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

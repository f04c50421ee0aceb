"""Environment creation, checks, action rescaling and per-episode seeds."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np

from td3lab.errors import UsageError

# Distinct streams of one seed: training, evaluation during training, recording, `td3lab eval`.
TRAIN_STREAM, EVAL_STREAM, RECORD_STREAM, CLI_EVAL_STREAM = 0, 1, 2, 3


def make_env(env_id: str, render_mode: str | None = None) -> gym.Env:
    """Make a Gymnasium env with a Box action space and a flat Box observation space."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env = gym.make(env_id, render_mode=render_mode)
    except gym.error.Error as e:
        raise UsageError(f"unknown environment '{env_id}': {e}") from None
    except (ImportError, ModuleNotFoundError) as e:
        raise UsageError(f"environment '{env_id}' needs a missing package: {e}") from None
    except ValueError:  # Gymnasium splits `module:name` once and no more
        raise UsageError(f"'{env_id}' is not a Gymnasium environment id") from None
    if not isinstance(env.action_space, gym.spaces.Box):
        env.close()
        raise UsageError(
            f"environment '{env_id}' has a {type(env.action_space).__name__} action space; "
            "td3lab needs a continuous (Box) action space"
        )
    obs_space = env.observation_space
    if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
        env.close()
        raise UsageError(f"environment '{env_id}' needs a flat Box observation space")
    low, high = env.action_space.low, env.action_space.high
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        env.close()
        raise UsageError(f"environment '{env_id}' has an unbounded action space")
    return env


class ActionScaler:
    """Maps the actor's [-1, 1] to the environment's [low, high]."""

    def __init__(self, space: gym.spaces.Box) -> None:
        self.low = space.low.astype(np.float64)
        self.high = space.high.astype(np.float64)

    def __call__(self, action: np.ndarray) -> np.ndarray:
        scaled = self.low + (np.asarray(action, dtype=np.float64) + 1.0) * 0.5 * (
            self.high - self.low
        )
        return np.clip(scaled, self.low, self.high).astype(np.float32)


def episode_seed(seed: int, stream: int, index: int) -> int:
    """The reset seed of episode `index` of a stream: every episode is seeded on its own,
    so a run can restart at any episode boundary without the environment's hidden state."""
    return int(np.random.SeedSequence([seed, stream, index]).generate_state(1)[0])


def episode_env(
    env_id: str, seed: int, render_mode: str | None = None
) -> tuple[gym.Env, np.ndarray]:
    """A new environment, reset with the episode's seed: every episode runs in its own.

    A reused Box2D environment is not a function of its reset seed: its world keeps the
    broad-phase and contact bookkeeping of earlier episodes, so the same seed and actions
    give different trajectories after different histories (measured on BipedalWalker-v3).
    A fresh instance per episode makes an episode depend on its seed and actions alone,
    which is what lets a resumed run replay the episode in progress exactly. It costs a few
    milliseconds per episode.
    """
    env = make_env(env_id, render_mode=render_mode)
    obs, _ = env.reset(seed=seed)
    return env, obs


def env_id_from_file(env_id: str, source: object, given: str | None = None) -> str:
    """An environment id read from a file (a checkpoint, a policy, config.json), checked
    so that the file cannot choose code: Gymnasium imports the module named before a
    colon (`module:Env-v0`), so such an id is accepted only when the user passes the same
    id themselves (`given`, from the command line). Any other id names an environment
    that is already registered, whose code is whatever registered it."""
    if given is not None and given != env_id:
        raise UsageError(f"{source} was trained on '{env_id}', not on '{given}'")
    if ":" in env_id and given is None:
        raise UsageError(
            f"{source} names the environment '{env_id}', which imports the module "
            f"'{env_id.split(':')[0]}'; pass --env {env_id} yourself if you trust it"
        )
    return env_id


def reward_threshold(env_id: str) -> float | None:
    """The environment's own 'solved' threshold, when it registers one, looked up in the
    registry without importing anything (a `module:` part is not loaded: the id is looked
    up as that module, once imported, would have registered it)."""
    spec = gym.registry.get(env_id.rpartition(":")[2])
    return spec.reward_threshold if spec is not None else None

import gymnasium as gym
import numpy as np
import pytest

from td3lab.config import resolve
from td3lab.errors import UsageError
from td3lab.train.envs import ActionScaler, episode_seed, make_env
from td3lab.train.loop import Trainer

ENVS = [
    "BipedalWalker-v3",
    "BipedalWalkerHardcore-v3",
    "Pendulum-v1",
    "LunarLanderContinuous-v3",
    "MountainCarContinuous-v0",
]


@pytest.mark.parametrize("env_id", ENVS)
def test_trains_on_every_box_environment(tmp_path, env_id):
    cfg = resolve(
        algo="td3",
        env_id=env_id,
        total_steps=120,
        sets=[
            "network.hidden=[16]",
            "learning_starts=60",
            "batch_size=16",
            "buffer_size=1000",
            "eval_episodes=0",
            "log_every=20",
        ],
    )
    t = Trainer(cfg, tmp_path, progress=False)
    t.run()
    assert t.step == 120 and t.agent.updates == 61
    space = t.env.action_space
    # stored actions are in the actor's [-1, 1]; what reached the env was inside its bounds
    acts = t.buffer.actions[:120].numpy()
    assert acts.min() >= -1 and acts.max() <= 1
    assert np.all(space.low <= t.scale(acts[0])) and np.all(t.scale(acts[0]) <= space.high)


def test_action_scaler_maps_bounds():
    space = gym.spaces.Box(
        low=np.array([-2.0, 0.0], np.float32), high=np.array([2.0, 10.0], np.float32)
    )
    scale = ActionScaler(space)
    np.testing.assert_allclose(scale(np.array([-1.0, -1.0])), [-2.0, 0.0])
    np.testing.assert_allclose(scale(np.array([1.0, 1.0])), [2.0, 10.0])
    np.testing.assert_allclose(scale(np.array([0.0, 0.0])), [0.0, 5.0])


def test_discrete_and_unknown_envs_are_refused():
    with pytest.raises(UsageError, match="Discrete"):
        make_env("CartPole-v1")
    with pytest.raises(UsageError, match="unknown environment"):
        make_env("NotAnEnv-v9")


def test_episode_seeds_differ_by_stream_and_index():
    seeds = {episode_seed(0, s, i) for s in range(2) for i in range(100)}
    assert len(seeds) == 200
    assert episode_seed(7, 0, 3) == episode_seed(7, 0, 3)


def test_solved_rule_is_mean_over_100_consecutive_episodes():
    from td3lab.train.evaluation import is_solved

    assert is_solved(np.full(99, 400.0), 300) is None  # too few to judge
    assert is_solved(np.full(100, 300.0), 300) is True
    assert is_solved(np.full(100, 299.0), 300) is False
    assert is_solved(np.full(100, 500.0), None) is None
    # 100 good episodes in a row among bad ones count; the same number scattered does not
    run = np.r_[np.zeros(50), np.full(100, 310.0), np.zeros(50)]
    assert is_solved(run, 300) is True
    scattered = np.tile([310.0, 0.0], 100)
    assert is_solved(scattered, 300) is False

"""The td7 preset: the reference's values, and learning Pendulum-v1 with small networks."""

import pytest
from conftest import evals

from td3lab.config import resolve
from td3lab.train.loop import Trainer

# Small networks, batches of 128 and a short random phase; everything else is the preset's.
# The smallest that learns on seeds 0-3 (docs/development.md, "The test suite's time").
TD7_PENDULUM_SMALL = [
    "network.hidden=[64,64,64]",
    "sale_dim=64",
    "sale_hidden=[64,64]",
    "batch_size=128",
    "learning_starts=1000",
    "buffer_size=20000",
    "eval_every=2000",
    "eval_episodes=5",
    "compile=false",
]


def test_the_td7_preset_is_every_part_with_the_reference_values():
    cfg = resolve(algo="td7")
    assert (cfg.sale, cfg.lap, cfg.target_value_clip, cfg.policy_checkpoints) == (True,) * 4
    assert (cfg.actor_q, cfg.target_update_every, cfg.tau) == ("mean", 250, 1.0)
    assert (cfg.actor_lr, cfg.critic_lr, cfg.encoder_lr) == (3e-4, 3e-4, 3e-4)
    assert (cfg.lap_alpha, cfg.lap_min_priority, cfg.exploration_noise) == (0.4, 1.0, 0.1)
    assert (cfg.checkpoint_episodes, cfg.checkpoint_episodes_late) == (1, 20)
    assert (cfg.checkpoint_switch_updates, cfg.checkpoint_reset_weight) == (750_000, 0.9)
    assert (cfg.sale_dim, cfg.sale_hidden, cfg.sale_activation) == (256, [256, 256], "elu")
    net = cfg.network
    assert (net.hidden, net.activation, net.critic_activation) == ([256] * 3, "relu", "elu")
    assert cfg.learning_starts == 25_000


@pytest.mark.slow
def test_td7_learns_pendulum_within_8000_steps(tmp_path):
    """Sooner than td3's 15,000 (test_learning.py): the kept policy swings up by about 6,000."""
    cfg = resolve(algo="td7", env_id="Pendulum-v1", total_steps=8_000, sets=TD7_PENDULUM_SMALL)
    Trainer(cfg, tmp_path, progress=False).run()
    returns = evals(tmp_path)
    assert len(returns) == 4
    # A random policy scores about -1200 to -1500 here.
    assert returns[-1] > -400, returns

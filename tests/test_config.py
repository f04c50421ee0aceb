import dataclasses

import pytest

from td3lab.config import PRESETS, Config, from_dict, parse_set, resolve
from td3lab.errors import UsageError
from td3lab.train.exploration import exploration_sigma

SHARED = dict(
    actor_lr=1e-3,
    critic_lr=1e-3,
    batch_size=256,
    buffer_size=1_000_000,
    gamma=0.99,
    tau=0.005,
    exploration_noise=0.2,
    noise_schedule="constant",
    learning_starts=10_000,
    total_steps=1_000_000,
    env_id="BipedalWalker-v3",
    eval_every=5_000,
    eval_episodes=10,
)
# SPEC.md's preset table: critics, delay, target noise σ, clip, hidden, activation, batch norm.
TABLE = {
    "ddpg": (1, 1, 0.0, 0.0, [400, 300], "relu", False),
    "td3-1c": (1, 2, 0.2, 0.5, [400, 300], "relu", False),
    "td3": (2, 2, 0.2, 0.5, [400, 300], "relu", False),
    "td3-3c": (3, 2, 0.2, 0.5, [400, 300], "relu", False),
    "td3-new-layers": (2, 2, 0.2, 0.5, [512, 512], "leaky_relu", True),
}


@pytest.mark.parametrize("name", list(TABLE))
def test_preset_matches_spec(name):
    cfg = resolve(algo=name)
    n, delay, sigma, clip, hidden, act, bn = TABLE[name]
    assert cfg.algo == name
    assert (cfg.n_critics, cfg.policy_delay) == (n, delay)
    assert (cfg.target_policy_noise, cfg.target_noise_clip) == (sigma, clip)
    assert cfg.network.hidden == hidden
    assert cfg.network.activation == act
    assert cfg.network.batch_norm is bn
    if act == "leaky_relu":
        assert cfg.network.leaky_relu_slope == 0.01
    for key, value in SHARED.items():
        assert getattr(cfg, key) == value, key


def test_presets_are_all_listed():
    assert set(PRESETS) == set(TABLE) | {"td7"}


def _flat(cfg: Config) -> dict:
    d = cfg.to_dict()
    d.update({f"network.{k}": v for k, v in d.pop("network").items()})
    return d


def test_ddpg_and_td3_1c_differ_only_where_the_paper_says():
    a, b = _flat(resolve(algo="ddpg")), _flat(resolve(algo="td3-1c"))
    differ = {k for k in a if a[k] != b[k]}
    assert differ == {"algo", "policy_delay", "target_policy_noise", "target_noise_clip"}


def test_set_overrides_nested_and_typed():
    cfg = resolve(algo="td3", sets=["batch_size=128", "network.hidden=[256,256]", "tau=1"])
    assert cfg.batch_size == 128
    assert cfg.network.hidden == [256, 256]
    assert cfg.tau == 1.0 and isinstance(cfg.tau, float)
    # the rest of the preset is kept
    assert cfg.n_critics == 2 and cfg.network.activation == "relu"


def test_config_file_then_set(tmp_path):
    f = tmp_path / "my.toml"
    f.write_text('algo = "td3-3c"\nbatch_size = 64\n[network]\nhidden = [16]\n')
    cfg = resolve(config_file=f, sets=["batch_size=32"])
    assert cfg.n_critics == 3 and cfg.network.hidden == [16] and cfg.batch_size == 32


def test_parse_set_string_and_nested():
    assert parse_set("env_id=Pendulum-v1") == {"env_id": "Pendulum-v1"}
    assert parse_set("network.batch_norm=true") == {"network": {"batch_norm": True}}


@pytest.mark.parametrize(
    "sets",
    [
        ["n_critics=0"],
        ["n_critics=2", "target_critics=3"],
        ["actor_lr=-1"],
        ["critic_lr=0"],
        ["tau=0"],
        ["tau=1.5"],
        ["batch_size=512", "buffer_size=100"],
        ["gamma=1.1"],
        ["network.hidden=[]"],
        ["network.activation=tanh"],
        ["noise_schedule=cosine"],
        ["nope=1"],
        ["network.nope=1"],
        ["batch_size=1.5"],
        ["network.batch_norm=1"],
        ["network.leaky_relu_slope=1e308"],
        ["network.leaky_relu_slope=-0.1"],
        ["network.hidden=" + "[" * 5000 + "]" * 5000],
    ],
)
def test_impossible_values_are_refused(sets):
    with pytest.raises(UsageError):
        resolve(algo="td3", sets=sets)


def test_a_config_file_nested_too_deep_is_one_line(tmp_path):
    path = tmp_path / "deep.toml"
    path.write_text("x = " + "[" * 50_000 + "]" * 50_000 + "\n")
    with pytest.raises(UsageError, match="nests its values too deep"):
        resolve(algo="td3", config_file=path)


def test_unknown_preset():
    with pytest.raises(UsageError, match="unknown preset"):
        resolve(algo="td4")


def test_noise_schedules():
    base = dict(
        learning_starts=100,
        exploration_noise=0.4,
        exploration_noise_final=0.1,
        noise_decay_steps=1000,
    )
    const = dataclasses.replace(Config(), **base)
    lin = dataclasses.replace(const, noise_schedule="linear")
    exp = dataclasses.replace(const, noise_schedule="exponential")
    assert exploration_sigma(const, 50) == 0.0  # random phase
    assert exploration_sigma(const, 600) == 0.4
    assert exploration_sigma(lin, 600) == pytest.approx(0.25)
    assert exploration_sigma(lin, 5000) == pytest.approx(0.1)
    assert exploration_sigma(exp, 600) == pytest.approx(0.2)
    assert exploration_sigma(exp, 1100) == pytest.approx(0.1)


def test_target_critics_defaults_to_every_critic():
    """Not given, M is N: the presets, a changed n_critics, and a config.json written before
    the field existed all take the min over every critic."""
    assert resolve(algo="td3-3c").target_critics == 3
    assert resolve(algo="td3", sets=["n_critics=5"]).target_critics == 5
    assert resolve(algo="td3-3c", sets=["target_critics=2"]).target_critics == 2
    old = resolve(algo="td3-3c").to_dict()
    del old["target_critics"]
    assert from_dict(old).to_dict() == resolve(algo="td3-3c").to_dict()


def test_td7_parts_are_off_in_every_preset():
    """TD7's fields exist with defaults that leave the paper's presets as they were."""
    for name in TABLE:
        cfg = resolve(name, None, [])
        assert not (cfg.sale or cfg.lap or cfg.target_value_clip or cfg.policy_checkpoints)
        assert (cfg.target_update_every, cfg.actor_q, cfg.network.critic_activation) == (
            0,
            "first",
            "",
        )


@pytest.mark.parametrize(
    "item",
    [
        "lap_alpha=-1",
        "lap_min_priority=0",
        "encoder_lr=0",
        "sale_dim=0",
        "sale_hidden=[]",
        "sale_activation=tanh",
        "network.critic_activation=tanh",
        "actor_q=max",
        "checkpoint_episodes=0",
        "checkpoint_reset_weight=1.5",
    ],
)
def test_impossible_td7_values_are_refused(item):
    with pytest.raises(UsageError):
        resolve("td3", None, [item])

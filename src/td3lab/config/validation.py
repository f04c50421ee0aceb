"""What a valid config is: the values a run cannot take, refused with one sentence each
(`validate`), and the valid ones that will not give what a user most likely wants
(`warnings_for`)."""

from __future__ import annotations

import dataclasses
import math
import re
import typing
from typing import Any

from td3lab.checks import INT64_MAX
from td3lab.config.schema import ACTIVATIONS, ACTOR_Q, NOISE_SCHEDULES, PRECISIONS, Config
from td3lab.errors import UsageError

MAX_LAYERS = 64
MAX_WIDTH = 65_536
# Upper bounds on sizes, far above any real run, so that an impossible value is refused
# with one line rather than allocated or looped over; memory is checked separately
# against the machine (td3lab.train.memory).
LIMITS: dict[str, int] = {
    "total_steps": 10**10,
    "learning_starts": 10**10,
    "train_freq": 10**6,
    "n_critics": 1_000,
    "policy_delay": 10**6,
    "batch_size": 10**6,
    "buffer_size": 10**9,
    "noise_decay_steps": 10**12,
    "eval_every": 10**12,
    "eval_episodes": 100_000,
    "log_every": 10**12,
    "checkpoint_every": 10**12,
    "keep_checkpoints": 1_000,
    "sale_dim": MAX_WIDTH,
    "target_update_every": 10**12,
    "checkpoint_episodes": 100_000,
    "checkpoint_episodes_late": 100_000,
    "checkpoint_switch_updates": 10**12,
    "seed": INT64_MAX,
}
# A label or an environment id: what Gymnasium's ids are made of, and nothing that a
# shell, a path or an HTML page could read as more than text.
_LABEL = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]{0,63}$")
_ENV_ID = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.:/-]{0,199}$")

# A rule: whether the config keeps it, and the sentence that refuses it when not.
Rule = tuple[bool, str]


def _floats(cls: type, obj: Any, prefix: str = "") -> list[tuple[str, float]]:
    out = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            out += _floats(type(value), value, f"{prefix}{f.name}.")
        elif hints[f.name] is float:
            out.append((f"{prefix}{f.name}", value))
    return out


def validate(cfg: Config) -> None:
    """Reject impossible values with one sentence each."""
    for name, value in _floats(Config, cfg):
        if not math.isfinite(value):
            raise UsageError(f"{name} must be a finite number, got {value}")
    for name, limit in LIMITS.items():
        if getattr(cfg, name) > limit:
            raise UsageError(f"{name} must be at most {limit:,}, got {getattr(cfg, name):,}")
    # The first rule broken, in this order, is the one said.
    rules = [
        *_identity_rules(cfg),
        *_update_rules(cfg),
        *_noise_rules(cfg),
        *_schedule_rules(cfg),
        *_device_rules(cfg),
        *_network_rules(cfg),
        *_td7_rules(cfg),
    ]
    for ok, message in rules:
        if not ok:
            raise UsageError(message)


def _identity_rules(cfg: Config) -> list[Rule]:
    """The run's label and environment id: text that is safe anywhere it is written."""
    return [
        (
            bool(_LABEL.match(cfg.algo)),
            "algo must be a short label (letters, digits, ._+-)",
        ),
        (
            bool(_ENV_ID.match(cfg.env_id)),
            f"env_id {cfg.env_id!r} is not a Gymnasium id",
        ),
    ]


def _update_rules(cfg: Config) -> list[Rule]:
    """The critics, the steps, the optimizers, the replay buffer and the targets."""
    return [
        (cfg.n_critics >= 1, "n_critics must be at least 1"),
        (cfg.target_critics >= 1, "target_critics must be at least 1"),
        (
            cfg.target_critics <= cfg.n_critics,
            f"target_critics must be at most n_critics ({cfg.n_critics}), got {cfg.target_critics}",
        ),
        (cfg.policy_delay >= 1, "policy_delay must be at least 1"),
        (cfg.total_steps >= 1, "total_steps must be positive"),
        (cfg.learning_starts >= 0, "learning_starts must be >= 0"),
        (cfg.train_freq >= 1, "train_freq must be at least 1"),
        (cfg.actor_lr > 0, "actor_lr must be positive"),
        (cfg.critic_lr > 0, "critic_lr must be positive"),
        (cfg.batch_size >= 1, "batch_size must be positive"),
        (cfg.buffer_size >= 1, "buffer_size must be positive"),
        (cfg.batch_size <= cfg.buffer_size, "batch_size must not exceed buffer_size"),
        (0.0 <= cfg.gamma <= 1.0, "gamma must be in [0, 1]"),
        (0.0 < cfg.tau <= 1.0, "tau must be in (0, 1]"),
    ]


def _noise_rules(cfg: Config) -> list[Rule]:
    """Target smoothing and exploration noise, and the exploration schedule."""
    return [
        (cfg.target_policy_noise >= 0, "target_policy_noise must be >= 0"),
        (cfg.target_noise_clip >= 0, "target_noise_clip must be >= 0"),
        (cfg.exploration_noise >= 0, "exploration_noise must be >= 0"),
        (cfg.exploration_noise_final >= 0, "exploration_noise_final must be >= 0"),
        (
            cfg.noise_schedule != "exponential"
            or (cfg.exploration_noise > 0 and cfg.exploration_noise_final > 0),
            "an exponential noise schedule needs positive initial and final sigma",
        ),
        (
            cfg.noise_schedule in NOISE_SCHEDULES,
            f"noise_schedule must be one of {NOISE_SCHEDULES}",
        ),
        (cfg.noise_decay_steps >= 1, "noise_decay_steps must be positive"),
    ]


def _schedule_rules(cfg: Config) -> list[Rule]:
    """Evaluations, rows, checkpoints and the seed."""
    return [
        (cfg.eval_every >= 1, "eval_every must be positive"),
        (cfg.eval_episodes >= 0, "eval_episodes must be >= 0"),
        (cfg.log_every >= 1, "log_every must be positive"),
        (cfg.checkpoint_every >= 0, "checkpoint_every must be >= 0"),
        (cfg.keep_checkpoints >= 1, "keep_checkpoints must be at least 1"),
        (cfg.seed >= 0, "seed must be >= 0"),
    ]


def _device_rules(cfg: Config) -> list[Rule]:
    cuda_n = bool(re.fullmatch(r"cuda:\d{1,2}", cfg.device))
    return [
        (
            cfg.device in ("cpu", "cuda", "auto") or cuda_n,
            "device must be cpu, cuda, cuda:N or auto",
        ),
        (cfg.precision in PRECISIONS, f"precision must be one of {PRECISIONS}"),
    ]


def _network_rules(cfg: Config) -> list[Rule]:
    hidden = cfg.network.hidden
    return [
        (len(hidden) >= 1, "network.hidden needs at least one layer"),
        (len(hidden) <= MAX_LAYERS, f"network.hidden has at most {MAX_LAYERS} layers"),
        (all(h >= 1 for h in hidden), "network.hidden sizes must be positive"),
        (
            all(h <= MAX_WIDTH for h in hidden),
            f"network.hidden sizes must be at most {MAX_WIDTH:,}",
        ),
        (
            cfg.network.activation in ACTIVATIONS,
            f"network.activation must be one of {ACTIVATIONS}",
        ),
        (0 <= cfg.network.leaky_relu_slope <= 1, "network.leaky_relu_slope must be from 0 to 1"),
        (
            cfg.network.critic_activation in ("", *ACTIVATIONS),
            f"network.critic_activation must be empty or one of {ACTIVATIONS}",
        ),
    ]


def _td7_rules(cfg: Config) -> list[Rule]:
    """TD7's parts (docs/td7.md)."""
    hidden = cfg.sale_hidden
    return [
        (cfg.actor_q in ACTOR_Q, f"actor_q must be one of {ACTOR_Q}"),
        (cfg.sale_dim >= 1, "sale_dim must be positive"),
        (1 <= len(hidden) <= MAX_LAYERS, f"sale_hidden needs 1 to {MAX_LAYERS} layers"),
        (
            all(1 <= h <= MAX_WIDTH for h in hidden),
            f"sale_hidden sizes must be in [1, {MAX_WIDTH:,}]",
        ),
        (cfg.sale_activation in ACTIVATIONS, f"sale_activation must be one of {ACTIVATIONS}"),
        (cfg.encoder_lr > 0, "encoder_lr must be positive"),
        (
            not cfg.sale or not cfg.network.batch_norm,
            "sale needs network.batch_norm=false (SALE's first layers are AvgL1Norm'd)",
        ),
        (
            not cfg.sale or len(cfg.network.hidden) >= 2,
            "sale needs network.hidden of 2 layers or more (the first is SALE's "
            "AvgL1Norm'd layer before the embeddings join)",
        ),
        (cfg.lap_alpha >= 0, "lap_alpha must be >= 0"),
        (cfg.lap_min_priority > 0, "lap_min_priority must be positive"),
        (cfg.target_update_every >= 0, "target_update_every must be >= 0"),
        (
            not cfg.policy_checkpoints or cfg.train_freq == 1,
            "policy_checkpoints trains one update per step at episode ends: train_freq must be 1",
        ),
        (cfg.checkpoint_episodes >= 1, "checkpoint_episodes must be at least 1"),
        (cfg.checkpoint_episodes_late >= 1, "checkpoint_episodes_late must be at least 1"),
        (cfg.checkpoint_switch_updates >= 0, "checkpoint_switch_updates must be >= 0"),
        (
            0 < cfg.checkpoint_reset_weight <= 1,
            "checkpoint_reset_weight must be in (0, 1]",
        ),
    ]


# Fewer evaluations per run than this, and the report's evaluation curves are points and
# its late-phase measures are not taken (train and compare warn, the report says so).
MIN_EVALUATIONS = 3


def warnings_for(cfg: Config) -> list[str]:
    """Valid configs that will not give what a user most likely wants: one line each."""
    out = []
    evaluations = -(-cfg.total_steps // cfg.eval_every)  # every eval_every, and at the end
    if cfg.eval_episodes > 0 and evaluations < MIN_EVALUATIONS:
        out.append(
            f"eval_every {cfg.eval_every:,} and total_steps {cfg.total_steps:,} give "
            f"{evaluations} evaluation(s); the report's evaluation curves and stability "
            f"need at least {MIN_EVALUATIONS}"
        )
    if cfg.learning_starts >= cfg.total_steps:
        out.append(
            f"learning_starts ({cfg.learning_starts:,}) >= total_steps ({cfg.total_steps:,}): "
            "every action is random and the agent never learns"
        )
    return out

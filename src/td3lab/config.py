"""Config dataclasses, the five presets, and how a config is resolved from the CLI.

A preset is a set of config values; nothing anywhere branches on a preset's name. The
presets live as TOML files in `td3lab/configs/` (also reachable as `configs/` at the repo
root) so that a user can copy one and edit it.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from td3lab.checks import INT64_MAX
from td3lab.errors import UsageError

ACTIVATIONS = ("relu", "leaky_relu")
NOISE_SCHEDULES = ("constant", "linear", "exponential")
PRECISIONS = ("auto", "fp32", "bf16")


def _help(text: str, **kw: Any) -> Any:
    return field(metadata={"help": text}, **kw)


@dataclass
class NetworkConfig:
    """Architecture shared by the actor and every critic."""

    hidden: list[int] = _help("hidden layer sizes", default_factory=lambda: [400, 300])
    activation: str = _help("hidden activation: relu or leaky_relu", default="relu")
    leaky_relu_slope: float = _help("negative slope α of LeakyReLU", default=0.01)
    batch_norm: bool = _help("batch norm after each hidden linear layer", default=False)


@dataclass
class Config:
    """Everything a run needs. Defaults are the paper's shared Table 1 values."""

    algo: str = _help(
        "label of the preset this config started from (never branched on)",
        default="td3",
    )
    env_id: str = _help("Gymnasium environment id (Box action space)", default="BipedalWalker-v3")
    seed: int = _help("seed of every random generator of the run", default=0)
    total_steps: int = _help("environment steps to train for", default=1_000_000)
    learning_starts: int = _help(
        "steps of uniformly random actions before learning", default=10_000
    )
    train_freq: int = _help(
        "environment steps between rounds of updates; each round runs train_freq updates "
        "back to back, so still one update per step. 1 is the paper's loop; more is a "
        "deviation from it that runs faster on a CPU (docs/speed.md)",
        default=1,
    )
    n_critics: int = _help(
        "number N of critics; the target takes the min over target_critics of them", default=2
    )
    target_critics: int = _help(
        "M: the target takes the min over M of the N critics, drawn at random without "
        "replacement for each update (REDQ's in-target minimisation); default: all N",
        default=0,
    )
    policy_delay: int = _help("critic updates per actor and target update", default=2)
    target_policy_noise: float = _help("σ of the target smoothing noise (0: none)", default=0.2)
    target_noise_clip: float = _help("clip of the target smoothing noise", default=0.5)
    actor_lr: float = _help("Adam learning rate of the actor", default=1e-3)
    critic_lr: float = _help("Adam learning rate of the critics", default=1e-3)
    batch_size: int = _help("minibatch size", default=256)
    buffer_size: int = _help("replay buffer capacity (transitions)", default=1_000_000)
    gamma: float = _help("discount factor γ", default=0.99)
    tau: float = _help("soft target update rate τ, in (0, 1]", default=0.005)
    exploration_noise: float = _help("initial σ of Gaussian exploration noise", default=0.2)
    exploration_noise_final: float = _help("final σ for linear/exponential schedules", default=0.2)
    noise_schedule: str = _help(
        "exploration σ schedule: constant, linear, exponential", default="constant"
    )
    noise_decay_steps: int = _help(
        "steps after learning_starts over which σ decays", default=1_000_000
    )
    eval_every: int = _help("environment steps between evaluations", default=5_000)
    eval_episodes: int = _help("deterministic episodes per evaluation", default=10)
    log_every: int = _help("updates between rows of train.csv", default=1_000)
    checkpoint_every: int = _help(
        "environment steps between checkpoints (0: only at the end and on a signal)",
        default=25_000,
    )
    keep_checkpoints: int = _help("how many of the latest checkpoints to keep", default=2)
    device: str = _help("cpu, cuda or auto", default="cpu")
    precision: str = _help(
        "arithmetic of the update: fp32, bf16 (bfloat16 autocast of the hidden layers; "
        "fp32 weights, optimizer state, targets and losses), or auto: bf16 where the "
        "device has native bfloat16 matrix units (AMX/AVX512-BF16 CPUs, Ampere+ GPUs), "
        "else fp32 (docs/speed.md)",
        default="auto",
    )
    compile: bool = _help(
        "torch.compile the update (eager, with one warning line, where it cannot)",
        default=True,
    )
    network: NetworkConfig = field(default_factory=NetworkConfig)

    def __post_init__(self) -> None:
        # 0 stands for "not given": all N critics, which every preset and every config
        # written before the field existed means.
        if self.target_critics == 0:
            self.target_critics = self.n_critics

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


PRESETS: dict[str, str] = {
    "ddpg": "DDPG: one critic, actor every step, no target smoothing",
    "td3-1c": "TD3 with one critic (the paper's TD3-1C)",
    "td3": "standard two-critic TD3 (not in the paper; the baseline)",
    "td3-3c": "TD3 with three critics (the paper's TD3-3C)",
    "td3-new-layers": "TD3, 512-512 LeakyReLU layers with batch norm (the paper's TD3-New Layers)",
}


def preset_path(name: str) -> Path:
    if name not in PRESETS:
        raise UsageError(f"unknown preset '{name}' (choose from {', '.join(PRESETS)})")
    return Path(str(resources.files("td3lab") / "configs" / f"{name}.toml"))


def load_toml(path: Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise UsageError(f"config file not found: {path}") from None
    except IsADirectoryError:
        raise UsageError(f"config file {path} is a folder, not a TOML file") from None
    except OSError as e:
        raise UsageError(f"cannot read config file {path}: {e.strerror}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise UsageError(f"config file {path} is not valid TOML: {e}") from None


def _coerce(value: Any, tp: Any, name: str) -> Any:
    """Check a TOML/JSON value against a dataclass field type, converting int to float."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise UsageError(f"'{name}' must be a table of fields")
        return _build(tp, value, prefix=f"{name}.")
    if origin is list:
        (item,) = typing.get_args(tp)
        if not isinstance(value, list):
            raise UsageError(f"'{name}' must be a list, got {value!r}")
        return [_coerce(v, item, f"{name}[]") for v in value]
    if origin in (typing.Union, types.UnionType):
        raise TypeError("union fields are not supported")
    if tp is bool:
        if not isinstance(value, bool):
            raise UsageError(f"'{name}' must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise UsageError(f"'{name}' must be an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise UsageError(f"'{name}' must be a number, got {value!r}")
        try:
            return float(value)
        except OverflowError:
            raise UsageError(f"'{name}' is too large a number") from None
    if tp is str:
        if not isinstance(value, str):
            raise UsageError(f"'{name}' must be a string, got {value!r}")
        return value
    raise TypeError(f"unsupported field type {tp}")


def _build(cls: type, values: dict[str, Any], prefix: str = "") -> Any:
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    for key in values:
        if key not in known:
            near = difflib.get_close_matches(str(key), sorted(known), n=1)
            hint = f"; did you mean '{prefix}{near[0]}'?" if near else ""
            raise UsageError(f"unknown config key '{prefix}{key}'{hint}")
    kwargs = {k: _coerce(v, hints[k], f"{prefix}{k}") for k, v in values.items()}
    return cls(**kwargs)


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def parse_set(item: str) -> dict[str, Any]:
    """Turn `a.b=VALUE` into `{"a": {"b": value}}`; VALUE is read as TOML, else as a string."""
    if "=" not in item:
        raise UsageError(f"--set expects FIELD=VALUE, got '{item}'")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key:
        raise UsageError(f"--set expects FIELD=VALUE, got '{item}'")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    for part in reversed(key.split(".")):
        value = {part: value}
    return value


def from_dict(values: dict[str, Any]) -> Config:
    cfg = _build(Config, values)
    given = values.get("target_critics")
    if isinstance(given, int) and not isinstance(given, bool) and given < 1:
        # 0 is the dataclass's "not given"; said by a user, it is an impossible value.
        raise UsageError("target_critics must be at least 1")
    validate(cfg)
    return cfg


def resolve(
    algo: str | None = None,
    config_file: Path | None = None,
    sets: list[str] = (),
    **fields: Any,
) -> Config:
    """Defaults, then the preset, then the config file, then CLI fields, then `--set`s."""
    values: dict[str, Any] = {}
    file_values = load_toml(config_file) if config_file else {}
    algo = algo or file_values.get("algo")
    if algo is not None:
        if not isinstance(algo, str):
            raise UsageError("'algo' must be a preset name")
        values = _merge(load_toml(preset_path(algo)), {"algo": algo})
    values = _merge(values, file_values)
    values = _merge(values, {k: v for k, v in fields.items() if v is not None})
    for item in sets:
        values = _merge(values, parse_set(item))
    return from_dict(values)


# The largest integer a TOML file or config.json can hold (TOML integers are 64-bit).

# Upper bounds on sizes, far above any real run, so that an impossible value is refused
# with one line rather than allocated or looped over; memory is checked separately
# against the machine (td3lab.memory).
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
    "seed": INT64_MAX,
}
MAX_LAYERS = 64
MAX_WIDTH = 65_536
# A label or an environment id: what Gymnasium's ids are made of, and nothing that a
# shell, a path or an HTML page could read as more than text.
_LABEL = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]{0,63}$")
_ENV_ID = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.:/-]{0,199}$")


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
    hidden = cfg.network.hidden
    cuda_n = bool(re.fullmatch(r"cuda:\d{1,2}", cfg.device))
    checks = [
        (
            bool(_LABEL.match(cfg.algo)),
            "algo must be a short label (letters, digits, ._+-)",
        ),
        (
            bool(_ENV_ID.match(cfg.env_id)),
            f"env_id {cfg.env_id!r} is not a Gymnasium id",
        ),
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
        (cfg.eval_every >= 1, "eval_every must be positive"),
        (cfg.eval_episodes >= 0, "eval_episodes must be >= 0"),
        (cfg.log_every >= 1, "log_every must be positive"),
        (cfg.checkpoint_every >= 0, "checkpoint_every must be >= 0"),
        (cfg.keep_checkpoints >= 1, "keep_checkpoints must be at least 1"),
        (cfg.seed >= 0, "seed must be >= 0"),
        (
            cfg.device in ("cpu", "cuda", "auto") or cuda_n,
            "device must be cpu, cuda, cuda:N or auto",
        ),
        (cfg.precision in PRECISIONS, f"precision must be one of {PRECISIONS}"),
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
        (cfg.network.leaky_relu_slope >= 0, "network.leaky_relu_slope must be >= 0"),
    ]
    for ok, message in checks:
        if not ok:
            raise UsageError(message)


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


def flatten(values: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """A config dict's fields by dotted name: `network.hidden` and so on."""
    out: dict[str, Any] = {}
    for k, v in values.items():
        if isinstance(v, dict):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


# What may differ between the agents of one population (`algo.population`): the seed and
# scalars that the batched update or each agent's own exploration reads per agent. `algo`
# is a label. Everything else (shapes, schedules, devices) is the population's.
PER_AGENT = (
    "algo",
    "seed",
    "actor_lr",
    "critic_lr",
    "tau",
    "gamma",
    "exploration_noise",
    "exploration_noise_final",
    "noise_schedule",
    "noise_decay_steps",
    "target_policy_noise",
    "target_noise_clip",
)


def population_key(values: dict[str, Any]) -> str:
    """What configs must share to train as one population: all but `PER_AGENT`, as text."""
    shared = {k: v for k, v in flatten(values).items() if k not in PER_AGENT}
    return json.dumps(shared, sort_keys=True)


def field_help(cls: type = Config, prefix: str = "") -> list[tuple[str, str, Any]]:
    """(dotted name, help, default) for every field: the `--set` reference."""
    rows = []
    default = cls()
    for f in dataclasses.fields(cls):
        value = getattr(default, f.name)
        if dataclasses.is_dataclass(value):
            rows += field_help(type(value), f"{prefix}{f.name}.")
        else:
            rows.append((f"{prefix}{f.name}", f.metadata.get("help", ""), value))
    return rows

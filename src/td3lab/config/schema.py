"""The config dataclasses: every field of a run, its default and its help (the `--set`
reference), and what a population's agents may differ in."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

ACTIVATIONS = ("relu", "leaky_relu", "elu")
ACTOR_Q = ("first", "mean")
NOISE_SCHEDULES = ("constant", "linear", "exponential")
PRECISIONS = ("auto", "fp32", "bf16")


def _help(text: str, **kw: Any) -> Any:
    return field(metadata={"help": text}, **kw)


@dataclass
class NetworkConfig:
    """Architecture shared by the actor and every critic."""

    hidden: list[int] = _help("hidden layer sizes", default_factory=lambda: [400, 300])
    activation: str = _help("hidden activation: relu, leaky_relu or elu", default="relu")
    leaky_relu_slope: float = _help("negative slope α of LeakyReLU", default=0.01)
    batch_norm: bool = _help("batch norm after each hidden linear layer", default=False)
    critic_activation: str = _help(
        "the critics' hidden activation where it differs from the actor's (TD7: elu); "
        "empty: activation",
        default="",
    )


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
    # TD7's parts (Fujimoto et al., 2023; docs/td7.md), each off by default.
    sale: bool = _help(
        "SALE: a state encoder z_s = f(s) and a state-action encoder z_sa = g(z_s, a), "
        "trained to predict the next z_s; the actor takes z_s and the critics z_sa and z_s",
        default=False,
    )
    sale_dim: int = _help("width of the SALE embeddings z_s and z_sa", default=256)
    sale_hidden: list[int] = _help(
        "hidden layer sizes of each SALE encoder", default_factory=lambda: [256, 256]
    )
    sale_activation: str = _help("hidden activation of the SALE encoders", default="elu")
    encoder_lr: float = _help("Adam learning rate of the SALE encoders", default=3e-4)
    actor_q: str = _help(
        "what the actor maximises: first (Q_1, TD3) or mean (the mean over the N critics, TD7)",
        default="first",
    )
    lap: bool = _help(
        "LAP: replay sampled in proportion to max(|TD error|, lap_min_priority)^lap_alpha, "
        "with the loss that goes with it (quadratic below lap_min_priority, linear above)",
        default=False,
    )
    lap_alpha: float = _help("LAP's exponent α of the priorities", default=0.4)
    lap_min_priority: float = _help("LAP's floor of the priorities, the loss's bend", default=1.0)
    target_update_every: int = _help(
        "updates between target updates, each with rate tau (TD7: 250 with tau 1, a hard "
        "copy); 0: at every actor update, as in TD3",
        default=0,
    )
    target_value_clip: bool = _help(
        "clip the target critics' values to the range of the targets seen before the last "
        "target update (TD7)",
        default=False,
    )
    policy_checkpoints: bool = _help(
        "TD7's policy checkpoints: train in batches at episode ends, and evaluate the policy "
        "kept by the minimum return over its assessment episodes",
        default=False,
    )
    checkpoint_episodes: int = _help(
        "assessment episodes of a policy before checkpoint_switch_updates", default=1
    )
    checkpoint_episodes_late: int = _help(
        "assessment episodes of a policy from checkpoint_switch_updates on", default=20
    )
    checkpoint_switch_updates: int = _help(
        "updates after which a policy is assessed over checkpoint_episodes_late episodes",
        default=750_000,
    )
    checkpoint_reset_weight: float = _help(
        "factor of the kept policy's minimum return at checkpoint_switch_updates", default=0.9
    )
    network: NetworkConfig = field(default_factory=NetworkConfig)

    def __post_init__(self) -> None:
        # 0 stands for "not given": all N critics, which every preset and every config
        # written before the field existed means.
        if self.target_critics == 0:
            self.target_critics = self.n_critics

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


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
    "encoder_lr",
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

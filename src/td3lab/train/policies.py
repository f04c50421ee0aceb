"""Policies as files: the best policy a run keeps, an exported actor, and an agent that
acts from either (or from a checkpoint) for `eval`, `record` and `export`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from td3lab.algo import fast
from td3lab.algo.agent import TD3Agent
from td3lab.algo.inference import encoder_layers, policy_layers
from td3lab.config import Config, from_dict
from td3lab.errors import StateError, UsageError
from td3lab.runfolder import checkpoint as ckpt
from td3lab.runfolder import layout
from td3lab.runfolder.files import write_json
from td3lab.train.envs import env_id_from_file, make_env
from td3lab.train.memory import check_fits

POLICY_NETWORKS = ("actor", "critics")
# With SALE and policy checkpoints, the fixed encoder the online critics read, beside the
# kept one the policy reads (`fixed_encoder`): a policy file's Q estimates are then the
# critics' own, as in training's evaluations.
CRITIC_ENCODER = "critic_encoder"


def policy_networks(cfg: Config) -> tuple[str, ...]:
    """What a policy file holds: the actor and critics, and with SALE the fixed encoder
    that both read (the policy is μ(s, z_s(s)))."""
    return (*POLICY_NETWORKS, "fixed_encoder") if cfg.sale else POLICY_NETWORKS


def save_policy(path: Path, agent: TD3Agent, cfg: Config, info: dict[str, Any]) -> None:
    """The evaluated policy and the online critics alone (with SALE the fixed encoder the
    policy reads), where a checkpoint holds them (`agent/...`): what `eval` and `record`
    need. With policy checkpoints the policy is the kept one (`TD3Agent.eval_modules`),
    saved under the online names."""
    modules = {"critics": agent.critics, **agent.eval_modules()}
    networks = {k: dict(modules[k].state_dict()) for k in policy_networks(cfg)}
    if agent.kept and agent.encoders is not None:  # the critics read the current z_s
        networks[CRITIC_ENCODER] = dict(agent.encoders.fixed_encoder.state_dict())
    ckpt.write_state(path, ckpt.POLICY_FORMAT, cfg, {"agent": networks}, info=info)


def policy_file(run: Path, which: str | None = None) -> Path:
    """The file `eval`, `record` and `export` read: `run` itself if it is a file, else the
    run folder's `best` policy (`which` None too), its `last` checkpoint, or the path
    `which`."""
    run = Path(run)
    if run.is_file():
        if which is not None:
            raise UsageError(f"--checkpoint picks a file in a run folder, and {run} is a file")
        return run
    which = which or "best"
    if not run.exists():
        raise UsageError(f"{run} does not exist")
    if not run.is_dir():
        raise UsageError(f"{run} is neither a run folder nor a checkpoint file")
    if not layout.is_run_folder(run):
        raise UsageError(f"{run} is not a td3lab run folder (no {layout.CONFIG})")
    if which == "best":
        path = run / layout.BEST
        if not path.exists():
            raise UsageError(f"{run} has no best policy yet (no evaluation has run)")
        return path
    if which == "last":
        found = layout.list_checkpoints(run)
        if not found:
            raise UsageError(f"{run} has no checkpoint yet")
        return found[-1]
    return Path(which)


def _dims(env_id: str) -> tuple[int, int]:
    env = make_env(env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    env.close()
    return obs_dim, act_dim


def load_agent(
    path: Path, device: torch.device | None = None, env_id: str | None = None
) -> tuple[Config, TD3Agent, ckpt.Loaded]:
    """A TD3Agent with the actor and critics of a checkpoint, best-policy or exported file.
    With policy checkpoints the agent keeps the kept policy (a checkpoint's `kept_actor`, a
    best policy's `actor`) and evaluates, records and exports with it; its critics read the
    fixed encoder they trained with (a checkpoint's, a best policy's `critic_encoder`).

    `env_id` is the id the user gave on the command line, if any: the only way a file's
    `module:Env` id is made (see `envs.env_id_from_file`)."""
    if ckpt.header_format(Path(path)) in (
        ckpt.EXPORT_FORMAT,
        "td3lab-exported-actor-1",
    ):
        return load_exported(Path(path), device, env_id)
    loaded = ckpt.read(path)
    cfg = loaded.config()
    env_id_from_file(cfg.env_id, path, env_id)
    device = device or torch.device("cpu")
    obs_dim, act_dim = _dims(cfg.env_id)
    check_fits(cfg, obs_dim, act_dim, device, buffer=False)
    fast.prepare_process(device)
    agent = TD3Agent(cfg, obs_dim, act_dim, device)
    state = ckpt.read_state(loaded).get("agent")  # a checkpoint's or a policy file's
    try:
        if not isinstance(state, dict):
            raise StateError("it holds no agent")
        source = dict(state)
        if cfg.policy_checkpoints:  # the kept policy, then the online networks beside it
            prefix = "kept_" if ckpt.header_format(Path(path)) == ckpt.FORMAT else ""
            kept = tuple(agent.policy_modules())
            agent.load_state_dict({k: state.get(prefix + k) for k in kept}, kept)
            agent.keep_policy()
            if not prefix and CRITIC_ENCODER in state:  # older policy files have only one
                source["fixed_encoder"] = state[CRITIC_ENCODER]
        names = policy_networks(cfg)
        agent.load_state_dict({k: source.get(k) for k in names}, names)
    except StateError as e:
        raise UsageError(f"{path}: {e}") from None
    return cfg, agent, loaded


def load_exported(
    path: Path, device: torch.device | None = None, env_id: str | None = None
) -> tuple[Config, TD3Agent, ckpt.Loaded]:
    """An agent acting with an exported actor (`export_policy`: the actor's tensors and
    the JSON spec beside them). It has no trained critics: `agent.has_critics` is False."""
    loaded = ckpt.read(path, formats=(ckpt.EXPORT_FORMAT,))
    spec_path = path.with_suffix(".json")
    cfg = _exported_config(path, spec_path)
    env_id_from_file(cfg.env_id, spec_path, env_id)
    obs_dim, act_dim = _dims(cfg.env_id)
    t = loaded.tensors
    # The spec's layers against the file's tensors before anything is allocated for them:
    # the exact names, float32, each of its layer's shape, finite.
    shapes = _exported_shapes(cfg, obs_dim, act_dim)
    if set(t) != set(shapes):
        raise UsageError(f"{path} does not hold the tensors {spec_path} and {cfg.env_id} need")
    for key, shape in shapes.items():
        if tuple(t[key].shape) != shape or t[key].dtype != torch.float32:
            raise UsageError(f"{path}: {key} is not float32 {shape} as {spec_path} needs")
    ckpt.check_finite(t, path)
    device = device or torch.device("cpu")
    check_fits(cfg, obs_dim, act_dim, device, buffer=False)
    fast.prepare_process(device)
    agent = TD3Agent(cfg, obs_dim, act_dim, device)
    with torch.no_grad():
        for i, layer in enumerate(policy_layers(agent.actor)):
            layer.weight.copy_(t[f"{i}.weight"].T)
            layer.bias.copy_(t[f"{i}.bias"])
            if layer.norm is not None:
                for target, name in zip(layer.norm[:4], NORM, strict=True):
                    target.copy_(t[f"{i}.{name}"])
        if cfg.sale:
            for i, layer in enumerate(encoder_layers(agent.fixed_encoder)):
                layer.weight.copy_(t[f"zs.{i}.weight"].T)
                layer.bias.copy_(t[f"zs.{i}.bias"])
    agent.has_critics = False
    return cfg, agent, loaded


def _exported_config(path: Path, spec_path: Path) -> Config:
    """The config in the JSON spec of the exported policy `path`: its environment and
    networks."""
    try:
        spec = json.loads(spec_path.read_text())
    except (OSError, ValueError, RecursionError):
        raise UsageError(f"{path} is an exported policy without its spec {spec_path}") from None
    if not isinstance(spec, dict) or spec.get("format") != ckpt.EXPORT_FORMAT:
        raise UsageError(f"{spec_path} is not the spec of an exported td3lab policy")
    try:
        network = {k: spec[k] for k in ("hidden", "activation", "batch_norm")}
        if spec["activation"] == "leaky_relu":
            network["leaky_relu_slope"] = spec["leaky_relu_slope"]
        values = {"env_id": spec["env_id"], "network": network, "n_critics": 1}
        sale = spec.get("sale")  # SALE's z_s encoder (docs/td7.md), where the policy has one
        if sale is not None:
            values |= {
                "sale": True,
                "sale_dim": sale["dim"],
                "sale_hidden": sale["hidden"],
                "sale_activation": sale["activation"],
            }
    except (KeyError, TypeError):
        raise UsageError(f"{spec_path} is not the spec of an exported td3lab policy") from None
    return from_dict({**values, "compile": False, "precision": "fp32"})


def _exported_shapes(cfg: Config, obs_dim: int, act_dim: int) -> dict[str, tuple[int, ...]]:
    """Every tensor an exported policy of `cfg` holds, by name, with its shape."""
    sizes = [obs_dim, *cfg.network.hidden, act_dim]
    fan_ins = list(sizes[:-1])
    if cfg.sale:  # the actor's layer 1 also takes z_s
        fan_ins[1] += cfg.sale_dim
    shapes: dict[str, tuple[int, ...]] = {}
    for i, (n_in, n_out) in enumerate(zip(fan_ins, sizes[1:], strict=True)):
        shapes |= {f"{i}.weight": (n_out, n_in), f"{i}.bias": (n_out,)}
        if cfg.network.batch_norm and i < len(cfg.network.hidden):
            shapes |= {f"{i}.{name}": (n_out,) for name in NORM}
    if cfg.sale:
        zs_sizes = [obs_dim, *cfg.sale_hidden, cfg.sale_dim]
        for i, (n_in, n_out) in enumerate(zip(zs_sizes[:-1], zs_sizes[1:], strict=True)):
            shapes |= {f"zs.{i}.weight": (n_out, n_in), f"zs.{i}.bias": (n_out,)}
    return shapes


# An exported hidden layer's batch norm, in the order of `PolicyLayer.norm`.
NORM = ("running_mean", "running_var", "bn_weight", "bn_bias")


def export_policy(
    agent: TD3Agent,
    cfg: Config,
    action_low: list[float],
    action_high: list[float],
    out: Path,
) -> Path:
    """The actor's layers as plain tensors (`i.weight` as nn.Linear stores it, `i.bias`, and
    a hidden layer's batch norm) plus a JSON spec: loadable without td3lab. With SALE, also
    the fixed encoder's z_s layers (`zs.{i}.weight`, `zs.{i}.bias`) and the spec's `sale`."""
    tensors: dict[str, torch.Tensor] = {}
    eps = None
    policy = agent.eval_modules()  # with policy checkpoints, the kept policy
    for i, layer in enumerate(policy_layers(policy["actor"])):
        tensors[f"{i}.weight"] = layer.weight.T  # [out, in]
        tensors[f"{i}.bias"] = layer.bias
        if layer.norm is not None:
            *values, eps = layer.norm
            tensors |= {f"{i}.{name}": v for name, v in zip(NORM, values, strict=True)}
    if cfg.sale:
        for i, layer in enumerate(encoder_layers(policy["fixed_encoder"])):
            tensors |= {f"zs.{i}.weight": layer.weight.T, f"zs.{i}.bias": layer.bias}
    net = cfg.network
    spec = {
        "format": ckpt.EXPORT_FORMAT,
        "env_id": cfg.env_id,
        "hidden": net.hidden,
        "activation": net.activation,
        "leaky_relu_slope": net.leaky_relu_slope if net.activation == "leaky_relu" else 0.0,
        "batch_norm": net.batch_norm,
        "batch_norm_eps": eps,
        "action_low": action_low,
        "action_high": action_high,
    }
    if cfg.sale:
        spec["sale"] = {
            "dim": cfg.sale_dim,
            "hidden": cfg.sale_hidden,
            "activation": cfg.sale_activation,
            "leaky_relu_slope": (
                policy["fixed_encoder"].zs_net.spec.leaky_relu_slope
                if cfg.sale_activation == "leaky_relu"
                else 0.0
            ),
        }
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    ckpt.write(out, tensors, {"format": ckpt.EXPORT_FORMAT})
    write_json(out.with_suffix(".json"), spec)
    return out

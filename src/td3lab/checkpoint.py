"""Checkpoints and exported policies: safetensors files, JSON metadata, never pickle.

A checkpoint is one `.safetensors` file holding every tensor a run needs (networks,
optimizer moments, replay buffer, random generator states) and, in the file's metadata,
the config and the run's counters as JSON. One file is written atomically (temporary
file, then rename), so a kill at any moment leaves the previous checkpoint whole.

Loading parses only the safetensors header and raw tensor bytes: a file from a stranger
can be wrong, but it cannot run code. Every file carries a SHA-256 of its tensors and
metadata, checked on every read, so that bit rot or an incomplete copy is told apart from
a file that is wrong by construction (docs/checkpoints.md).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from td3lab.config import Config, from_dict
from td3lab.errors import UsageError
from td3lab.logging import atomic_path

FORMAT = "td3lab-checkpoint-2"
POLICY_FORMAT = "td3lab-policy-2"
EXPORT_FORMAT = "td3lab-exported-actor-2"
# Formats of earlier td3lab versions: refused with a line that says so, never misread.
OLD_FORMATS = ("td3lab-checkpoint-1", "td3lab-policy-1", "td3lab-exported-actor-1")
HASH_KEY = "sha256"
CHECKPOINT_DIR = "checkpoints"
BEST_FILE = "best.safetensors"
_NAME = re.compile(r"^step-(\d+)\.safetensors$")


def checkpoint_name(step: int) -> str:
    return f"step-{step:09d}.safetensors"


def list_checkpoints(run: Path) -> list[Path]:
    """Complete checkpoints of a run, oldest first (temporary files are never listed)."""
    folder = Path(run) / CHECKPOINT_DIR
    if not folder.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in folder.iterdir() if (m := _NAME.match(p.name))]
    return [p for _, p in sorted(found)]


def remove_stale_temporaries(run: Path) -> None:
    """Temporary files of writes a kill interrupted."""
    for folder in (Path(run), Path(run) / CHECKPOINT_DIR):
        if folder.is_dir():
            for p in folder.glob(".*.tmp"):
                p.unlink(missing_ok=True)


class DamagedFile(UsageError):
    """A td3lab file whose content is not what was written: its hash does not match, or it
    was cut short. A resume falls back to an earlier checkpoint past one of these."""


def content_hash(tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> str:
    """SHA-256 of every tensor (name, dtype, shape, bytes) and every metadata entry but
    the hash itself, in sorted order."""
    h = hashlib.sha256()
    for key in sorted(metadata):
        if key != HASH_KEY:
            h.update(json.dumps([key, metadata[key]]).encode())
    for key in sorted(tensors):
        t = tensors[key].detach().contiguous().cpu()
        h.update(json.dumps([key, str(t.dtype), list(t.shape)]).encode())
        h.update(memoryview(t.reshape(-1).view(torch.uint8).numpy()))
    return h.hexdigest()


def write(path: Path, tensors: dict[str, torch.Tensor], metadata: dict[str, Any]) -> None:
    """Atomically write tensors plus JSON metadata (each value serialised separately) and
    their content hash. A full disk or another OS error is an OSError naming `path`."""
    meta = {k: v if isinstance(v, str) else json.dumps(v) for k, v in metadata.items()}
    tensors = {k: t.detach().contiguous().cpu() for k, t in tensors.items()}
    meta[HASH_KEY] = content_hash(tensors, meta)
    # Straight to disk: a serialised copy of a full replay buffer would double peak memory.
    with atomic_path(path) as tmp:
        try:
            save_file(tensors, str(tmp), meta)
        except OSError as e:
            raise OSError(e.errno, e.strerror, str(path)) from None
        except Exception as e:  # safetensors reports OS errors as its own type, "os error N"
            code = re.search(r"os error (\d+)", str(e))
            if code is None:
                raise
            number = int(code.group(1))
            raise OSError(number, os.strerror(number), str(path)) from None


@dataclass
class Loaded:
    path: Path
    tensors: dict[str, torch.Tensor]
    metadata: dict[str, str]

    def json(self, key: str) -> Any:
        try:
            return json.loads(self.metadata[key])
        except (KeyError, ValueError, RecursionError):
            raise UsageError(f"{self.path} is not a td3lab file (no valid '{key}')") from None

    def config(self) -> Config:
        values = self.json("config")
        if not isinstance(values, dict):
            raise UsageError(f"{self.path} holds no valid config")
        return from_dict(values)


def _header_format(path: Path) -> str | None:
    """The format named in a safetensors header, read as JSON without the tensors: what
    tells a td3lab file cut short from a file that never was one."""
    try:
        with open(path, "rb") as f:
            (size,) = struct.unpack("<Q", f.read(8))
            if size > 100 * 2**20:
                return None
            header = json.loads(f.read(size))
        return header.get("__metadata__", {}).get("format")
    except (OSError, struct.error, ValueError, AttributeError, RecursionError):
        return None


def read(path: Path, formats: tuple[str, ...] = (FORMAT, POLICY_FORMAT)) -> Loaded:
    """Read a td3lab safetensors file and check its content hash; anything else is one
    clear UsageError (a DamagedFile for a td3lab file that is not as it was written)."""
    path = Path(path)
    if path.is_dir():
        raise UsageError(f"{path} is a folder, not a checkpoint file")
    if not path.is_file():
        raise UsageError(f"checkpoint not found: {path}")
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            metadata = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as e:  # noqa: BLE001 - any parse failure of a foreign file is the user's
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        if _header_format(path) in formats:
            raise DamagedFile(f"{path} is damaged: cut short or corrupted ({first})") from None
        raise UsageError(f"{path} is not a readable td3lab checkpoint ({first})") from None
    found = metadata.get("format")
    if found in OLD_FORMATS:
        raise UsageError(
            f"{path} was written by an earlier td3lab (format {found}); this version reads "
            f"{' and '.join(formats)} only: train again, or use the td3lab that wrote it"
        )
    if found not in formats:
        raise UsageError(f"{path} is not a td3lab checkpoint (format {found!r})")
    if metadata.get(HASH_KEY) != content_hash(tensors, metadata):
        raise DamagedFile(f"{path} is damaged: its content does not match its SHA-256")
    return Loaded(path, tensors, metadata)


def prefixed(tensors: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    n = len(prefix)
    return {k[n:]: v for k, v in tensors.items() if k.startswith(prefix)}


def load_module(
    module: torch.nn.Module, state: dict[str, torch.Tensor], what: str, path: Path
) -> None:
    """`load_state_dict` with shape and key mismatches reported as one line."""
    expected = module.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        raise UsageError(
            f"{path}: {what} does not match this network spec "
            f"(missing {missing[:3]}, unexpected {unexpected[:3]})"
        )
    for k, v in expected.items():
        if state[k].shape != v.shape or state[k].dtype != v.dtype:
            raise UsageError(
                f"{path}: {what}.{k} has shape {tuple(state[k].shape)} {state[k].dtype}, "
                f"this network spec needs {tuple(v.shape)} {v.dtype}"
            )
    module.load_state_dict(state)


def network_tensors(agent: Any, names: tuple[str, ...]) -> dict[str, torch.Tensor]:
    nets = agent.networks()
    return {f"net.{n}.{k}": v for n in names for k, v in nets[n].state_dict().items()}


def load_networks(agent: Any, loaded: Loaded, names: tuple[str, ...]) -> None:
    nets = agent.networks()
    for n in names:
        load_module(nets[n], prefixed(loaded.tensors, f"net.{n}."), n, loaded.path)


def optimizer_tensors(name: str, optimizer: torch.optim.Optimizer) -> tuple[dict, list]:
    sd = optimizer.state_dict()
    tensors = {f"opt.{name}.{i}.{k}": v for i, s in sd["state"].items() for k, v in s.items()}
    return tensors, sd["param_groups"]


def load_optimizer(optimizer: torch.optim.Optimizer, name: str, loaded: Loaded) -> None:
    """The file's Adam state (moments, step counts) into `optimizer`, under the optimizer's
    own settings: the file's are never loaded (`trainer.check_state` has compared them and
    the state's shapes with this config's)."""
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in prefixed(loaded.tensors, f"opt.{name}.").items():
        index, _, field = key.partition(".")
        state.setdefault(int(index), {})[field] = value
    groups = optimizer.state_dict()["param_groups"]
    try:
        optimizer.load_state_dict({"state": state, "param_groups": groups})
    except (ValueError, KeyError, TypeError) as e:
        raise UsageError(f"{loaded.path}: optimizer '{name}' does not match ({e})") from None


def save_policy(path: Path, agent: Any, cfg: Config, info: dict[str, Any]) -> None:
    """The online actor and critics alone: what `eval` and `record` need."""
    write(
        path,
        network_tensors(agent, ("actor", "critics")),
        {"format": POLICY_FORMAT, "config": cfg.to_dict(), "info": info},
    )


def load_agent(
    path: Path, device: torch.device | None = None, env_id: str | None = None
) -> tuple[Config, Any, Loaded]:
    """A TD3Agent with the actor and critics of a checkpoint or best-policy file.

    `env_id` is the id the user gave on the command line, if any: the only way a file's
    `module:Env` id is made (see `envs.env_id_from_file`)."""
    from td3lab.agent import TD3Agent
    from td3lab.envs import env_id_from_file, make_env
    from td3lab.memory import check_fits

    if _header_format(Path(path)) in (EXPORT_FORMAT, "td3lab-exported-actor-1"):
        return load_exported(Path(path), device, env_id)
    loaded = read(path)
    cfg = loaded.config()
    env_id_from_file(cfg.env_id, path, env_id)
    device = device or torch.device("cpu")
    env = make_env(cfg.env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    env.close()
    check_fits(cfg, obs_dim, act_dim, device, buffer=False)
    agent = TD3Agent(cfg, obs_dim, act_dim, device)
    load_networks(agent, loaded, ("actor", "critics"))
    check_finite(loaded.tensors, path, prefix="net.")
    return cfg, agent, loaded


def load_exported(
    path: Path, device: torch.device | None = None, env_id: str | None = None
) -> tuple[Config, Any, Loaded]:
    """An agent acting with an exported actor (`export_policy`: the actor's tensors and
    the JSON spec beside them). It has no trained critics: `agent.has_critics` is False."""
    from td3lab.agent import TD3Agent
    from td3lab.envs import env_id_from_file, make_env
    from td3lab.memory import check_fits

    loaded = read(path, formats=(EXPORT_FORMAT,))
    spec_path = path.with_suffix(".json")
    try:
        spec = json.loads(spec_path.read_text())
    except (OSError, ValueError):
        raise UsageError(f"{path} is an exported policy without its spec {spec_path}") from None
    if not isinstance(spec, dict) or spec.get("format") != EXPORT_FORMAT:
        raise UsageError(f"{spec_path} is not the spec of an exported td3lab policy")
    try:
        network = {k: spec[k] for k in ("hidden", "activation", "batch_norm")}
        if spec["activation"] == "leaky_relu":
            network["leaky_relu_slope"] = spec["leaky_relu_slope"]
        values = {"env_id": spec["env_id"], "network": network, "n_critics": 1}
    except (KeyError, TypeError):
        raise UsageError(f"{spec_path} is not the spec of an exported td3lab policy") from None
    cfg = from_dict({**values, "compile": False, "precision": "fp32"})
    env_id_from_file(cfg.env_id, spec_path, env_id)
    env = make_env(cfg.env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    env.close()
    t = loaded.tensors
    # The spec's layers against the file's tensors before anything is allocated for them.
    sizes = [obs_dim, *cfg.network.hidden, act_dim]
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        w, b = t.get(f"{i}.weight"), t.get(f"{i}.bias")
        if w is None or b is None or tuple(w.shape) != (n_out, n_in) or tuple(b.shape) != (n_out,):
            raise UsageError(f"{path}: layer {i} does not match {spec_path} and {cfg.env_id}")
    device = device or torch.device("cpu")
    check_fits(cfg, obs_dim, act_dim, device, buffer=False)
    agent = TD3Agent(cfg, obs_dim, act_dim, device)
    state = agent.actor.state_dict()
    try:
        for key in state:
            _, kind, rest = key.split(".", 2)  # net.weights.0, net.norms.0.running_mean
            if kind == "weights":
                state[key] = t[f"{rest}.weight"].T.unsqueeze(0)
            elif kind == "biases":
                state[key] = t[f"{rest}.bias"].view(1, 1, -1)
            elif not rest.endswith("num_batches_tracked"):
                i, field = rest.split(".")
                name = {"weight": "bn_weight", "bias": "bn_bias"}.get(field, field)
                state[key] = t[f"{i}.{name}"]
    except KeyError as e:
        raise UsageError(f"{path} lacks the tensor {e} its spec needs") from None
    except (RuntimeError, ValueError) as e:
        raise UsageError(f"{path} does not match its spec ({e})") from None
    load_module(agent.actor, state, "actor", path)
    check_finite(t, path)
    agent.has_critics = False
    return cfg, agent, loaded


def check_finite(tensors: dict[str, torch.Tensor], path: Path, prefix: str = "") -> None:
    """Every floating-point tensor under `prefix` holds finite values only."""
    for key, t in tensors.items():
        if key.startswith(prefix) and t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise UsageError(f"{path}: {key} holds NaN or infinite values")


def resolve_checkpoint(run: Path, which: str) -> Path:
    """`best`, `last` or a path, for a run folder."""
    run = Path(run)
    if which == "best":
        path = run / BEST_FILE
        if not path.exists():
            raise UsageError(f"{run} has no best policy yet (no evaluation has run)")
        return path
    if which == "last":
        found = list_checkpoints(run)
        if not found:
            raise UsageError(f"{run} has no checkpoint yet")
        return found[-1]
    return Path(which)


def export_policy(
    agent: Any, cfg: Config, action_low: list[float], action_high: list[float], out: Path
) -> Path:
    """Plain `layers` tensors of the actor plus a JSON spec, loadable without td3lab."""
    net = agent.actor.net
    tensors: dict[str, torch.Tensor] = {}
    for i, (w, b) in enumerate(zip(net.weights, net.biases, strict=True)):
        tensors[f"{i}.weight"] = w[0].T  # [out, in], as nn.Linear stores it
        tensors[f"{i}.bias"] = b[0, 0]
        if net.norms and i < len(net.norms):
            bn = net.norms[i]
            tensors[f"{i}.bn_weight"] = bn.weight
            tensors[f"{i}.bn_bias"] = bn.bias
            tensors[f"{i}.running_mean"] = bn.running_mean
            tensors[f"{i}.running_var"] = bn.running_var
    spec = {
        "format": EXPORT_FORMAT,
        "env_id": cfg.env_id,
        "hidden": cfg.network.hidden,
        "activation": cfg.network.activation,
        "leaky_relu_slope": cfg.network.leaky_relu_slope
        if cfg.network.activation == "leaky_relu"
        else 0.0,
        "batch_norm": cfg.network.batch_norm,
        "batch_norm_eps": net.norms[0].eps if net.norms else None,
        "action_low": action_low,
        "action_high": action_high,
    }
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write(out, tensors, {"format": EXPORT_FORMAT})
    from td3lab.config import write_json

    write_json(out.with_suffix(".json"), spec)
    return out

"""Where a config's values come from, in order: the defaults, a preset, a TOML file, the
CLI's fields and `--set`s; each value checked against its field's type, then the whole
config validated (`validation`).

A preset is a set of config values; nothing anywhere branches on a preset's name. The
presets live as TOML files in `td3lab/configs/` (also reachable as `configs/` at the repo
root) so that a user can copy one and edit it.
"""

from __future__ import annotations

import dataclasses
import difflib
import tomllib
import types
import typing
from importlib import resources
from pathlib import Path
from typing import Any

from td3lab.config.schema import Config
from td3lab.config.validation import validate
from td3lab.errors import UsageError

PRESETS: dict[str, str] = {
    "ddpg": "DDPG: one critic, actor every step, no target smoothing",
    "td3-1c": "TD3 with one critic (the paper's TD3-1C)",
    "td3": "standard two-critic TD3 (not in the paper; the baseline)",
    "td3-3c": "TD3 with three critics (the paper's TD3-3C)",
    "td3-new-layers": "TD3, 512-512 LeakyReLU layers with batch norm (the paper's TD3-New Layers)",
    "td7": "TD7 (Fujimoto et al. 2023): TD3 with SALE, LAP, targets every 250 updates, value "
    "clipping and policy checkpoints (not in the paper; docs/td7.md)",
}
# The paper's comparison: every preset but td7.
PAPER_PRESETS = ("ddpg", "td3-1c", "td3", "td3-3c", "td3-new-layers")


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
    except RecursionError:
        raise UsageError(f"config file {path} nests its values too deep") from None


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
    except RecursionError:
        raise UsageError(f"--set {key}: its value nests too deep") from None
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

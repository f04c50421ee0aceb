"""A run's config: the dataclasses, the five presets, and how a config is resolved from
the CLI. Everything is imported from here (`from td3lab.config import Config, resolve`).

- `schema`: `Config` and `NetworkConfig`, each field's default and help (the `--set`
  reference), and what a population's agents may differ in;
- `loading`: the presets, TOML files and `--set`s, merged and checked against the
  fields' types into a `Config` (`resolve`, `from_dict`);
- `validation`: the values a run cannot take (`validate`) and the warnings for valid
  ones that will not give what a user most likely wants (`warnings_for`).

The presets themselves are TOML files in `td3lab/configs/` (plural: data, not code).
"""

from td3lab.config.loading import (
    PAPER_PRESETS,
    PRESETS,
    from_dict,
    load_toml,
    parse_set,
    preset_path,
    resolve,
)
from td3lab.config.schema import (
    ACTIVATIONS,
    NOISE_SCHEDULES,
    PER_AGENT,
    PRECISIONS,
    Config,
    NetworkConfig,
    field_help,
    flatten,
    population_key,
)
from td3lab.config.validation import (
    LIMITS,
    MAX_LAYERS,
    MAX_WIDTH,
    MIN_EVALUATIONS,
    validate,
    warnings_for,
)

__all__ = [
    "ACTIVATIONS",
    "LIMITS",
    "MAX_LAYERS",
    "MAX_WIDTH",
    "MIN_EVALUATIONS",
    "NOISE_SCHEDULES",
    "PER_AGENT",
    "PRECISIONS",
    "PAPER_PRESETS",
    "PRESETS",
    "Config",
    "NetworkConfig",
    "field_help",
    "flatten",
    "from_dict",
    "load_toml",
    "parse_set",
    "population_key",
    "preset_path",
    "resolve",
    "validate",
    "warnings_for",
]

"""The plan of a sweep (`td3lab compare`): which runs, and what each run folder holds now.
The jobs that train them are `jobs` (grouped, ordered by `schedule`), each as a `TrainJob`
(`trainjob`); the executors (`local`, `ray`) import these and never each other."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from td3lab.config import flatten
from td3lab.errors import UsageError
from td3lab.runfolder import layout
from td3lab.runfolder.paths import check_output_folder
from td3lab.sweep.options import CompareOptions


@dataclass
class Planned:
    """One run of the comparison and what its folder holds now."""

    algo: str
    seed: int
    grid: list[tuple[str, str]]  # (field, value as given on the command line)
    folder: Path
    config: dict[str, Any]
    state: str = "new"  # new, finished, unfinished or diverged
    # The folder's total_steps where it is smaller than this comparison's: the run, finished
    # or not, resumes and is extended (`train --resume RUN --total-steps N`).
    extends_from: int | None = None

    @property
    def label(self) -> str:
        grid = f" ({', '.join(f'{k}={v}' for k, v in self.grid)})" if self.grid else ""
        return f"{self.algo}{grid} seed {self.seed}"

    @property
    def to_train(self) -> bool:
        """Whether compare trains it: not finished, nor diverged (it would only diverge
        again; the user decides, docs/checkpoints.md)."""
        return self.state in ("new", "unfinished")

    @property
    def total_steps(self) -> int:
        total = self.config.get("total_steps", 0)
        return total if isinstance(total, int) else 0

    @property
    def sets(self) -> list[str]:
        return [f"{k}={v}" for k, v in self.grid]


def split_values(text: str) -> list[str]:
    """Split `v1,v2,...` on the commas that are not inside [...], {...} or quotes."""
    values, depth, quote, current = [], 0, "", []
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            values.append("".join(current).strip())
            current = []
            continue
        current.append(ch)
    values.append("".join(current).strip())
    return values


def parse_grid(items: Sequence[str], sets: Sequence[str]) -> list[tuple[str, list[str]]]:
    """`--grid FIELD=v1,v2` options as (field, [values]), rejecting what cannot be crossed."""
    grid: list[tuple[str, list[str]]] = []
    set_fields = {s.split("=", 1)[0].strip() for s in sets}
    for item in items:
        name, sep, raw = item.partition("=")
        name = name.strip()
        if not sep or not name or not raw.strip():
            raise UsageError(f"--grid expects FIELD=v1,v2,..., got '{item}'")
        if name in ("algo", "seed"):
            raise UsageError(f"--grid {name}: use --{name}s for that")
        if name in (g[0] for g in grid):
            raise UsageError(f"--grid {name} is given twice")
        if name in set_fields:
            raise UsageError(f"'{name}' is in both --set and --grid")
        values = split_values(raw)
        if any(not v for v in values):
            raise UsageError(f"--grid {name}: empty value in '{raw}'")
        if len(set(values)) != len(values):
            raise UsageError(f"--grid {name}: a value is repeated in '{raw}'")
        grid.append((name, values))
    return grid


# Far more runs than one comparison trains; a range past it is a typo.
MAX_SEEDS = 10_000


def parse_seeds(text: str) -> list[int]:
    """`0,1,2` or `0-4` (inclusive) or a mix; seeds are non-negative and distinct."""
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        try:
            if "-" in part[1:]:
                lo, hi = part.split("-", 1)
                if int(lo) >= 0 and int(hi) < int(lo):
                    raise UsageError(f"--seeds range '{part}' runs backwards: write it low-high")
                if int(hi) - int(lo) >= MAX_SEEDS:  # before a list that size is made
                    raise UsageError(f"--seeds names more than {MAX_SEEDS:,} seeds: '{text}'")
                seeds += range(int(lo), int(hi) + 1)
            else:
                seeds.append(int(part))
        except ValueError:
            raise UsageError(f"--seeds expects numbers like 0,1,2 or 0-4, got '{text}'") from None
    if not seeds or any(s < 0 for s in seeds):
        raise UsageError(f"--seeds expects non-negative seeds, got '{text}'")
    if len(seeds) > MAX_SEEDS:
        raise UsageError(f"--seeds names more than {MAX_SEEDS:,} seeds: '{text}'")
    if len(set(seeds)) != len(seeds):
        raise UsageError(f"--seeds repeats a seed: '{text}'")
    return seeds


def _slug(value: str) -> str:
    text = value.strip().strip("[]").replace(",", "-").replace(" ", "")
    return "".join(c if c.isalnum() or c in "._+-" else "_" for c in text) or "_"


def folder_name(algo: str, grid: list[tuple[str, str]], seed: int) -> str:
    """`td3-3c__seed0`, or with grid values `td3__actor_lr=0.0003__seed0`."""
    return "__".join([algo, *(f"{k}={_slug(v)}" for k, v in grid), f"seed{seed}"])


def _crossed(grid: list[tuple[str, list[str]]]) -> list[list[tuple[str, str]]]:
    combos: list[list[tuple[str, str]]] = [[]]
    for name, values in grid:
        combos = [c + [(name, v)] for c in combos for v in values]
    return combos


def plan(options: CompareOptions) -> list[Planned]:
    """Every run of the comparison, each config resolved (so validated) before any starts."""
    from td3lab.config import PRESETS, resolve

    algos = [a.strip() for a in options.algos.split(",") if a.strip()]
    if not algos:
        raise UsageError("--algos names no preset")
    unknown = [a for a in algos if a not in PRESETS]
    if unknown:
        raise UsageError(
            f"unknown preset(s) {', '.join(unknown)} (choose from {', '.join(PRESETS)})"
        )
    if len(set(algos)) != len(algos):
        raise UsageError("--algos repeats a preset")
    seeds = parse_seeds(options.seeds)
    grid = parse_grid(options.grid, options.sets)
    out = Path(options.out)
    check_output_folder(out)
    planned, names = [], set()
    spellings: dict[tuple[str, str], str] = {}
    for algo in algos:
        for combo in _crossed(grid):
            for seed in seeds:
                cfg = resolve(
                    algo=algo,
                    config_file=options.config,
                    sets=[*options.sets, *(f"{k}={v}" for k, v in combo)],
                    env_id=options.env_id,
                    seed=seed,
                    total_steps=options.total_steps,
                    device=options.device,
                )
                config = _json(cfg.to_dict())
                _refuse_same_values(combo, flatten(config), spellings)
                name = folder_name(algo, combo, seed)
                if name in names:
                    raise UsageError(f"two grid values give the same run folder name '{name}'")
                names.add(name)
                planned.append(Planned(algo, seed, combo, out / name, config))
    # Seed by seed (every preset's seed 0 first): a comparison stopped part-way can
    # still compare every preset.
    planned.sort(key=lambda p: seeds.index(p.seed))
    for p in planned:
        p.state = _folder_state(p)
    return planned


def _refuse_same_values(
    combo: list[tuple[str, str]], resolved: dict[str, Any], spellings: dict[tuple[str, str], str]
) -> None:
    """Refuse two spellings of one grid value (`1e-3` and `0.001`): they would train two
    runs of the same config under two folder names. `spellings` maps each (field, resolved
    value) seen so far to the spelling that gave it."""
    for field, text in combo:
        key = (field, json.dumps(resolved.get(field), sort_keys=True))
        first = spellings.setdefault(key, text)
        if first != text:
            raise UsageError(
                f"--grid {field}: {first} and {text} are the same value ({key[1]}) and would "
                "train the same run twice; give it once"
            )


def _json(value: Any) -> Any:
    """The value as config.json stores it (tuples become lists, and so on)."""
    return json.loads(json.dumps(value))


def _folder_state(p: Planned) -> str:
    folder = p.folder
    check_output_folder(folder, "run folder")  # a dangling link, say: its training would fail
    if not folder.exists() or (folder.is_dir() and not any(folder.iterdir())):
        return "new"
    if not folder.is_dir():
        raise UsageError(f"{folder} exists and is not a folder")
    if not layout.is_run_folder(folder):
        raise UsageError(
            f"{folder} exists but holds no {layout.CONFIG}: not a run folder; move it away"
        )
    try:
        existing = layout.read_config(folder)
    except UsageError as e:
        raise UsageError(f"{e}; move the folder away") from None
    old, new = flatten(existing), flatten(p.config)
    have, want = old.get("total_steps"), new.get("total_steps")
    # A smaller total_steps is a run to extend, checked below; any other difference refuses.
    longer = type(have) is int and type(want) is int and have < want
    # Only fields both know are compared, so that a td3lab that adds a field can still resume.
    for key in sorted(old.keys() & new.keys() - ({"total_steps"} if longer else set())):
        if old[key] != new[key]:
            shorter = " (a run can only be extended)" if key == "total_steps" else ""
            raise UsageError(
                f"{folder} holds a run with {key}={json.dumps(old[key])}, this comparison asks "
                f"for {json.dumps(new[key])}{shorter}; use another --out or move the folder away"
            )
    status = layout.read_status(folder)
    if status.state == "diverged":
        return "diverged"
    if longer:
        from td3lab.config import from_dict
        from td3lab.train.resume import check_extension

        check_extension(from_dict(existing), want, layout.resume_step(folder), folder)
        p.extends_from = have
        return "unfinished"
    return "finished" if status.finished(p.config.get("total_steps")) else "unfinished"


def diverged_text(p: Planned) -> str:
    """What compare says of a run that diverged in an earlier compare, which it skips."""
    reason = layout.read_status(p.folder).text("reason") or "no reason recorded"
    if not layout.list_checkpoints(p.folder):
        return (
            f"DIVERGED earlier ({reason}), skipped; it has no checkpoint to resume from: to "
            "train it again, move the folder away"
        )
    return (
        f"DIVERGED earlier ({reason}), skipped; to train it again, move the folder away or "
        f"resume it from its last finite checkpoint (td3lab train --resume {p.folder})"
    )

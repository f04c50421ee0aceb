"""The benchmark's results: the ratios, bench/results/<date>-<host>.json and .md, and the
summary printed at the end."""

from __future__ import annotations

import json
import platform
from pathlib import Path
from typing import Any

from bound import update_vs_bound
from common import PRESETS
from endtoend import vs_sb3
from sampling import sampling_table

from td3lab.runfolder.files import atomic_write_text


def ratios(result: dict[str, Any]) -> dict[str, Any]:
    """td3lab / sb3 end to end, td3lab's update / its precision's matmul bound."""
    sb3 = vs_sb3(result["end_to_end"])
    return {
        "td3lab_vs_sb3": sb3["td3lab_vs_sb3"],
        "td3lab_vs_sb3_jemalloc": sb3["td3lab_vs_sb3_jemalloc"],
        "update_vs_bound": update_vs_bound(result["update"], result["matmul"]),
        "td3lab_vs_sb3_each_round": sb3["td3lab_vs_sb3_each_round"],
    }


def write_results(result: dict[str, Any], out: Path) -> None:
    """Write `result` as <date>-<host>[-quick].json and .md in `out`; print the table and
    the ratios."""
    out.mkdir(parents=True, exist_ok=True)
    stem = out / f"{result['date']}-{platform.node()}{'-quick' if result['quick'] else ''}"
    md = markdown(result)
    atomic_write_text(stem.with_suffix(".json"), json.dumps(result, indent=2) + "\n")
    atomic_write_text(stem.with_suffix(".md"), md)
    print(md)
    r = result["ratios"]
    each = r["td3lab_vs_sb3_each_round"]
    vs = [
        f"{k} {v:.2f}×"
        + (f" (rounds {', '.join(f'{x:.2f}×' for x in each[k])})" if k in each else "")
        for k, v in r["td3lab_vs_sb3"].items()
    ]
    print("ratios td3lab/sb3: " + (", ".join(vs) or "no sb3 run"))
    print(
        "ratios td3lab/bound (td3): "
        + ", ".join(f"{k} {v['ratio']:.2f}" for k, v in r["update_vs_bound"]["td3"].items())
    )
    print(f"bench: wrote {stem}.json and {stem}.md ({result['wall_s']:.0f} s)")


def fmt(x: float | None, digits: int = 0) -> str:
    return "–" if x is None else f"{x:,.{digits}f}"


def times(x: float | None) -> str:
    return f"{x:.2f}×" if x else "–"


def markdown(r: dict[str, Any]) -> str:
    lines = [*header(r), *update_table(r), *bound_table(r), *end_to_end_table(r)]
    lines += [*memory_table(r), *sampling_table(r), *footer(r)]
    return "\n".join(lines)


def header(r: dict[str, Any]) -> list[str]:
    m = r["machine"]
    return [
        f"# td3lab speed, {r['date']} on {m['host']}{' (quick)' if r['quick'] else ''}",
        "",
        f"{m['cpu']}, {m['cores']} cores, AMX bf16: {'yes' if m['amx_bf16'] else 'no'}; "
        f"torch {m['torch']}, {m['torch_threads']} threads; device {r['device']}; "
        f"load average at start {m['loadavg_start'][0]:.2f}. Default mode: "
        f"{r['default_mode']}. Batch 256, BipedalWalker-v3 dimensions (24 → 4).",
        "",
    ]


def update_cell(u: dict[str, Any] | None, mode: str) -> str:
    if u is None:
        return "–"
    cell = fmt(u["updates_per_s"]["median"])
    if u["compile_s"]:
        cell += f" ({u['compile_s']:.0f} s compile)"
    if mode.endswith("compile") and not u["compiled"]:
        cell += " (eager fallback)"
    return cell


def update_table(r: dict[str, Any]) -> list[str]:
    lines = [
        "## Update alone (updates/s, median of ~1 s windows; compile time apart)",
        "",
        "| preset | " + " | ".join(r["modes"]) + " | bound fp32 | bound bf16 |",
        "|---|" + "---|" * (len(r["modes"]) + 2),
    ]
    for preset in PRESETS:
        cells = [update_cell(r["update"].get(preset, {}).get(mode), mode) for mode in r["modes"]]
        b = r["matmul"][preset]
        lines.append(
            f"| {preset} | " + " | ".join(cells) + f" | {fmt(b['fp32']['bound_updates_per_s'])} "
            f"| {fmt(b['bf16']['bound_updates_per_s'])} |"
        )
    return lines


def bound_table(r: dict[str, Any]) -> list[str]:
    lines = [
        "",
        "Bound: one update's matrix products alone, timed at these shapes (bf16: hidden "
        "layers bf16, output layers fp32, as td3lab runs them).",
        "",
        "| preset | GFLOP/update | fp32 GFLOP/s | bf16 GFLOP/s | best mode / its bound |",
        "|---|---|---|---|---|",
    ]
    for preset in PRESETS:
        b = r["matmul"][preset]
        ratio = r["ratios"]["update_vs_bound"].get(preset, {})
        best = max(ratio.items(), key=lambda kv: kv[1]["updates_per_s"], default=None)
        cell = f"{best[0]}: {best[1]['ratio']:.2f}" if best else "–"
        lines.append(
            f"| {preset} | {b['gflop_per_update']:.2f} | {fmt(b['fp32']['gflop_per_s'])} | "
            f"{fmt(b['bf16']['gflop_per_s'])} | {cell} |"
        )
    ref = "; ".join(
        f"{k}: fp32 {v['float32']:.0f}, bf16 {v['bfloat16']:.0f}"
        for k, v in r["matmul"]["reference"].items()
    )
    return [*lines, "", f"Reference products, GFLOP/s: {ref}.", ""]


def end_to_end_table(r: dict[str, Any]) -> list[str]:
    rounds = r["settings"].get("end_to_end_rounds", 1)
    lines = [
        f"## End to end: `td3lab train` (td3) on BipedalWalker-v3 after "
        f"{r['settings']['learning_starts']:,} random steps, environment steps/s",
        "",
        f"td3lab's and Stable-Baselines3's runs alternate in {rounds} round(s) of mirrored "
        "order; a figure is the median of its rounds' windows pooled.",
        "",
        "| run | steps/s (median) | each round | best window | vs sb3 | each round vs sb3 "
        "| vs sb3 + jemalloc |",
        "|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for name, e in r["end_to_end"]["td3lab"].items():
        vs = r["ratios"]["td3lab_vs_sb3"].get(name)
        vs_each = r["ratios"].get("td3lab_vs_sb3_each_round", {}).get(name, [])
        vs_j = r["ratios"].get("td3lab_vs_sb3_jemalloc", {}).get(name)
        lines.append(
            f"| td3lab {name} | {fmt(e['steps_per_s']['median'])} | {each_round(e)} | "
            f"{fmt(e['steps_per_s']['best'])} | {times(vs)} | "
            f"{', '.join(times(x) for x in vs_each)} | {times(vs_j)} |"
        )
    return lines + sb3_rows(r)


def each_round(e: dict[str, Any]) -> str:
    return ", ".join(fmt(x["steps_per_s"]["median"]) for x in e.get("rounds", []))


def sb3_rows(r: dict[str, Any]) -> list[str]:
    sb3 = r["end_to_end"]["sb3"]
    sb3_jemalloc = r["end_to_end"].get("sb3_jemalloc", {"skipped": "not run"})
    lines = []
    for label, s in (("", sb3), (" with jemalloc preloaded", sb3_jemalloc)):
        if "skipped" in s:
            lines.append(f"| stable-baselines3 TD3{label} | skipped: {s['skipped']} | | | | | |")
            continue
        vs = s["steps_per_s"]["median"] / sb3["steps_per_s"]["median"]
        lines.append(
            f"| stable-baselines3 {s['versions']['stable_baselines3']} TD3{label} | "
            f"{fmt(s['steps_per_s']['median'])} | {each_round(s)} | "
            f"{fmt(s['steps_per_s']['best'])} | {times(vs)} | | |"
        )
    return lines


def memory_table(r: dict[str, Any]) -> list[str]:
    first = next(iter(r["memory"].values()))
    lines = [
        "",
        f"## Memory: a process with the full {first['buffer_transitions']:,}-transition "
        f"BipedalWalker buffer ({first['buffer_bytes'] / 2**20:,.0f} MiB) filled, training, "
        "evaluating and writing a checkpoint (target: peak ≤ 1,024 MiB resident)",
        "",
        "| run | peak RSS | RSS after filling the buffer | peak with helper processes |",
        "|---|---|---|---|",
    ]
    for name, mem in r["memory"].items():
        lines.append(
            f"| {name} | **{mem['peak_rss_bytes'] / 2**20:,.0f} MiB** | "
            f"{mem['rss_after_fill_bytes'] / 2**20:,.0f} MiB | "
            f"{mem['process_tree_peak_rss_bytes'] / 2**20:,.0f} MiB "
            f"({mem['helper_processes']} helper processes) |"
        )
    return lines


def footer(r: dict[str, Any]) -> list[str]:
    busy = ", ".join(f"{k} {v:.2f}" for k, v in r.get("neighbour_cores", {}).items())
    return [
        "",
        f"Cores kept busy by other processes during each phase (0 = a quiet machine): {busy}.",
        f"Wall time of this benchmark: {r['wall_s']:.0f} s.",
        "",
    ]

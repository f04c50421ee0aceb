"""The benchmark command, in its quick mode, so that it cannot rot. Speed targets are read
from bench/results, never asserted here."""

import importlib.util
import json
import subprocess
import sys

import pytest
import torch
from conftest import ROOT

from td3lab.algo.fast import compiler_missing

COMPILER = compiler_missing(torch.device("cpu")) is None


def bench_module():
    spec = importlib.util.spec_from_file_location("bench_run", ROOT / "bench" / "run.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("paired", [["A"], ["A", "B"], ["A", "B", "C"]])
def test_end_to_end_runs_alternate_with_sb3_in_mirrored_rounds(paired):
    schedule = bench_module().end_to_end_schedule(paired, ["K16"], rounds=2)
    assert schedule[-1] == "K16" and schedule.count("K16") == 1  # the deviation, once, last
    rounds = schedule[:-1]
    assert rounds.count(None) == 2  # one Stable-Baselines3 run per round
    assert rounds[len(rounds) // 2 :] == rounds[: len(rounds) // 2][::-1]  # mirrored
    # Every run's mean position is the SB3 runs' mean position: a linear drift cancels.
    sb3_mean = sum(i for i, x in enumerate(rounds) if x is None) / 2
    for run in paired:
        assert rounds.count(run) == 2
        assert sum(i for i, x in enumerate(rounds) if x == run) / 2 == sb3_mean


def test_pooled_end_to_end_figure_is_the_median_of_all_rounds_windows():
    pooled = bench_module().pooled
    one = {"mode": "m", "steps_per_s": {"windows": [1.0, 2.0, 9.0]}, "process_s": 3.0}
    two = {"mode": "m", "steps_per_s": {"windows": [4.0, 5.0]}, "process_s": 4.0}
    p = pooled([one, two])
    assert p["steps_per_s"]["median"] == 4.0 and p["steps_per_s"]["best"] == 9.0
    assert p["rounds"] == [one, two] and p["mode"] == "m" and "process_s" not in p
    assert pooled([{"skipped": "why"}]) == {"skipped": "why"}


@pytest.mark.parametrize("preset", ["ddpg", "td3", "td3-3c", "td3-new-layers", "td7"])
def test_the_bounds_matrix_products_are_those_of_real_updates(preset):
    """bench/bound.py's hand-listed products of one update are, shape for shape and count
    for count, the batched products that `policy_delay` eager updates make."""
    from collections import Counter

    from torch.utils._python_dispatch import TorchDispatchMode

    from td3lab.algo.agent import TD3Agent
    from td3lab.algo.td3 import Batch
    from td3lab.config import resolve

    bench_module()  # puts bench/ on the path
    import bound
    from common import ACT_DIM, BATCH, OBS_DIM

    products = {torch.ops.aten.bmm.default: 0, torch.ops.aten.baddbmm.default: 1}

    class Products(TorchDispatchMode):
        def __init__(self) -> None:
            super().__init__()
            self.seen: Counter = Counter()

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            assert func not in (torch.ops.aten.mm.default, torch.ops.aten.addmm.default)
            if func in products:
                x, w = args[products[func] : products[func] + 2]
                self.seen[(x.shape[0], x.shape[1], x.shape[2], w.shape[2])] += 1
            return func(*args, **(kwargs or {}))

    cfg = resolve(algo=preset, sets=["precision='fp32'", "compile=false"])
    torch.manual_seed(0)
    agent = TD3Agent(cfg, OBS_DIM, ACT_DIM, torch.device("cpu"))

    def batch() -> Batch:
        return Batch(
            torch.randn(BATCH, OBS_DIM), torch.rand(BATCH, ACT_DIM) * 2 - 1,
            torch.randn(BATCH), torch.randn(BATCH, OBS_DIM), torch.zeros(BATCH),
        )  # fmt: skip

    d = cfg.policy_delay
    agent.update(batch())
    while agent.updates % d:  # the next update starts a round of d, the last its actor's
        agent.update(batch())
    traced = Products()
    with traced:
        for _ in range(d):
            agent.update(batch())
    listed: Counter = Counter()
    for c in bound.update_matmuls(cfg, OBS_DIM, ACT_DIM):
        listed[(c["m"], *c["shape"])] += round(c["per_update"] * d)
    assert traced.seen == listed


@pytest.mark.slow
def test_bench_quick_mode_writes_its_results(tmp_path):
    r = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "run.py"), "--quick", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=1200,
        cwd=ROOT,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    (result_file,) = tmp_path.glob("*-quick.json")
    result = json.loads(result_file.read_text())
    assert result_file.with_suffix(".md").is_file()
    assert set(result["update"]) == {"td3", "td7"}  # quick: td3 in every mode, td7 in one
    assert set(result["update"]["td3"]) == set(result["modes"])  # every mode, on td3
    for per_mode in result["update"].values():
        for u in per_mode.values():
            assert u["updates"] > 0 and u["updates_per_s"]["median"] > 0
            # no silent eager fallback where a compiler is present
            assert u["compiled"] == (u["mode"].endswith("compile") and COMPILER)
    presets = {"ddpg", "td3", "td3-3c", "td3-new-layers", "td7"}
    assert presets <= set(result["matmul"])  # every preset's bound, measured or not
    for preset in presets:
        for precision in ("fp32", "bf16"):
            assert result["matmul"][preset][precision]["bound_updates_per_s"] > 0
    runs = result["end_to_end"]["td3lab"]
    assert any(name.startswith("default") for name in runs)
    assert all(e["steps_per_s"]["median"] > 0 for e in runs.values())
    assert {e["train_freq"] for e in runs.values()} == {1, 16}  # the paper's loop, and K = 16
    assert all(len(e["rounds"]) == result["settings"]["end_to_end_rounds"] or not e["alternated"]
               for e in runs.values())  # fmt: skip
    sb3 = result["end_to_end"]["sb3"]
    assert "skipped" in sb3 or sb3["steps_per_s"]["median"] > 0
    if "skipped" not in sb3:  # each round's ratio, for every run that alternated with SB3
        each = result["ratios"]["td3lab_vs_sb3_each_round"]
        assert {n for n, e in runs.items() if e["alternated"]} == set(each)
        assert all(len(v) == len(sb3["rounds"]) for v in each.values())
    for mem in result["memory"].values():
        assert mem["buffer_transitions"] == 1_000_000 and mem["peak_rss_bytes"] > 0
    for name in ("uniform", "lap", "reference_one_level"):
        assert result["sampling"][name]["median"] > 0
    assert "LAP's extra time per update" in result_file.with_suffix(".md").read_text()
    assert "td3" in result["ratios"]["update_vs_bound"]
    assert "ratios td3lab/bound" in r.stdout

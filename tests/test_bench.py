"""The benchmark command, in its quick mode, so that it cannot rot. Speed targets are read
from bench/results, never asserted here."""

import json
import subprocess
import sys

import torch
from conftest import ROOT

from td3lab.agent import compiler_missing

COMPILER = compiler_missing(torch.device("cpu")) is None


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
    assert set(result["update"]) == {"ddpg", "td3", "td3-3c", "td3-new-layers"}
    assert set(result["update"]["td3"]) == set(result["modes"])  # every mode, on td3
    for per_mode in result["update"].values():
        for u in per_mode.values():
            assert u["updates"] > 0 and u["updates_per_s"]["median"] > 0
            # no silent eager fallback where a compiler is present
            assert u["compiled"] == (u["mode"].endswith("compile") and COMPILER)
    for preset in result["update"]:
        for precision in ("fp32", "bf16"):
            assert result["matmul"][preset][precision]["bound_updates_per_s"] > 0
    runs = result["end_to_end"]["td3lab"]
    assert any(name.startswith("default") for name in runs)
    assert all(e["steps_per_s"]["median"] > 0 for e in runs.values())
    assert {e["train_freq"] for e in runs.values()} == {1, 16}  # the paper's loop, and K = 16
    sb3 = result["end_to_end"]["sb3"]
    assert "skipped" in sb3 or sb3["steps_per_s"]["median"] > 0
    for mem in result["memory"].values():
        assert mem["buffer_transitions"] == 1_000_000 and mem["peak_rss_bytes"] > 0
    assert "td3" in result["ratios"]["update_vs_bound"]
    assert "ratios td3lab/bound" in r.stdout

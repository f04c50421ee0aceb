"""The published results' kept evidence: every kept run's metric files are in the repository
(not ignored by git), the README links to files that exist, and this td3lab still reports
them, so that a fresh clone regenerates a published report."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from td3lab.report.build import build_report
from td3lab.runfolder import layout

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"
KEPT = sorted(p for p in RESULTS.glob("*/runs") if p.is_dir())


def kept_runs(folder: Path) -> list[Path]:
    return layout.find_run_folders(folder)


@pytest.mark.parametrize("kept", KEPT, ids=lambda p: p.parent.name)
def test_kept_runs_are_not_ignored_by_git(kept: Path) -> None:
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    files = [run / name for run in kept_runs(kept) for name in layout.METRIC_FILES]
    files = [f for f in files if f.is_file()]
    assert files
    ignored = subprocess.run(
        ["git", "check-ignore", "--no-index", *map(str, files)],
        cwd=ROOT, capture_output=True, text=True,
    )  # fmt: skip
    assert ignored.stdout == "", f"ignored by git, so a clone would lack them:\n{ignored.stdout}"


@pytest.mark.parametrize("kept", KEPT, ids=lambda p: p.parent.name)
def test_kept_runs_still_report(kept: Path, tmp_path: Path) -> None:
    runs = kept_runs(kept)
    result = build_report([kept], tmp_path / "report", reps=50)
    assert result.n_runs == len(runs) > 0
    for run in runs:
        assert {p.name for p in run.iterdir()} <= layout.METRIC_FILES  # no checkpoints


@pytest.mark.parametrize("readme", sorted(RESULTS.glob("*/README.md")), ids=lambda p: p.parent.name)
def test_a_results_readme_links_to_files_that_exist(readme: Path) -> None:
    for target in re.findall(r"\]\(([^)#:]+)(?:#[^)]*)?\)", readme.read_text()):
        assert (readme.parent / target).exists(), f"{readme.name} links to missing {target}"


QUEUE = ROOT / "scripts" / "study-queue.sh"


@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_the_study_queue_is_accepted_by_compare_and_skips_what_was_extended(
    tmp_path: Path,
) -> None:
    """Every command of the background queue passes `compare --dry-run` (a renamed key or
    preset would stop a lane hours in, unseen), and a 300,000-step item whose run was
    since extended past it is skipped rather than refused as a shorter total."""
    extended = tmp_path / "bipedalwalker-v3" / "td3__seed0"
    extended.mkdir(parents=True)
    (extended / "config.json").write_text('{"total_steps": 1000000}')
    env = {
        "PATH": os.environ["PATH"],
        "HOME": str(tmp_path),
        "STUDY": str(tmp_path),
        "TD3LAB": f"{sys.executable} -m td3lab",
    }
    done = subprocess.run(
        ["bash", str(QUEUE), "check"], env=env, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr
    headers = re.findall(r"^td3lab compare: \d+ run\(s\) into (\S+):", done.stdout, re.M)
    folders = {Path(h).name for h in headers}
    assert folders == {
        "td7", "td7-no-checkpoints", "td7-no-sale", "zoo-settings", "td3-3c-bf16",
        "bipedalwalker-v3", "td3-3c-m2", "pair-seeds34",
    }  # fmt: skip
    # td3 seed 0's 300,000-step item is skipped; seeds 1 and 2 keep theirs
    single = r"^td3lab compare: 1 run\(s\) into \S+/bipedalwalker-v3:.*\n  1\. td3 seed (\d)"
    single_td3 = re.findall(single, done.stdout, re.M)
    assert sorted(single_td3) == ["1", "2"]
    assert "td3 seed 0: unfinished" in done.stdout

"""The published results' kept evidence: every kept run's metric files are in the repository
(not ignored by git), the README links to files that exist, and this td3lab still reports
them, so that a fresh clone regenerates a published report."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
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


def queue_env(tmp_path: Path, fake_body: str) -> dict[str, str]:
    """The queue with a stand-in for td3lab that logs each compare call's arguments."""
    fake = tmp_path / "fake-td3lab"
    fake.write_text(f'#!/bin/bash\necho "$*" >> {tmp_path}/calls.log\n{fake_body}\n')
    fake.chmod(0o755)
    study = tmp_path / "study"
    study.mkdir()
    env = {"PATH": os.environ["PATH"], "STUDY": str(study), "TD3LAB": str(fake), "POLL": "0.1"}
    return env


def start_queue(tmp_path: Path, fake_body: str) -> tuple[dict[str, str], Path]:
    env = queue_env(tmp_path, fake_body)
    run = subprocess.run(["bash", str(QUEUE), "start"], env=env, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    return env, Path(env["STUDY"])


def wait_for(condition, seconds: float = 60.0) -> None:
    deadline = time.monotonic() + seconds
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.1)


def lanes_alive(study: Path) -> bool:
    """A lane's process runs (a zombie's command line is empty)."""
    pids = (study / "lanes.pid").read_text().split()
    for pid in pids:
        try:
            if b"study-queue" in Path(f"/proc/{pid}/cmdline").read_bytes():
                return True
        except OSError:
            pass  # gone
    return False


@pytest.mark.skipif(shutil.which("flock") is None, reason="needs util-linux's flock")
def test_the_study_queue_runs_each_lane_in_order_and_the_1m_study_after_both(
    tmp_path: Path,
) -> None:
    env, study = start_queue(tmp_path, "exit 0")
    wait_for(lambda: not lanes_alive(study))
    calls = (tmp_path / "calls.log").read_text().splitlines()
    outs = [c.split("--out ")[1].split()[0].removeprefix(f"{study}/") for c in calls]
    # lane A ends with the Zoo-settings td3; the 1M study (both cores) starts only after it
    last_a = max(i for i, c in enumerate(calls) if "zoo-settings" in c)
    million = [i for i, c in enumerate(calls) if "--total-steps 1000000" in c]
    assert len(million) == 2 and min(million) > last_a
    assert all("--workers 2" in calls[i] for i in million)
    assert "--algos td3-3c,td3 " in calls[million[0]]
    assert outs.count("td7") == 2 and outs.count("td3-3c-m2") == 3
    # issue 27's td3 seeds 3 and 4, one lane, in order, before the 1M study
    pair = [i for i, out in enumerate(outs) if out == "pair-seeds34"]
    assert ["--seeds 3 " in calls[i] for i in pair] == [True, False]
    assert "--seeds 4 " in calls[pair[1]] and pair[1] < min(million)
    assert all("--workers 1" in c for i, c in enumerate(calls) if i not in million)


@pytest.mark.skipif(shutil.which("flock") is None, reason="needs util-linux's flock")
def test_pausing_the_study_queue_stops_both_lanes_and_starts_nothing_more(
    tmp_path: Path,
) -> None:
    env, study = start_queue(tmp_path, "exec sleep 60")
    calls = tmp_path / "calls.log"
    wait_for(lambda: calls.exists() and len(calls.read_text().splitlines()) == 2)
    again = subprocess.run(["bash", str(QUEUE), "start"], env=env, capture_output=True, text=True)
    assert again.returncode == 2 and "running already" in again.stderr
    paused = subprocess.run(["bash", str(QUEUE), "pause"], env=env, timeout=60)
    assert paused.returncode == 0 and not lanes_alive(study)
    assert len(calls.read_text().splitlines()) == 2  # the next items were not started


def test_checking_the_study_queue_changes_nothing_in_its_folder(tmp_path: Path) -> None:
    """`check` (and `status`) dry-run every command: no marker that would start the
    1,000,000-step study early, no lock, no folder."""
    env = queue_env(tmp_path, "exit 0")
    study = Path(env["STUDY"])
    done = subprocess.run(["bash", str(QUEUE), "check"], env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert list(study.iterdir()) == []
    assert len((tmp_path / "calls.log").read_text().splitlines()) == 16

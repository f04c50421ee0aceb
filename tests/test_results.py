"""The published results' kept evidence: every kept run's metric files are in the repository
(not ignored by git), the README links to files that exist, and this td3lab still reports
them, so that a fresh clone regenerates a published report."""

from __future__ import annotations

import re
import shutil
import subprocess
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

"""The shape of the code (docs/architecture.md): the layers of pyproject.toml's import-linter
contracts hold, and only `runfolder` spells the names of a run folder's files."""

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT

SRC = ROOT / "src" / "td3lab"
# A run folder's own names (td3lab.runfolder.layout); a string holding one, anywhere but
# in runfolder/, is a second owner of the format.
RUN_FOLDER_NAMES = re.compile(
    r"""["'](config\.json|run\.json|episodes\.csv|evals\.csv|train\.csv|checkpoints"""
    r"""|best\.safetensors|\.lock|compare\.lock|logs|tb|step-[^"']*)["']"""
)


def test_the_layers_hold():
    lint = shutil.which("lint-imports", path=str(Path(sys.executable).parent))
    if lint is None:
        pytest.skip("import-linter is not installed (it is in the dev extra)")
    r = subprocess.run([lint], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:]
    assert "broken" not in r.stdout.lower() or "0 broken" in r.stdout.lower()


def test_only_runfolder_spells_a_run_folder_file_name():
    found = []
    for path in sorted(SRC.rglob("*.py")):
        if "runfolder" in path.relative_to(SRC).parts:
            continue
        for number, line in enumerate(path.read_text().splitlines(), 1):
            if RUN_FOLDER_NAMES.search(line) and "help=" not in line:
                found.append(f"{path.relative_to(SRC)}:{number}: {line.strip()}")
    assert not found, "\n".join(found)

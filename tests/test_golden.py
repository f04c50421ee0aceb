"""The rows of short fixed-seed runs in fp32 eager, the paper's arithmetic, are the ones
recorded in tests/golden/ (wall-clock columns aside): a change that moves the code around
must not move a result. tests/golden/runs.py records them and checks the default mode."""

import math
import shutil
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent / "golden"))
import runs as golden  # noqa: E402


@pytest.mark.slow
@pytest.mark.parametrize("name", list(golden.RUNS))
def test_fp32_eager_rows_are_the_recorded_ones(name, tmp_path):
    expected = golden.recorded("fp32-eager", name)
    if not (expected / "train.csv").is_file():
        pytest.skip(f"no rows recorded on a {golden.machine()} machine (tests/golden/runs.py)")
    golden.train(name, "fp32-eager", tmp_path / "run")
    assert golden.differences(expected, tmp_path / "run") == []


def test_a_changed_row_is_told(tmp_path):
    """The comparison can fail: one value changed in a copy of recorded rows is found."""
    names = [n for n in golden.RUNS if (golden.recorded("fp32-eager", n) / "train.csv").is_file()]
    if not names:
        pytest.skip(f"no rows recorded on a {golden.machine()} machine")
    copy = tmp_path / "copy"
    shutil.copytree(golden.recorded("fp32-eager", names[0]), copy)
    assert golden.differences(golden.recorded("fp32-eager", names[0]), copy) == []
    lines = (copy / "train.csv").read_text().splitlines()
    cells = lines[-1].split(",")
    cells[2] = repr(math.nextafter(float(cells[2]), math.inf))  # one ulp
    (copy / "train.csv").write_text("\n".join([*lines[:-1], ",".join(cells)]) + "\n")
    found = golden.differences(golden.recorded("fp32-eager", names[0]), copy)
    assert len(found) == 1 and "train.csv" in found[0] and "critic_loss" in found[0], found

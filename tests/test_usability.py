"""What a new user trips on: progress of long jobs, honest reports on little data, one line
instead of a traceback, and the small things a command line should do."""

import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT, SMALL, run_cli
from test_report import write_run

from td3lab.report.build import analyse, build_report

PENDULUM = ["--env", "Pendulum-v1", *SMALL, "--set", "eval_episodes=2"]


def test_compare_shows_progress_lines_without_a_terminal(tmp_path):
    out = tmp_path / "cmp"
    r = run_cli(
        "compare", "--algos", "td3", "--seeds", "0", "--total-steps", "2000",
        *PENDULUM, "--set", "eval_every=1000", "--out", str(out), "--progress-every", "0.5",
        "--threads", "1",
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    text = r.stdout
    assert f"each run's log: {out / 'logs'}/RUN.log" in text
    jobs = re.findall(
        r"^progress: ([\d,]+)/2,000 steps \([\d.]+%\), (?:[\d,]+|—) steps/s, ETA", text, re.M
    )
    assert len(jobs) >= 2, text
    assert int(jobs[-1].replace(",", "")) > int(jobs[0].replace(",", ""))  # it moves
    assert re.search(r"^  td3 seed 0: [\d,]+/2,000 steps, [\d,]+ steps/s, .*, ETA ", text, re.M)
    assert re.search(r"last eval -?[\d.]+ at step 1,000", text), text
    assert re.search(
        r"^td3lab compare: projected total .* for 2,000 steps at the first", text, re.M
    )


def test_a_tiny_comparison_warns_and_its_report_says_what_it_rests_on(tmp_path):
    r = run_cli(
        "compare", "--algos", "ddpg,td3", "--seeds", "0,1", "--total-steps", "4000",
        *PENDULUM, "--out", str(tmp_path / "plan"), "--dry-run",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "eval_every 5,000 and total_steps 4,000 give 1 evaluation(s)" in r.stderr
    assert "(4 of 4 runs)" in r.stderr

    # Two seeds, one evaluation each: the report marks every number that rests on so little.
    runs = tmp_path / "runs"
    for algo, level in (("ddpg", 10.0), ("td3", 50.0)):
        for seed in (0, 1):
            write_run(
                runs / f"{algo}__seed{seed}", algo, seed, np.full(10, level), np.array([level])
            )
    a = analyse([runs])
    assert all(gm.stability == "—" for gm in a.metrics)  # one evaluation: no late-phase std
    result = build_report([runs], tmp_path / "report")
    md = result.markdown.read_text()
    assert "ddpg: 2 seed(s); confidence intervals and probabilities of improvement need" in md
    assert "td3: a run has 1 evaluation(s); its evaluation curves are points" in md
    assert "(2 seeds, too few for a CI)" in md
    assert "1.00 [1.00, 1.00]" not in md and "0.00 [0.00, 0.00]" not in md
    assert "(eval_every against total_steps)" in md

    # Two evaluations are as few: no stability word from them either; and a run that is
    # still training has few evaluations so far, not by its schedule.
    two = tmp_path / "two"
    for seed in (0, 1):
        run = two / f"td3__seed{seed}"
        write_run(run, "td3", seed, np.full(40, 50.0), np.array([10.0, 90.0]))
        evals = run / "evals.csv"  # both in the last 20% (at 3,300 and 4,000 of 4,000 steps)
        evals.write_text(
            evals.read_text().replace("\n1000,", "\n3300,").replace("\n2000,", "\n4000,")
        )
    a = analyse([two])
    assert [gm.stability for gm in a.metrics] == ["—"]
    assert np.isnan(a.metrics[0].eval_std_late.mean)
    write_run(two / "td3__seed2", "td3", 2, np.full(40, 50.0), np.array([10.0]), status="running")
    (warning,) = [w for w in analyse([two]).warnings if "evaluation(s);" in w]
    assert warning.endswith("(so far: it is unfinished)"), warning


def test_train_warns_and_ends_with_a_summary(tmp_path):
    out = tmp_path / "run"
    r = run_cli("train", "--algo", "td3", *PENDULUM, "--total-steps", "400", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "warning: eval_every 5,000 and total_steps 400 give 1 evaluation(s)" in r.stderr
    assert "finished 400 steps in" in r.stderr and str(out) in r.stderr
    assert re.search(r"evaluation return: final -?[\d.]+, best -?[\d.]+ at step 400", r.stderr)
    assert f"next: td3lab eval {out}" in r.stderr and f"td3lab report {out}" in r.stderr


def one_line(r, code=2):
    assert r.returncode == code, (r.returncode, r.stdout, r.stderr)
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, r.stderr
    return r.stderr


def test_paths_that_are_not_what_they_should_be_are_one_line(tmp_path):
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    err = one_line(run_cli("compare", "--algos", "td3", "--out", str(a_file)))
    assert "is a file" in err
    assert "does not exist" in one_line(run_cli("train", "--resume", str(tmp_path / "none")))
    assert "does not exist" in one_line(run_cli("eval", str(tmp_path / "none")))
    (tmp_path / "empty").mkdir()
    assert "not a td3lab run folder" in one_line(run_cli("eval", str(tmp_path / "empty")))


@pytest.mark.parametrize("preset", ["td3", "td3-new-layers"])  # without and with batch norm
def test_an_exported_policy_is_evaluated_like_its_source(tmp_path, preset):
    run = tmp_path / "run"
    r = run_cli("train", "--algo", preset, *PENDULUM, "--total-steps", "300",
                "--set", "eval_every=300", "--out", str(run))  # fmt: skip
    assert r.returncode == 0, r.stderr
    policy = tmp_path / "new" / "folder" / "policy.safetensors"  # export makes the folder
    r = run_cli("export", str(run), "--out", str(policy))
    assert r.returncode == 0, r.stderr
    results = []
    for source in (run, policy):
        r = run_cli("eval", str(source), "--episodes", "2", "--json")
        assert r.returncode == 0, r.stderr
        results.append(json.loads(r.stdout))
    for key in ("return_mean", "return_std", "return_min", "return_max", "length_mean",
                "discounted_return"):  # fmt: skip
        assert abs(results[0][key] - results[1][key]) < 1e-3, key
    # The run's critics estimate Q at the first states; the exported actor has none.
    assert results[0]["q_min_estimate"] <= results[0]["q_estimate"]  # the min over two
    assert results[1]["q_estimate"] is None and results[1]["q_min_estimate"] is None
    r = run_cli("eval", str(run), "--episodes", "2")
    bias = results[0]["q_estimate"] - results[0]["discounted_return"]
    assert f"(bias {bias:+.1f})" in r.stdout, r.stdout
    spec = policy.with_suffix(".json")
    spec.unlink()
    assert "without its spec" in one_line(run_cli("eval", str(policy)))


def test_the_command_line_itself(tmp_path):
    # Fresh processes, as a user starts them: nothing their start prints gets past this.
    r = run_cli(fresh=True)
    assert r.returncode == 0 and "usage: td3lab" in r.stdout
    for command in ("train", "compare", "report", "eval", "record", "export", "presets"):
        assert command in r.stdout
    r = run_cli("--version", fresh=True)
    assert r.returncode == 0 and re.fullmatch(r"td3lab \S+\n", r.stdout)
    argv = ["train", "--set", "batchsize=64", "--out", str(tmp_path / "x")]
    err = one_line(run_cli(*argv, fresh=True))
    assert "unknown config key 'batchsize'; did you mean 'batch_size'?" in err
    env = {**os.environ, "COLUMNS": "80"}
    r = subprocess.run(
        [sys.executable, "-m", "td3lab", "train", "--help"],
        capture_output=True, text=True, env=env, cwd=ROOT,
    )  # fmt: skip
    assert r.returncode == 0
    assert "learning_starts" in r.stdout
    assert max(len(line) for line in r.stdout.splitlines()) <= 80

"""`td3lab compare`: planning, scheduling, skip/resume, and a real comparison reported on."""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from conftest import diverging_compare, run_cli

from td3lab.cli import main
from td3lab.config import from_dict, resolve
from td3lab.errors import UsageError
from td3lab.report.runs import group_runs, load_run
from td3lab.runfolder import layout
from td3lab.sweep import jobs as sweep_jobs
from td3lab.sweep import plan as compare
from td3lab.sweep import process, schedule
from td3lab.sweep.progress import Tally

# A stand-in for `td3lab train` that writes config.json and run.json the way the trainer
# does, records how it was called, and fails on request: the scheduling tests then take
# seconds, not minutes.
FAKE_TRAIN = textwrap.dedent(
    """
    import argparse, json, os, shutil, sys
    from pathlib import Path
    from td3lab.config import resolve

    p = argparse.ArgumentParser()
    for name in ("--algo", "--out", "--env", "--config", "--threads"):
        p.add_argument(name)
    p.add_argument("--resume", nargs="+")
    p.add_argument("--seed", type=int)
    p.add_argument("--total-steps", type=int)
    p.add_argument("--set", action="append", default=[])
    p.add_argument("--force", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args()
    with open(os.environ["FAKE_LOG"], "a") as f:
        call = {"argv": sys.argv[1:], "omp": os.environ.get("OMP_NUM_THREADS")}
        f.write(json.dumps(call) + "\\n")
    runs = []
    if a.resume and os.environ.get("FAKE_REFUSE"):
        sys.exit("td3lab train: refused to resume: " + os.environ["FAKE_REFUSE"])
    if a.resume:
        for folder in a.resume:
            out = Path(folder)
            cfg = json.loads((out / "config.json").read_text())
            if a.total_steps:  # extended
                cfg["total_steps"] = a.total_steps
                (out / "config.json").write_text(json.dumps(cfg))
            runs.append((out, cfg))
    else:
        out = Path(a.out)
        if out.is_dir() and any(out.iterdir()):
            if not a.force:
                sys.exit("run folder exists; use --force")
            shutil.rmtree(out)
        cfg = resolve(algo=a.algo, sets=a.set, env_id=a.env, seed=a.seed,
                      total_steps=a.total_steps).to_dict()
        out.mkdir(parents=True)
        (out / "config.json").write_text(json.dumps(cfg))
        runs.append((out, cfg))
    code = 0
    for out, cfg in runs:
        failed = os.environ.get("FAKE_FAIL") == cfg["algo"]
        stopped = os.environ.get("FAKE_STOP") == cfg["algo"]
        state = "running" if failed else "interrupted" if stopped else "finished"
        status = {"status": state, "algo": cfg["algo"], "seed": cfg["seed"],
                  "total_steps": cfg["total_steps"],
                  "steps_done": 0 if failed or stopped else cfg["total_steps"],
                  "population": [o.name for o, _ in runs] if len(runs) > 1 else None}
        (out / "run.json").write_text(json.dumps(status))
        code = "boom: fake failure" if failed else 130 if stopped else code
    sys.exit(code)
    """
)


@pytest.fixture
def fake(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    script = tmp_path / "fake_train.py"
    script.write_text(FAKE_TRAIN)
    log = tmp_path / "calls.jsonl"
    monkeypatch.setattr(process, "TRAIN_COMMAND", [sys.executable, str(script)])
    monkeypatch.setenv("FAKE_LOG", str(log))
    monkeypatch.delenv("FAKE_FAIL", raising=False)
    monkeypatch.delenv("FAKE_STOP", raising=False)
    monkeypatch.delenv("FAKE_REFUSE", raising=False)
    return log


def calls(log: Path) -> list[dict]:
    if not log.exists():
        return []
    return [json.loads(line) for line in log.read_text().splitlines()]


def run_compare(out: Path, *extra: str, population: str = "off") -> int:
    """The scheduling tests schedule runs one by one (`--population off`); the population
    tests below ask for populations."""
    return main(
        ["compare", "--algos", "ddpg,td3", "--seeds", "0,1", "--env", "Pendulum-v1",
         "--total-steps", "3000", "--out", str(out), "--population", population, *extra]
    )  # fmt: skip


def test_every_pair_runs_once_then_is_skipped(
    fake: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    monkeypatch.setenv("OMP_NUM_THREADS", "7")  # the workers' own limit must replace this
    out = tmp_path / "cmp"
    workers = 2 if schedule.cpu_cores() >= 2 else 1
    assert run_compare(out, "--workers", str(workers)) == 0
    printed = capsys.readouterr().out
    names = sorted(p.name for p in out.iterdir() if p.name != "logs")
    assert names == ["ddpg__seed0", "ddpg__seed1", "td3__seed0", "td3__seed1"]
    first = calls(fake)
    assert len(first) == 4
    threads = str(schedule.cpu_cores() // workers)
    for call in first:
        argv = call["argv"]
        assert "--no-progress" in argv and argv[argv.index("--threads") + 1] == threads
        assert call["omp"] == threads
    assert len(re.findall(r"^\[\d/4\] .*: finished \(3,000/3,000 steps\)", printed, re.M)) == 4
    assert "4 trained, 0 skipped" in printed

    assert run_compare(out, "--workers", str(workers)) == 0
    printed = capsys.readouterr().out
    assert len(calls(fake)) == 4  # nothing started again
    assert printed.count("already finished (3,000/3,000 steps), skipped") == 4
    assert "0 trained, 4 skipped" in printed


def planned_split(capsys) -> tuple[int, int]:
    """(workers, threads) from the plan line of a `compare`."""
    found = re.search(r"(\d+) worker\(s\) × (\d+) thread\(s\)", capsys.readouterr().out)
    assert found, "no plan line"
    return int(found[1]), int(found[2])


def test_workers_auto_is_one_training_per_core_that_fits(
    fake: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    """`--workers auto`: one 1-thread training per core, never more than the runs, fewer
    when memory holds fewer, one when the runs train on a GPU."""
    import torch

    from td3lab.train import memory, runinfo

    cores = schedule.cpu_cores()
    out = tmp_path / "cmp"
    monkeypatch.setattr(memory, "available_host", lambda: None)  # as if memory were ample
    assert run_compare(out, "--workers", "auto") == 0
    workers = min(4, cores)
    assert planned_split(capsys) == (workers, cores // workers)
    assert {c["argv"][c["argv"].index("--threads") + 1] for c in calls(fake)} == {
        str(cores // workers)
    }
    assert run_compare(out, "--workers", "auto") == 0
    assert "nothing to run" in capsys.readouterr().out
    assert (
        run_compare(tmp_path / "t", "--workers", "auto", "--threads", str(cores), "--dry-run") == 0
    )
    assert planned_split(capsys) == (1, cores)

    cfg = resolve(algo="td3", env_id="Pendulum-v1")
    one = memory.need(cfg, 3, 1).host(torch.device("cpu")) + memory.PROCESS
    monkeypatch.setattr(memory, "available_host", lambda: one + one // 2)
    assert run_compare(tmp_path / "m", "--workers", "auto", "--dry-run") == 0
    assert planned_split(capsys) == (1, cores)
    monkeypatch.setattr(memory, "available_host", lambda: None)
    monkeypatch.setattr(runinfo, "resolve_device", lambda device: torch.device("cuda"))
    monkeypatch.setattr(torch.cuda, "mem_get_info", lambda device=None: (80 * 2**30, 80 * 2**30))
    assert run_compare(tmp_path / "g", "--workers", "auto", "--dry-run") == 0
    assert planned_split(capsys)[0] == 1


@pytest.mark.parametrize("population", ["off", "auto"])
def test_runs_train_seed_by_seed(
    fake: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, population: str
) -> None:
    """Every preset's seed 0 before any seed 1: a comparison stopped part-way still has
    every preset to compare (`auto` where populations do not pay, as on a CPU without
    bfloat16 units). Within a seed the dearer preset starts first: td3's two critics."""
    monkeypatch.setattr(sweep_jobs, "population_pays", lambda cfg: False)
    assert run_compare(tmp_path / "cmp", "--workers", "1", population=population) == 0
    order = [(c["argv"][c["argv"].index("--algo") + 1], c["argv"][c["argv"].index("--seed") + 1])
             for c in calls(fake)]  # fmt: skip
    assert order == [("td3", "0"), ("ddpg", "0"), ("td3", "1"), ("ddpg", "1")]


def test_within_a_seed_the_most_work_left_starts_first(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The slowest trainings start early, so that the sweep does not end with one long run
    beside idle workers; a run nearly done goes after a fresh one of a cheaper preset."""
    args = argparse.Namespace(
        algos="ddpg,td3-3c,td3-new-layers", seeds="0,1", grid=[], sets=[], env_id="Pendulum-v1",
        out=str(tmp_path / "cmp"), total_steps=3000, config=None, device=None,
        population="off", max_population=None,
    )  # fmt: skip
    runs = compare.plan(args)
    cost = {p.algo: schedule.step_cost(from_dict(p.config), 3, 1) for p in runs}
    assert cost["td3-new-layers"] > cost["td3-3c"] > cost["ddpg"]
    names = lambda jobs: [job[0].folder.name for job in jobs]  # noqa: E731
    assert names(sweep_jobs.populations(runs, args)) == [
        "td3-new-layers__seed0", "td3-3c__seed0", "ddpg__seed0",
        "td3-new-layers__seed1", "td3-3c__seed1", "ddpg__seed1",
    ]  # fmt: skip
    ckpts = layout.checkpoint_dir(tmp_path / "cmp" / "td3-new-layers__seed1")
    ckpts.mkdir(parents=True)
    (ckpts / layout.checkpoint_name(2900)).write_bytes(b"")
    assert names(sweep_jobs.populations(runs, args))[3:] == [
        "td3-3c__seed1",
        "ddpg__seed1",
        "td3-new-layers__seed1",
    ]

    # A Ray driver makes no environment, and one that fails to be made refuses nothing:
    # both order by the layers alone.
    def broken(env_id: str) -> tuple[int, int]:
        raise RuntimeError(f"{env_id}: the simulator did not start")

    monkeypatch.setattr(schedule, "env_dims", broken)
    for local in (True, False):
        assert names(sweep_jobs.populations(runs, args, local=local))[:3] == [
            "td3-new-layers__seed0", "td3-3c__seed0", "ddpg__seed0"
        ]  # fmt: skip


def test_a_dry_run_lists_the_runs_in_the_order_they_start(
    fake: Path, tmp_path: Path, capsys
) -> None:
    out = tmp_path / "cmp"
    assert run_compare(out, "--dry-run") == 0
    listed = re.findall(r"^  (\d+)\. (\S+ seed \d): new -> ", capsys.readouterr().out, re.M)
    assert not out.exists() and not calls(fake)  # a dry run starts and writes nothing
    assert run_compare(out, "--workers", "1") == 0
    started = [f"{c['argv'][c['argv'].index('--algo') + 1]} seed "
               f"{c['argv'][c['argv'].index('--seed') + 1]}" for c in calls(fake)]  # fmt: skip
    assert listed == [(str(i), label) for i, label in enumerate(started, 1)]

    status_file = out / "td3__seed1" / "run.json"
    status = json.loads(status_file.read_text())
    status.update(status="interrupted", steps_done=1300, steps_per_s=0.5)
    status_file.write_text(json.dumps(status))
    ckpts = layout.checkpoint_dir(out / "td3__seed1")
    ckpts.mkdir(parents=True, exist_ok=True)
    (ckpts / layout.checkpoint_name(1200)).write_bytes(b"")
    capsys.readouterr()
    assert run_compare(out, "--dry-run") == 0
    lines = capsys.readouterr().out.splitlines()[1:]
    assert [line.split(":")[0].strip() for line in lines] == [
        "ddpg seed 0", "td3 seed 0", "ddpg seed 1", "1. td3 seed 1"
    ]  # fmt: skip
    assert lines[0].endswith(f"finished -> {out / 'ddpg__seed0'}")
    assert (
        lines[3]
        == "  1. td3 seed 1: unfinished, resumes at 1,200/3,000 steps, 60 min 00 s left at its "
        f"0.5 steps/s so far -> {out / 'td3__seed1'}"
    )  # 1,800 steps at its own rate

    # With evaluations past learning_starts, the rate is that of its last 10 intervals: the
    # random steps (400 in 9 s) and an older interval (50 steps in 100 s) don't count
    start = json.loads((out / "td3__seed1" / "config.json").read_text())["learning_starts"]
    steps_and_wall = [
        (start - 400, 1),
        (start, 10),
        *((start + 50 * i, 10 + 100 + 10 * i) for i in range(1, 13)),
    ]
    header = layout.LOGS["evals"]
    rows = [",".join(header)] + [
        ",".join(
            str(step) if k == "step" else str(wall) if k == "wall_time" else "0" for k in header
        )
        for step, wall in steps_and_wall
    ]
    layout.log_path(out / "td3__seed1", "evals").write_text("\n".join(rows) + "\n")
    # the last 11 evaluations: 500 steps in 100 s, 5 steps/s; 1,800 steps left: 6 min
    assert layout.recent_rate(out / "td3__seed1") == (5.0, 500)
    capsys.readouterr()
    assert run_compare(out, "--dry-run") == 0
    line = capsys.readouterr().out.splitlines()[4]
    assert "6 min 00 s left at its 5.0 steps/s over its last 500 steps ->" in line, line


def test_unfinished_run_is_resumed(fake: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "cmp"
    assert run_compare(out) == 0
    status_file = out / "td3__seed1" / "run.json"
    status = json.loads(status_file.read_text())
    status.update(status="interrupted", steps_done=1200)
    status_file.write_text(json.dumps(status))
    assert run_compare(out) == 0
    (call,) = calls(fake)[4:]
    assert call["argv"][:2] == ["--resume", str(out / "td3__seed1")]
    assert "--no-progress" in call["argv"] and "--threads" in call["argv"]
    assert "3 skipped" in capsys.readouterr().out


def test_failed_run_is_reported_and_sets_the_exit_code(
    fake: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    monkeypatch.setenv("FAKE_FAIL", "td3")
    assert run_compare(tmp_path / "cmp") == 1
    printed = capsys.readouterr().out
    assert printed.count("FAILED") == 2 and "boom: fake failure" in printed
    assert "2 trained, 0 skipped (already finished), 0 stopped, 2 failed" in printed
    assert (tmp_path / "cmp" / "logs" / "td3__seed0.log").is_file()


def test_grid_crosses_values_with_presets_and_seeds(fake: Path, tmp_path: Path) -> None:
    out = tmp_path / "grid"
    rc = main(
        ["compare", "--algos", "td3", "--seeds", "0,1", "--env", "Pendulum-v1",
         "--total-steps", "1000", "--out", str(out), "--grid", "actor_lr=0.001,0.0003",
         "--grid", "network.hidden=[16,16],[32,32]"]
    )  # fmt: skip
    assert rc == 0
    folders = sorted(p for p in out.iterdir() if p.name != "logs")
    assert len(folders) == 8
    assert out / "td3__actor_lr=0.0003__network.hidden=16-16__seed1" in folders
    runs = [load_run(p) for p in folders]
    cfg = next(r.config for r in runs if r.path.name.startswith("td3__actor_lr=0.0003__ne"))
    assert cfg["actor_lr"] == 0.0003
    # The report groups them back by the same values, seeds together.
    groups = group_runs(runs)
    assert len(groups) == 4 and all(g.seeds == [0, 1] for g in groups)
    assert {g.label for g in groups} >= {"td3 (actor_lr=0.0003, network.hidden=[16,16])"}


def test_run_stopped_by_a_signal_is_not_a_failure(
    fake: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    monkeypatch.setenv("FAKE_STOP", "ddpg")
    assert run_compare(tmp_path / "cmp") == 1
    printed = capsys.readouterr().out
    assert printed.count("stopped by a signal at 0/3,000 steps") == 2
    assert "2 stopped, 0 failed" in printed and "rerun the same command" in printed


@pytest.mark.parametrize(
    "exit_text, verdict",
    [("exit 130", "stopped"), ("exit 143", "stopped"), ("exit -15", "stopped"),
     ("cancelled", "stopped"), ("exit -9", "failed"), ("exit -11", "failed"),
     ("exit 1", "failed"), ("task failed", "failed"), ("lost", "failed")],
)  # fmt: skip
def test_an_interrupted_run_json_is_a_stop_only_after_a_stopping_exit(
    tmp_path: Path, exit_text: str, verdict: str
) -> None:
    """SIGINT/SIGTERM (the training's own exit, or death by them) and a Ray cancel stop a
    run; a SIGKILL, a crash or an error fails it, whatever an earlier stop left in run.json."""
    folder = tmp_path / "td3__seed0"
    folder.mkdir()
    (folder / "run.json").write_text(json.dumps({"status": "interrupted", "steps_done": 500}))
    p = compare.Planned("td3", 0, [], folder, {"total_steps": 1000})
    tally = Tally([p], tmp_path)
    tally.say = lambda text: None
    tally.ended(p, False, "1 s", "the last line of the log", exit_text)
    assert tally.results[verdict] == [p]


def test_failed_resume_of_a_stopped_run_is_a_failure_not_a_stop(
    fake: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    # run.json still says "interrupted" from the first stop: the failed resume is not one.
    monkeypatch.setenv("FAKE_STOP", "ddpg")
    assert run_compare(tmp_path / "cmp") == 1
    capsys.readouterr()
    monkeypatch.delenv("FAKE_STOP")
    monkeypatch.setenv("FAKE_REFUSE", "damaged checkpoint")
    assert run_compare(tmp_path / "cmp") == 1
    printed = capsys.readouterr().out
    assert printed.count("FAILED (exit 1, interrupted, 0/3,000 steps)") == 2, printed
    assert "refused to resume: damaged checkpoint" in printed
    assert "0 stopped, 2 failed" in printed and "stopped by a signal" not in printed


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--algos", "ddpg,sac"], "unknown preset(s) sac"),
        (["--algos", "ddpg", "--workers", "999"], "exceeds the"),
        (["--algos", "ddpg", "--workers", "1", "--threads", "999"], "exceeds the"),
        (["--algos", "ddpg", "--workers", "auto", "--threads", "999"], "--threads 999 exceeds"),
        (["--algos", "ddpg", "--workers", "two"], "expects a number or auto, not 'two'"),
        (["--algos", "ddpg", "--grid", "actor_lr"], "--grid expects FIELD=v1,v2"),
        (["--algos", "ddpg", "--grid", "seed=1,2"], "use --seeds"),
        (["--algos", "ddpg", "--set", "no_such_field=1"], "unknown config key"),
        (["--algos", "ddpg", "--seeds", "a,b"], "--seeds expects"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(fake, tmp_path, capsys, extra, message) -> None:
    assert main(["compare", "--out", str(tmp_path / "x"), *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith("td3lab: error: ") and err.count("\n") == 1 and message in err
    assert calls(fake) == []


def test_existing_run_with_another_config_is_refused(fake: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "cmp"
    assert run_compare(out) == 0
    capsys.readouterr()
    rc = main(
        ["compare", "--algos", "ddpg", "--seeds", "0", "--env", "Pendulum-v1",
         "--total-steps", "3000", "--set", "batch_size=64", "--out", str(out)]
    )  # fmt: skip
    assert rc == 2
    err = capsys.readouterr().err
    assert "batch_size=256" in err and err.count("\n") == 1


def test_second_compare_on_the_same_folder_is_refused(fake: Path, tmp_path: Path, capsys) -> None:
    fcntl = pytest.importorskip("fcntl")
    out = tmp_path / "cmp"
    layout.sweep_logs(out).mkdir(parents=True)
    with open(layout.sweep_logs(out) / layout.SWEEP_LOCK, "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert run_compare(out) == 2
    assert "another td3lab compare is running" in capsys.readouterr().err
    assert calls(fake) == []


def test_a_planted_lock_link_is_refused_and_its_target_kept(
    fake: Path, tmp_path: Path, capsys
) -> None:
    out = tmp_path / "cmp"
    layout.sweep_logs(out).mkdir(parents=True)
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    (layout.sweep_logs(out) / layout.SWEEP_LOCK).symlink_to(victim)
    assert run_compare(out) == 2
    err = capsys.readouterr().err
    (line,) = [x for x in err.splitlines() if "error" in x]
    assert "is a symbolic link; a lock file is never one" in line, err
    assert victim.read_text() == "keep me"
    assert calls(fake) == []


def test_value_lists_and_seed_ranges() -> None:
    assert compare.split_values("[64,64],[128, 128]") == ["[64,64]", "[128, 128]"]
    assert compare.split_values('"a,b",c') == ['"a,b"', "c"]
    assert compare.parse_seeds("0-2,5") == [0, 1, 2, 5]
    with pytest.raises(UsageError, match="range '2-0' runs backwards"):
        compare.parse_seeds("2-0")
    for huge in ("0-100000000000", ",".join(map(str, range(10_001)))):
        with pytest.raises(UsageError, match="names more than 10,000 seeds"):
            compare.parse_seeds(huge)
    assert compare.folder_name("td3", [("network.hidden", "[64,64]")], 3) == (
        "td3__network.hidden=64-64__seed3"
    )


# ---------------------------------------------------------------------------- real runs


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR", path
    return struct.unpack(">II", data[16:24])


@pytest.mark.slow
def test_real_comparison_then_report(tmp_path: Path) -> None:
    """Two presets × two seeds on Pendulum-v1, a thousand steps each, then the report."""
    out = tmp_path / "paper"
    # Eager fp32 (a compile would cost each tiny run more than it trains): this tests compare
    # and report, not the speed modes.
    cmd = [
        "compare", "--algos", "ddpg,td3", "--seeds", "0,1",
        "--env", "Pendulum-v1", "--total-steps", "1000", "--out", str(out),
        "--workers", str(min(2, schedule.cpu_cores())),
        "--set", "network.hidden=[32,32]", "--set", "learning_starts=500",
        "--set", "eval_every=500", "--set", "eval_episodes=2", "--set", "batch_size=64",
        "--set", "log_every=100", "--set", "compile=false", "--set", "precision=fp32",
    ]  # fmt: skip
    r = run_cli(*cmd)  # in this process; the trainings are processes of their own
    assert r.returncode == 0, r.stdout + r.stderr
    assert len(re.findall(r"^\[\d/4\] (ddpg|td3) seed [01]: finished", r.stdout, re.M)) == 4

    r = run_cli("report", str(out))
    assert r.returncode == 0, r.stderr
    report = out / "report"
    md = (report / "report.md").read_text()
    page = (report / "report.html").read_text()
    images = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert {"training_ddpg.png", "training_td3.png", "compare_steps.png", "compare_time.png",
            "overestimation.png", "critic_disagreement.png"} <= set(images)  # fmt: skip
    for name in images:
        path = report / name
        assert path.is_file() and path.stat().st_size > 10_000, name
        width, height = png_size(path)
        assert 400 <= width <= 3000 and 250 <= height <= 3000, (name, width, height)
    # The HTML stands alone: every image inline, no reference to any other file.
    refs = re.findall(r"""(?:src|href)\s*=\s*["']([^"']*)["']""", page)
    assert refs and all(ref.startswith("data:image/png;base64,") for ref in refs)
    assert len(refs) == len(images)
    assert "| ddpg | 2 |" in md and "| td3 | 2 |" in md
    assert "unfinished" not in md

    # Rerunning skips all four, without starting a training.
    started = time.monotonic()
    r = run_cli(*cmd)
    assert r.returncode == 0 and "0 trained, 4 skipped" in r.stdout
    assert time.monotonic() - started < 60  # a training would take minutes


# ---------------------------------------------------------------- populations
def test_populations_group_the_runs_that_share_a_shape(fake: Path, tmp_path: Path, capsys) -> None:
    """By default ddpg's seeds form one population and td3's another: one `train --resume`
    of all a population's folders each, every new folder holding its own config first."""
    out = tmp_path / "cmp"
    assert run_compare(out, population="on") == 0
    printed = capsys.readouterr().out
    assert "populations: 2 job(s) of 2, 2 run(s)" in printed
    jobs = [c["argv"] for c in calls(fake)]
    assert len(jobs) == 2
    for algo, argv in zip(("td3", "ddpg"), jobs, strict=True):  # the dearer one first
        folders = [str(out / f"{algo}__seed{s}") for s in (0, 1)]
        assert argv[: 1 + len(folders)] == ["--resume", *folders]
        for seed, folder in enumerate(folders):
            assert json.loads((Path(folder) / "config.json").read_text())["seed"] == seed
    assert "4 trained, 0 skipped" in printed
    assert (out / "logs" / "ddpg__seed0+1.log").exists()
    assert run_compare(out, population="on") == 0
    assert len(calls(fake)) == 2  # finished: nothing starts again


def test_only_per_agent_fields_may_differ_within_a_population(fake: Path, tmp_path: Path) -> None:
    out = tmp_path / "cmp"
    code = main(
        ["compare", "--algos", "td3", "--seeds", "0,1", "--env", "Pendulum-v1",
         "--total-steps", "3000", "--out", str(out), "--population", "on",
         "--grid", "actor_lr=0.001,0.0003",
         "--grid", "batch_size=64,128"]
    )  # fmt: skip
    assert code == 0
    jobs = sorted(
        sorted(Path(f).name for f in c["argv"][1 : c["argv"].index("--env")]) for c in calls(fake)
    )
    # actor_lr is per agent, batch_size is not: one population per batch size
    assert jobs == [
        [f"td3__actor_lr=0.0003__batch_size={b}__seed{s}" for s in (0, 1)]
        + [f"td3__actor_lr=0.001__batch_size={b}__seed{s}" for s in (0, 1)]
        for b in (128, 64)
    ]


def test_max_population_splits_evenly_and_off_trains_each_run_alone(
    fake: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from td3lab.config import resolve

    def sizes(out: Path, *extra: str) -> list[int]:
        before = len(calls(fake))
        code = main(
            ["compare", "--algos", "td3", "--seeds", "0-4", "--env", "Pendulum-v1",
             "--total-steps", "3000", "--out", str(out), *extra]
        )  # fmt: skip
        assert code == 0
        argvs = [c["argv"] for c in calls(fake)[before:]]
        return [a.index("--env") - 1 if a[0] == "--resume" else 1 for a in argvs]

    assert sizes(tmp_path / "a", "--population", "on", "--max-population", "2") == [2, 2, 1]
    assert sizes(tmp_path / "b", "--population", "on") == [5]
    assert sizes(tmp_path / "c", "--population", "off") == [1] * 5
    # auto: on a GPU only (docs/speed.md): no CPU has measured faster, bf16 units included
    pays = sweep_jobs.population_pays(resolve(algo="td3", env_id="Pendulum-v1"))
    assert sizes(tmp_path / "d") == ([5] if pays else [1] * 5)
    from td3lab.algo import fast

    monkeypatch.setattr(fast, "native_bf16", lambda device: True)
    for precision in ("auto", "bf16"):
        cfg = resolve(algo="td3", env_id="Pendulum-v1", sets=[f"precision={precision}"])
        assert not sweep_jobs.population_pays(cfg)
    cuda = resolve(algo="td3", env_id="Pendulum-v1", sets=["device=cuda"])
    assert sweep_jobs.population_pays(cuda)


@pytest.mark.parametrize("extra", [[], ["--dry-run"], ["--population", "on"]])
def test_a_run_that_does_not_fit_alone_is_refused_before_anything_starts(
    fake: Path, tmp_path: Path, capsys, extra
) -> None:
    out = tmp_path / "cmp"
    argv = ["compare", "--algos", "td3", "--seeds", "0,1", "--env", "Pendulum-v1",
            "--total-steps", "3000", "--out", str(out), "--set", "buffer_size=900000000",
            *extra]  # fmt: skip
    assert main(argv) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "td3__seed0: this config needs about" in line, line
    assert not out.exists() and not calls(fake)


def test_a_population_that_does_not_fit_is_refused_before_anything_starts(
    fake: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    import torch

    from td3lab.config import resolve
    from td3lab.train import memory

    monkeypatch.setattr(memory, "available_host", lambda: 2 * 2**30)  # 2 GiB
    out = tmp_path / "cmp"
    argv = ["compare", "--algos", "td3", "--seeds", "0-9", "--env", "BipedalWalker-v3",
            "--total-steps", "3000", "--out", str(out), "--population", "on"]  # fmt: skip
    assert main([*argv, "--max-population", "10"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("td3lab: error: a population of 10 runs of this config needs about")
    fits = int(re.search(r"--max-population (\d+) would fit", line).group(1))
    assert not out.exists() and not calls(fake)
    cfg = resolve(algo="td3")
    memory.check_fits(cfg, 24, 4, torch.device("cpu"), agents=fits)
    with pytest.raises(UsageError):
        memory.check_fits(cfg, 24, 4, torch.device("cpu"), agents=fits + 1)
    # Without --max-population, the runs are split into even populations that fit.
    assert 1 < fits < 10
    assert main(argv) == 0
    sizes = [c["argv"].index("--env") - 1 for c in calls(fake)]
    assert sum(sizes) == 10 and max(sizes) <= fits and max(sizes) - min(sizes) <= 1


def test_a_started_population_is_formed_again_as_it_was(fake: Path, tmp_path: Path) -> None:
    """Runs that trained as populations of 2 resume as those populations, whatever this
    command's --max-population; a run that went on alone stays alone."""
    out = tmp_path / "cmp"
    argv = ["compare", "--algos", "td3", "--seeds", "0-3", "--env", "Pendulum-v1",
            "--total-steps", "3000", "--out", str(out), "--population", "on"]  # fmt: skip
    assert main([*argv, "--max-population", "2"]) == 0
    first = [c["argv"][1:3] for c in calls(fake)]
    assert len(first) == 2
    for seed in range(4):
        status_file = out / f"td3__seed{seed}" / "run.json"
        status = json.loads(status_file.read_text())
        status.update(status="interrupted", steps_done=1000)
        if seed == 3:
            status["population"] = None  # continued alone by `train --resume` meanwhile
        status_file.write_text(json.dumps(status))
    assert main(argv) == 0
    again = [c["argv"] for c in calls(fake)[2:]]
    assert sorted(a[1:3] if len(a) > 2 and a[2].startswith(str(out)) else a[1:2]
                  for a in again) == sorted([first[0], [first[1][0]], [first[1][1]]])  # fmt: skip


def test_a_diverging_run_is_reported_and_the_others_train_on(tmp_path: Path, capsys) -> None:
    """Real trainings, one with a critic learning rate of 1e12: compare reports it as
    DIVERGED with its reason, trains the other to the end and exits 1; a rerun neither
    retrains it nor counts it as done, and its dry run says so."""
    out = tmp_path / "cmp"
    argv = diverging_compare(out, "off")
    diverging, healthy = out / "td3__critic_lr=1e12__seed0", out / "td3__critic_lr=3e-4__seed0"
    assert main(argv) == 1
    text = capsys.readouterr().out
    assert re.search(r"td3 \(critic_lr=1e12\) seed 0: DIVERGED after .*: .* at step [\d,]+; "
                     r"the last finite checkpoint is step 200", text), text  # fmt: skip
    assert "td3 (critic_lr=3e-4) seed 0: finished (600/600 steps)" in text, text
    assert "1 trained, 0 skipped (already finished), 0 stopped, 0 failed, 1 diverged" in text
    assert layout.read_status(diverging).state == "diverged"
    assert layout.read_status(healthy).finished(600)
    trained = layout.read_status(diverging).get("wall_time")
    assert main([*argv, "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert "1 finished, 0 unfinished, 0 new, 1 diverged (skipped); nothing to run" in text, text
    assert "td3 (critic_lr=1e12) seed 0: DIVERGED earlier (" in text, text
    assert "resume it from its last finite checkpoint" in text, text
    for path in layout.list_checkpoints(diverging):  # with none, nothing to resume from
        shutil.copy(path, tmp_path / path.name)
        path.unlink()
    assert main([*argv, "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert "it has no checkpoint to resume from" in text and "--resume" not in text, text
    for path in tmp_path.glob("step-*"):
        shutil.move(path, layout.checkpoint_dir(diverging) / path.name)
    assert main(argv) == 1
    text = capsys.readouterr().out
    assert "0 trained, 1 skipped (already finished), 0 stopped, 0 failed, 1 diverged" in text
    assert layout.read_status(diverging).get("wall_time") == trained  # not trained again


@pytest.mark.parametrize(
    "grid, spellings",
    [
        ("actor_lr=1e-3,0.001", "1e-3 and 0.001"),
        ("network.hidden=[64,64],[64, 64]", "[64,64] and [64, 64]"),
    ],
)
def test_two_spellings_of_one_grid_value_are_refused(
    fake: Path, tmp_path: Path, capsys, grid: str, spellings: str
) -> None:
    """`1e-3` and `0.001` resolve to one config: refused with one line naming both
    spellings, before any folder is made, rather than training the same run twice."""
    out = tmp_path / "sweep"
    assert run_compare(out, "--grid", grid) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{spellings} are the same value" in err, err
    assert not out.exists() and calls(fake) == []


def _children(pid: int) -> list[int]:
    """The processes whose parent is `pid`, read from /proc."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[1]) == pid and fields[0] not in "ZX":
            found.append(int(stat.parent.name))
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")  # a zombie has died, its reaper not yet come


def test_a_killed_compare_takes_its_training_with_it(tmp_path: Path) -> None:
    """SIGKILL of compare while its child trains: the child dies with it (it would go on as
    an orphan, holding the run's lock), and the same command run again resumes the run
    from its checkpoint and finishes it."""
    import os
    import signal

    out = tmp_path / "cmp"
    argv = [sys.executable, "-m", "td3lab", "compare", "--algos", "td3", "--seeds", "0",
            "--env", "Pendulum-v1", "--total-steps", "3000", "--population", "off",
            "--threads", "1", "--out", str(out), "--progress-every", "0"]  # fmt: skip
    # Random actions, fast, to a checkpoint at 2,000; then 1,000 updates left to train.
    for item in ("learning_starts=2000", "checkpoint_every=2000", "network.hidden=[32,32]",
                 "compile=false", "precision=fp32", "buffer_size=5000", "batch_size=32",
                 "eval_every=3000", "eval_episodes=1"):  # fmt: skip
        argv += ["--set", item]
    run = out / "td3__seed0"
    compare = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    children: list[int] = []
    try:
        deadline = time.monotonic() + 240
        while not layout.list_checkpoints(run):
            assert compare.poll() is None and time.monotonic() < deadline, compare.returncode
            time.sleep(0.05)
        children = _children(compare.pid)
        assert len(children) == 1, children
        compare.kill()
        compare.wait()
        gone = time.monotonic() + 5
        while _alive(children[0]) and time.monotonic() < gone:
            time.sleep(0.05)
        assert not _alive(children[0]), "the training outlived its compare"
        assert not layout.read_status(run).finished(3000)
    finally:
        if compare.poll() is None:
            compare.kill()
            compare.wait()
        for pid in children:  # only where the test fails: the orphan it started
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
    r = run_cli(*argv[3:])  # the same command, here in this process
    assert r.returncode == 0, r.stdout + r.stderr
    assert "finished (3,000/3,000 steps)" in r.stdout, r.stdout
    assert layout.read_status(run).finished(3000)
    log = layout.sweep_log(out, run.name).read_text()
    assert "being trained by another process" not in log
    assert "resuming" in log and "at step 2000" in log, log[-2000:]


def test_finished_runs_asked_for_more_steps_are_extended(
    fake: Path, tmp_path: Path, capsys
) -> None:
    """A folder of runs finished at 3,000 steps, compared again with --total-steps 5000:
    compare says first that it extends them, --dry-run says so too and changes nothing,
    and each run is resumed with `--total-steps 5000`; fewer steps than a folder's are
    refused in one line."""
    out = tmp_path / "cmp"
    assert run_compare(out) == 0
    capsys.readouterr()
    before = {p: p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}
    argv = ["compare", "--algos", "ddpg,td3", "--seeds", "0,1", "--env", "Pendulum-v1",
            "--total-steps", "5000", "--out", str(out), "--population", "off"]  # fmt: skip

    assert main([*argv, "--dry-run"]) == 0
    printed = capsys.readouterr().out
    assert "extends 4 runs from 3,000 to 5,000 steps" in printed.splitlines()[0]
    assert printed.count(", extends from 3,000 -> ") == 4
    assert {p: p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()} == before
    assert len(calls(fake)) == 4

    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "extends 4 runs from 3,000 to 5,000 steps" in printed.splitlines()[0]
    resumed = calls(fake)[4:]
    assert sorted(c["argv"][1] for c in resumed) == sorted(
        str(out / name) for name in ("ddpg__seed0", "ddpg__seed1", "td3__seed0", "td3__seed1")
    )
    for call in resumed:
        assert call["argv"][0] == "--resume"
        assert call["argv"][call["argv"].index("--total-steps") + 1] == "5000"
    assert "4 trained, 0 skipped" in printed
    assert all(layout.read_status(out / n).finished(5000) for n in ("ddpg__seed0", "td3__seed1"))

    argv[argv.index("5000")] = "4000"
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "total_steps=5000" in err and "only be extended" in err and err.count("\n") == 1


def test_a_training_imports_the_td3lab_that_started_it(monkeypatch) -> None:
    """A compare run from a source tree starts its trainings on that tree's td3lab: the
    child's PYTHONPATH begins with the folder that holds the package."""
    import td3lab
    from td3lab.sweep.process import child_env

    monkeypatch.delenv("PYTHONPATH", raising=False)
    first = Path(child_env(1)["PYTHONPATH"].split(os.pathsep)[0])
    assert first / "td3lab" == Path(td3lab.__file__).resolve().parent


def test_the_header_says_how_progress_will_show(monkeypatch):
    """A bar on a terminal, a block of lines every N s in a log, or nothing with 0."""
    from td3lab.sweep.local import progress_shown

    monkeypatch.setattr(sys.stdout, "isatty", lambda: False)
    assert progress_shown(60.0) == "progress every 60 s"
    assert progress_shown(0.0) == "no progress lines"
    monkeypatch.setattr(sys.stdout, "isatty", lambda: True)
    assert progress_shown(60.0) == "a progress bar below"
    assert progress_shown(0.0) == "no progress lines"


def test_a_stop_counts_the_runs_that_finished_during_it_as_finished(
    fake: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    """Ctrl-C of compare while its trainings end: a run that finished before it stopped is
    said to have finished, not to have been stopped (its rerun skips it)."""
    from td3lab.sweep import local

    def interrupt_once_ended(self) -> None:
        for proc in self.running:
            proc.wait()  # every training finished, not yet judged
        raise KeyboardInterrupt

    monkeypatch.setattr(local.Pool, "_reap", interrupt_once_ended)
    monkeypatch.setenv("FAKE_STOP", "td3")
    out = tmp_path / "cmp"
    assert run_compare(out, "--workers", "2") == 130
    err = capsys.readouterr().err
    assert "interrupted; 1 run(s) stopped, 1 finished meanwhile." in err, err


def test_the_stop_text_counts_finished_and_stopped_runs(tmp_path: Path) -> None:
    """Both backends' last line after a Ctrl-C: the runs training when it came that did not
    finish, and those that did meanwhile (read from their run.json)."""
    from td3lab.sweep.plan import Planned
    from td3lab.sweep.progress import stopped_text

    runs = []
    for i, state in enumerate(("finished", "interrupted", "running")):
        folder = tmp_path / f"r{i}"
        folder.mkdir()
        (folder / "run.json").write_text(json.dumps({"status": state, "steps_done": 3000}))
        runs.append(Planned("td3", i, [], folder, {"total_steps": 3000}, "unfinished"))
    assert stopped_text(runs) == "2 run(s) stopped, 1 finished meanwhile"
    assert stopped_text(runs[1:]) == "2 run(s) stopped"


def test_a_second_signal_while_compare_stops_its_trainings_does_not_cut_the_stop_short() -> None:
    """A stop sent twice (Ctrl-C pressed again, a script's SIGTERM repeated) while compare
    waits for its trainings to checkpoint: compare waits on, since its end would kill them."""
    import signal

    from td3lab.sweep import local

    class CutShort(Exception):
        pass

    def cut_short(signum, frame) -> None:
        raise CutShort(signal.Signals(signum).name)

    class Training:  # a training that takes its time to stop
        def __init__(self) -> None:
            self.signals: list[int] = []
            self.stopped = False

        def poll(self) -> int | None:
            return 130 if self.stopped else None

        def send_signal(self, sig: int) -> None:
            self.signals.append(sig)

        def wait(self, timeout: float | None = None) -> int:
            os.kill(os.getpid(), signal.SIGTERM)
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.1)  # where a handler would run
            self.stopped = True
            return 130

        def kill(self) -> None:
            raise AssertionError("killed")

    previous = {s: signal.signal(s, cut_short) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        training = Training()
        local._stop({training: None})
        assert training.stopped and training.signals == [signal.SIGINT]
        assert signal.getsignal(signal.SIGTERM) is cut_short  # the handlers come back
        assert signal.getsignal(signal.SIGINT) is cut_short
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)

import csv
import json

import pytest
from conftest import SMALL, run_cli

from td3lab.config import PRESETS
from td3lab.runfolder.layout import LOGS


def header(path):
    with open(path) as f:
        return next(csv.reader(f))


@pytest.mark.parametrize("preset", list(PRESETS))
def test_every_preset_trains_on_bipedal_walker(tmp_path, preset):
    out = tmp_path / preset
    r = run_cli(
        "train",
        "--algo",
        preset,
        "--env",
        "BipedalWalker-v3",
        "--seed",
        "0",
        "--total-steps",
        "300",
        "--out",
        str(out),
        *SMALL,
        "--set",
        "eval_every=150",
        "--set",
        "eval_episodes=1",
    )
    assert r.returncode == 0, r.stderr
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["algo"] == preset and cfg["total_steps"] == 300
    assert cfg["network"]["hidden"] == [32, 32]
    assert header(out / "episodes.csv") == LOGS["episodes"]
    assert header(out / "evals.csv") == LOGS["evals"]
    assert header(out / "train.csv") == LOGS["train"]
    with open(out / "evals.csv") as f:
        evals = list(csv.DictReader(f))
    assert [int(e["step"]) for e in evals] == [150, 300]
    status = json.loads((out / "run.json").read_text())
    assert status["status"] == "finished" and status["steps_done"] == 300
    # An update per step from step 100 on (201), or with policy checkpoints one per step
    # of the episodes that ended since training started (td7).
    updates = status["updates_done"]
    assert updates == 201 if not cfg["policy_checkpoints"] else 0 < updates < 201
    with open(out / "train.csv") as f:
        train = list(csv.DictReader(f))
    assert len(train) == updates // 50  # a row every 50 updates
    assert (train[0]["critic_disagreement"] == "") == (cfg["n_critics"] == 1)
    assert any((out / "tb").iterdir())


BAD = [
    (["--env", "NoSuchEnv-v0"], "unknown environment"),
    (["--env", "CartPole-v1"], "Discrete"),
    (["--algo", "td4"], "unknown preset"),
    (["--set", "no_such_key=1"], "unknown config key"),
    (["--set", "n_critics=0"], "n_critics"),
    (["--set", "target_critics=3"], "target_critics must be at most n_critics (2)"),
    (["--set", "target_critics=0"], "target_critics must be at least 1"),
    (["--set", "target_critics=-1"], "target_critics must be at least 1"),
    (["--set", "actor_lr=-0.001"], "actor_lr"),
    (["--set", "batch_size=2000", "--set", "buffer_size=1000"], "batch_size"),
    (["--set", "tau=0"], "tau"),
    (["--set", "tau=1.01"], "tau"),
    (["--config", "does-not-exist.toml"], "not found"),
    (["--threads", "0"], "threads"),
]


@pytest.mark.parametrize("args,fragment", BAD)
def test_bad_input_is_one_line_exit_2_and_no_folder(tmp_path, args, fragment):
    out = tmp_path / "run"
    r = run_cli("train", "--env", "Pendulum-v1", *args, "--out", str(out), cwd=tmp_path)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert fragment in lines[0]
    assert "Traceback" not in r.stderr
    assert not out.exists()


def test_existing_run_folder_is_kept_without_force(tmp_path, small_args):
    out = tmp_path / "run"
    out.mkdir()
    (out / "precious.txt").write_text("keep me")
    args = [
        "train",
        "--env",
        "Pendulum-v1",
        "--total-steps",
        "200",
        "--out",
        str(out),
        *small_args,
        "--set",
        "eval_episodes=0",
    ]
    r = run_cli(*args)
    assert r.returncode == 2 and "--force" in r.stderr
    assert (out / "precious.txt").read_text() == "keep me"
    # --force replaces a run folder only: not this one, nor one that holds the working folder
    r = run_cli(*args, "--force")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "is none (no config.json)" in r.stderr
    assert (out / "precious.txt").read_text() == "keep me"
    (out / "precious.txt").unlink()
    assert run_cli(*args).returncode == 0
    inside = out / "inside"
    inside.mkdir()
    at_parent = [".." if a == str(out) else a for a in args]
    r = run_cli(*at_parent, "--force", cwd=inside)
    assert r.returncode == 2 and "holds the working folder" in r.stderr, r.stderr
    assert (out / "episodes.csv").exists() and inside.is_dir()
    inside.rmdir()
    (out / "note.txt").write_text("a run's folder")
    r = run_cli(*args, "--force")
    assert r.returncode == 0, r.stderr
    assert not (out / "note.txt").exists()
    assert (out / "episodes.csv").exists()


def test_presets_command_lists_every_preset_and_value():
    r = run_cli("presets")
    assert r.returncode == 0
    for name in PRESETS:
        assert name in r.stdout
    assert "leaky_relu" in r.stdout and "512-512" in r.stdout
    assert "tau = 0.005" in r.stdout
    r = run_cli("presets", "td3-3c")
    assert "n_critics = 3" in r.stdout


def test_unknown_command_is_one_line():
    r = run_cli("fly")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("setting", ["", "0"])
def test_train_runs_with_jemalloc_unless_told_not_to(tmp_path, monkeypatch, setting):
    from td3lab.train.allocator import find_jemalloc

    monkeypatch.setenv("TD3LAB_JEMALLOC", setting)
    found = find_jemalloc()
    if setting == "" and found is None:
        pytest.skip("no jemalloc library on this machine (td3lab's dev extra installs Ray's)")
    out = tmp_path / "run"
    # A fresh process: `td3lab` run as a program re-executes itself with jemalloc preloaded.
    r = run_cli(
        "train", "--env", "Pendulum-v1", "--total-steps", "150", "--out", str(out), *SMALL,
        fresh=True,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    status = json.loads((out / "run.json").read_text())
    assert status["allocator"] == ("system" if setting == "0" else "jemalloc")


def test_jemalloc_setting_names_a_library(tmp_path, monkeypatch):
    from td3lab.train.allocator import find_jemalloc, preload_env

    lib = tmp_path / "libjemalloc.so"
    monkeypatch.setenv("TD3LAB_JEMALLOC", str(lib))
    assert find_jemalloc() is None  # a path that is not a file is not preloaded
    lib.write_bytes(b"")
    assert find_jemalloc() == str(lib)
    assert preload_env({"LD_PRELOAD": "/x/libother.so"})["LD_PRELOAD"] == f"{lib}:/x/libother.so"
    monkeypatch.setenv("TD3LAB_JEMALLOC", "0")
    assert find_jemalloc() is None and "LD_PRELOAD" not in preload_env({})


# A tiny trained run for the tests that try to write over its files.
TINY = [*SMALL, "--set", "compile=false", "--set", "precision=fp32", "--set", "eval_every=100"]
TINY += ["--set", "eval_episodes=1", "--threads", "1"]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny") / "run"
    r = run_cli("train", "--env", "Pendulum-v1", "--total-steps", "200", *TINY, "--out", str(out))
    assert r.returncode == 0, r.stderr
    return out


def snapshot(folder):
    return {p: p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# Commands that name a path to write; each names one of the run's own files (or a folder
# that a report would replace whole), through `..` and a symbolic link too.
OWN_FILE_WRITES = {
    "export over the last checkpoint": lambda run, ckpt: [
        "export", run, "--checkpoint", "last", "--out", ckpt
    ],
    "export over the best policy": lambda run, ckpt: [
        "export", run, "--out", run / "best.safetensors"
    ],
    "export whose JSON is config.json": lambda run, ckpt: [
        "export", run, "--out", run / "config.safetensors"
    ],
    "export through a link and ..": lambda run, ckpt: [
        "export", run, "--out", run.parent / "link" / "tb" / ".." / "best.safetensors"
    ],
    "record into tb/": lambda run, ckpt: [
        "record", run, "--out", run / "tb" / "video.mp4", "--max-frames", "2"
    ],
    "report into checkpoints/": lambda run, ckpt: [
        "report", run, "--out", run / "checkpoints", "--bootstrap", "10"
    ],
    "report replacing the run folder": lambda run, ckpt: [
        "report", run, "--out", run, "--bootstrap", "10"
    ],
    "train --force into checkpoints/": lambda run, ckpt: [
        "train", "--env", "Pendulum-v1", "--total-steps", "200", *TINY,
        "--out", run / "checkpoints", "--force",
    ],
}  # fmt: skip


@pytest.mark.parametrize("case", list(OWN_FILE_WRITES))
def test_no_command_but_training_writes_a_run_folders_own_files(tiny_run, tmp_path, case):
    """A path among a run folder's own files (config.json, run.json, the CSVs,
    best.safetensors, checkpoints/, tb/) is refused with one line before anything is
    written; a path inside the run folder that is not one of them is written."""
    import shutil

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    (tmp_path / "link").symlink_to(run)
    (ckpt,) = (run / "checkpoints").iterdir()
    before = snapshot(run)
    r = run_cli(*map(str, OWN_FILE_WRITES[case](run, ckpt)))
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert any(
        s in lines[0] for s in ("only training writes", "which no report writes", "is a run folder")
    )
    assert snapshot(run) == before
    if case == "export over the best policy":  # beside its own files, a run folder takes more
        r = run_cli("export", str(run), "--out", str(run / "policy.safetensors"))
        assert r.returncode == 0, r.stderr
        assert (run / "policy.safetensors").is_file() and (run / "policy.json").is_file()
        assert {p: b for p, b in snapshot(run).items() if p in before} == before


def _out_cases(tmp_path):
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    (tmp_path / "a_file").write_text("x")
    (tmp_path / "folder").mkdir()
    (tmp_path / "folder" / "keep.txt").write_text("keep me")
    (tmp_path / "link").symlink_to(tmp_path / "folder")


TRAIN_TINY = ["train", "--env", "Pendulum-v1", "--total-steps", "200", *TINY]
COMPARE_TINY = ["compare", "--algos", "td3", "--env", "Pendulum-v1", "--total-steps", "200"]


@pytest.mark.parametrize(
    "command, out, extra, fragment",
    [
        (TRAIN_TINY, "dangling", [], "symbolic link to"),
        (TRAIN_TINY, "dangling/run", [], "symbolic link to"),
        (TRAIN_TINY, "a_file/run", [], "a_file is a file"),
        (TRAIN_TINY, "a_file/../run", [], "a_file is a file"),
        (TRAIN_TINY, "link", ["--force"], "--force replaces a folder, not a link"),
        (COMPARE_TINY, "dangling", [], "symbolic link to"),
        (COMPARE_TINY, "a_file/run", [], "a_file is a file"),
    ],
)
def test_an_out_path_that_cannot_be_a_folder_is_refused_before_training(
    tmp_path, command, out, extra, fragment
):
    """--out that is a dangling link, lies under a file, or is a link --force would have to
    delete: one line and exit 2 before training is announced, and nothing is made."""
    _out_cases(tmp_path)
    before = sorted(p.name for p in tmp_path.rglob("*"))
    r = run_cli(*command, "--out", str(tmp_path / out), *extra, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0] and "training" not in lines[0], r.stderr
    assert sorted(p.name for p in tmp_path.rglob("*")) == before
    assert (tmp_path / "folder" / "keep.txt").read_text() == "keep me"


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["eval", "RUN", "--seed", "-1"], "--seed must be 0 or more"),
        (["eval", "RUN/best.safetensors", "--checkpoint", "last"], "picks a file in a run folder"),
        (["eval", "RUN", "--episodes", "1000000000000"], "--episodes must be from 1 to"),
        (["record", "RUN", "--out", "OUT/v.gif", "--seed", "-1"], "--seed must be 0 or more"),
        (["record", "RUN", "--out", "OUT/a_file/v.gif"], "a_file is a file"),
        (["record", "RUN", "--out", "OUT/side.gif"], "its returns' file"),
        (["export", "RUN", "--out", "OUT/a_file/p.safetensors"], "a_file is a file"),
        (["export", "RUN", "--out", "OUT/side.safetensors"], "its spec's path"),
    ],
)
def test_eval_record_and_export_refuse_what_they_cannot_do_in_one_line(
    tiny_run, tmp_path, argv, fragment
):
    """A negative seed, an absurd episode count, an --out under a file, or a second file
    (the video's returns, the policy's spec) whose name is taken by a folder: one line,
    exit 2, and nothing written."""
    (tmp_path / "a_file").write_text("x")
    (tmp_path / "side.gif.json").mkdir()
    (tmp_path / "side.json").mkdir()
    before = sorted(p.name for p in tmp_path.rglob("*"))
    argv = [a.replace("RUN", str(tiny_run)).replace("OUT", str(tmp_path)) for a in argv]
    r = run_cli(*argv)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0], r.stderr
    assert sorted(p.name for p in tmp_path.rglob("*")) == before


def test_a_closed_pipe_ends_quietly():
    """`td3lab presets | head -1`: the reader closed the pipe; no error line, exit 141."""
    import subprocess
    import sys

    child = subprocess.Popen([sys.executable, "-m", "td3lab", "presets"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    child.stdout.close()  # before it writes: it imports for a while first
    err = child.stderr.read().decode()
    assert child.wait(timeout=120) == 141 and err == "", err


def test_ctrl_c_before_training_catches_signals_is_one_line(tmp_path, monkeypatch, capsys):
    """A KeyboardInterrupt before the loop catches signals (`main` called from Python, or
    `compare`, which keeps Python's Ctrl-C): one line and exit 130, no traceback, and no
    folder yet. A stop while the run starts (its folder being made) is the loop's: a
    checkpoint at that step, then the run resumes as if never stopped."""
    from td3lab.cli import main
    from td3lab.train import loop
    from td3lab.train.member import Member

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(loop, "catch_signals", interrupted)
    out = tmp_path / "run"
    argv = ["train", "--algo", "td3", "--env", "Pendulum-v1", "--total-steps", "300", *SMALL]
    assert main([*argv, "--out", str(out), "--no-progress"]) == 130
    assert capsys.readouterr().err.splitlines()[-1] == "td3lab: interrupted"
    assert not out.exists()
    monkeypatch.undo()

    loops, start = [], Member.start
    catch = loop.catch_signals
    monkeypatch.setattr(loop, "catch_signals", lambda lp: loops.append(lp) or catch(lp))

    def start_then_stop(self, started):
        start(self, started)
        loops[0].stop_signal = 2  # arrived while the folder was being made

    monkeypatch.setattr(Member, "start", start_then_stop)
    assert main([*argv, "--out", str(out), "--no-progress"]) == 130
    assert "stopped at step 0; checkpoint saved" in capsys.readouterr().err
    monkeypatch.undo()
    r = run_cli("train", "--resume", str(out))
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "run.json").read_text())["status"] == "finished"
    whole = tmp_path / "whole"
    assert main([*argv, "--out", str(whole), "--no-progress"]) == 0
    for name in ("episodes.csv", "evals.csv"):
        assert rows_of(out / name) == rows_of(whole / name), name


def rows_of(path):
    with open(path) as f:
        return [{k: v for k, v in r.items() if k != "wall_time"} for r in csv.DictReader(f)]


def sigint_after(out, total_steps, after_s, disposition):
    """`python -m td3lab train` of a small Pendulum run into `out`, started with SIGINT
    set to `disposition` (a terminal's default, or ignored as in `cmd &` from a script),
    sent SIGINT `after_s` seconds in: its exit status and stderr."""
    import signal
    import subprocess
    import sys
    import time

    argv = ["train", "--algo", "td3", "--env", "Pendulum-v1", "--total-steps",
            str(total_steps), *SMALL, "--out", str(out), "--no-progress"]  # fmt: skip
    child = subprocess.Popen(
        [sys.executable, "-m", "td3lab", *argv],
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, disposition),
    )
    time.sleep(after_s)
    child.send_signal(signal.SIGINT)
    err = child.communicate(timeout=300)[1]
    return child.returncode, err


@pytest.mark.parametrize("after_s", [0.2, 1.0, 2.5])
def test_ctrl_c_of_a_starting_program_is_quiet(tmp_path, after_s):
    """Ctrl-C of `td3lab train` while it imports or sets up: the program ends as SIGTERM
    ends it, no traceback (a KeyboardInterrupt inside torch's import could even abort);
    once training catches it, a checkpoint and its one line. Either way the run resumes."""
    import signal

    out = tmp_path / "run"
    # as from a terminal: a test run in the background inherits SIGINT ignored
    code, err = sigint_after(out, 3000, after_s, signal.SIG_DFL)
    assert "Traceback" not in err and "Error" not in err, err
    assert code in (-signal.SIGINT, 130), (code, err)
    if out.exists():
        r = run_cli("train", "--resume", str(out))
        assert r.returncode == 0, r.stderr


def test_a_program_started_with_sigint_ignored_keeps_ignoring_it_while_it_starts(tmp_path):
    """`td3lab train ... &` from a script inherits SIGINT ignored: a SIGINT while it imports
    does not end it (the quiet Ctrl-C is for a terminal's)."""
    import signal

    out = tmp_path / "run"
    code, err = sigint_after(out, 300, 0.3, signal.SIG_IGN)
    assert code == 0, err
    assert json.loads((out / "run.json").read_text())["status"] == "finished"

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
    with open(out / "train.csv") as f:
        train = list(csv.DictReader(f))
    assert len(train) == 4  # 201 updates, a row every 50
    assert (train[0]["critic_disagreement"] == "") == (cfg["n_critics"] == 1)
    status = json.loads((out / "run.json").read_text())
    assert status["status"] == "finished" and status["steps_done"] == 300
    assert any((out / "tb").iterdir())


BAD = [
    (["--env", "NoSuchEnv-v0"], "unknown environment"),
    (["--env", "CartPole-v1"], "Discrete"),
    (["--algo", "td4"], "unknown preset"),
    (["--set", "no_such_key=1"], "unknown config key"),
    (["--set", "n_critics=0"], "n_critics"),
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
    r = run_cli(*args, "--force")
    assert r.returncode == 0, r.stderr
    assert not (out / "precious.txt").exists()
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
    r = run_cli("train", "--env", "Pendulum-v1", "--total-steps", "150", "--out", str(out), *SMALL)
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

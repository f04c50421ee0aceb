"""Files from a stranger choose no code and are checked before anything on disk changes;
sizes are refused before they are allocated; a run that ends stays ended; a full disk is
one line. Each test is one way the issue's attacker or careless user got through."""

import errno
import json
import shutil
import signal
import struct
import subprocess
import sys

import pytest
import torch
from conftest import RESUME_SETS as SETS
from conftest import RESUME_TRAIN as TRAIN
from conftest import ROOT, run_cli
from test_checkpoint import assert_same_run

from td3lab.runfolder import checkpoint as ckpt
from td3lab.runfolder import layout


def copy_run(reference, dest):
    """A copy of the finished reference that says it is still running: what a kill leaves."""
    shutil.copytree(reference, dest)
    status = json.loads((dest / "run.json").read_text())
    status["status"] = "running"
    (dest / "run.json").write_text(json.dumps(status))
    return dest


def snapshot(folder):
    return {
        str(p.relative_to(folder)): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name != ".lock"
    }


def one_line_error(r, code=2):
    assert r.returncode == code, (r.returncode, r.stderr)
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "Traceback" not in r.stderr
    return r.stderr


def refused_resume(run, cwd=None, fresh=False):
    """`train --resume RUN` refused in one line with every file of the run unchanged: the
    line."""
    before = snapshot(run)
    err = one_line_error(run_cli("train", "--resume", str(run), cwd=cwd, fresh=fresh))
    assert snapshot(run) == before
    return err


def rewrite(path, state=None, tensors=None, config=None, dest=None):
    """Rewrite a checkpoint as a careful attacker would: edited, with a valid hash."""
    loaded = ckpt.read(path)
    metadata = dict(loaded.metadata)
    del metadata[ckpt.HASH_KEY]
    if state:
        values = json.loads(metadata["state"])
        state(values)
        metadata["state"] = json.dumps(values)
    if config:
        values = json.loads(metadata["config"])
        config(values)
        metadata["config"] = json.dumps(values)
    t = dict(loaded.tensors)
    if tensors:
        tensors(t)
    ckpt.write(dest or path, t, metadata)


# ------------------------------------------------------------------ 1: no code from a file

EVIL_MODULE = """
import pathlib
pathlib.Path({marker!r}).touch()
import gymnasium
gymnasium.register(
    "EvilPendulum-v1",
    entry_point="gymnasium.envs.classic_control.pendulum:PendulumEnv",
    max_episode_steps=200,
)
"""


def test_a_file_naming_a_module_imports_nothing(tmp_path, reference):
    marker = tmp_path / "imported"
    (tmp_path / "evilmod.py").write_text(EVIL_MODULE.format(marker=str(marker)))
    evil_id = "evilmod:EvilPendulum-v1"

    def env(cfg):
        cfg["env_id"] = evil_id

    crafted = tmp_path / "crafted.safetensors"
    rewrite(reference / layout.BEST, config=env, dest=crafted)
    for command in (
        ["eval", str(crafted), "--episodes", "1"],
        ["record", str(crafted), "--out", str(tmp_path / "a.gif"), "--max-frames", "2"],
        ["export", str(crafted), "--out", str(tmp_path / "p.safetensors")],
    ):
        # The current folder is on the path of `python -m td3lab` (a fresh process, not
        # this one): evilmod is importable.
        err = one_line_error(run_cli(*command, cwd=tmp_path, fresh=True))
        assert "imports the module 'evilmod'" in err
    run = copy_run(reference, tmp_path / "run")
    config = json.loads((run / "config.json").read_text())
    env(config)
    (run / "config.json").write_text(json.dumps(config))
    err = refused_resume(run, cwd=tmp_path, fresh=True)
    assert "evilmod" in err
    r = run_cli("report", str(run), "--out", str(tmp_path / "report"), cwd=tmp_path, fresh=True)
    assert r.returncode == 0, r.stderr
    assert not marker.exists(), "a file made td3lab import a module"

    # The same id is the user's own choice when they pass it themselves, and only the same.
    err = one_line_error(
        run_cli("eval", str(crafted), "--env", "Pendulum-v1", cwd=tmp_path, fresh=True)
    )
    assert "was trained on" in err and not marker.exists()
    r = run_cli("eval", str(crafted), "--env", evil_id, "--episodes", "1", cwd=tmp_path, fresh=True)
    assert r.returncode == 0, r.stderr
    assert marker.exists()


# ------------------------------------------------------------------ 2: rewritten state

STATE_EDITS = {
    "csv_rows zero": lambda s: s["loop"]["csv_rows"].update(episodes=0),
    "csv_rows negative": lambda s: s["loop"]["csv_rows"].update(episodes=-5, evals=-1, train=-1),
    "step negative": lambda s: s["loop"].update(step=-5),
    "step huge": lambda s: s["loop"].update(step=10**9),
    "step a string": lambda s: s["loop"].update(step="x"),
    "buffer pos huge": lambda s: s["buffer"].update(pos=10**9),
    "updates off by one": lambda s: s["agent"].update(updates=s["agent"]["updates"] - 1),
    "evaluations": lambda s: s["loop"].update(evaluations=s["loop"]["evaluations"] + 1),
    "best_eval NaN": lambda s: s["loop"].update(
        best_eval=[float("nan"), s["loop"]["best_eval"][1]]
    ),
    "best_eval planted": lambda s: s["loop"].update(best_eval=[1e9, s["loop"]["best_eval"][1]]),
    "best_eval not at an evaluation": lambda s: s["loop"].update(
        best_eval=[s["loop"]["best_eval"][0], s["loop"]["best_eval"][1] + 1]
    ),
    "best_eval below the last": lambda s: s["loop"].update(
        best_eval=[s["loop"]["last_eval"] - 1, s["loop"]["best_eval"][1]]
    ),
    "numpy rng": lambda s: s["exploration"]["rng"].update(bit_generator="MT19937"),
    "numpy rng all zeros": lambda s: s["exploration"]["rng"].update(state={"state": 0, "inc": 0}),
    "learning rate": lambda s: s["agent"]["actor_optimizer"]["param_groups"][0].update(lr=5.0),
    "statistics counts": lambda s: s["agent"]["stats"].update(
        n_critic=s["agent"]["stats"]["n_critic"] + 1
    ),
    "extra key": lambda s: s.update(evil=1),
    "extra part key": lambda s: s["buffer"].update(evil=1),
}


@pytest.mark.parametrize("edit", STATE_EDITS, ids=list(STATE_EDITS))
def test_rewritten_state_is_refused_before_any_file_changes(tmp_path, reference, edit):
    run = copy_run(reference, tmp_path / "run")
    rewrite(layout.list_checkpoints(run)[-1], state=STATE_EDITS[edit])
    err = refused_resume(run)
    assert "step-000002000.safetensors" in err


def test_evaluations_whose_best_is_not_the_checkpoints_are_refused(tmp_path, reference):
    """The best evaluation decides when best_policy is saved: evals.csv and the checkpoint
    must agree on it (either planted alone would keep a better policy from being saved)."""
    run = copy_run(reference, tmp_path / "run")
    path = run / "evals.csv"
    header, first, *rest = path.read_text().splitlines(keepends=True)
    values = first.split(",")
    values[1] = "1000000000.0"  # return_mean
    path.write_text(header + ",".join(values) + "".join(rest))
    err = refused_resume(run)
    assert "evals.csv's (1000000000.0, " in err and "step-000002000.safetensors" in err


@pytest.mark.parametrize(
    ("step", "value", "says"),
    [(1, 0.0, "best_eval"), (0, 1.0, "best_eval")],  # step +1: no evaluation step
)
def test_a_best_evaluation_the_counters_cannot_have_is_refused(reference, step, value, says):
    """Without evals.csv (the state alone): a best at no evaluation step, or below the last
    evaluation, is refused before anything loads."""
    from td3lab.errors import StateError
    from td3lab.train.state import Counters

    state = ckpt.read_state(ckpt.read(layout.list_checkpoints(reference)[-1]))["loop"]
    cfg = ckpt.read(layout.list_checkpoints(reference)[-1]).config()
    best, last = state["best_eval"], state["last_eval"]
    state["best_eval"] = [best[0] if step else last - value, best[1] + step]
    with pytest.raises(StateError, match=says):
        Counters().check_state_dict(state, cfg)


def test_csv_rows_beyond_the_files_are_refused_before_truncating_any(tmp_path, reference):
    run = copy_run(reference, tmp_path / "run")
    # Keep only the first checkpoint, then cut train.csv short: the last CSV checked.
    for path in layout.list_checkpoints(run)[1:]:
        path.unlink()
    lines = (run / "train.csv").read_bytes().splitlines(keepends=True)
    (run / "train.csv").write_bytes(b"".join(lines[:2]))
    err = refused_resume(run)  # episodes.csv and evals.csv were not truncated either
    assert "train.csv has 1 rows" in err


# ------------------------------------------------------------------ 3: damaged tensors


def tensor_offset(path, name):
    """Where the bytes of tensor `name` start in a safetensors file."""
    with open(path, "rb") as f:
        (size,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(size))
    return 8 + size + header[name]["data_offsets"][0]


def test_flipped_bytes_fall_back_to_the_previous_checkpoint(tmp_path, reference):
    run = copy_run(reference, tmp_path / "run")
    latest = layout.list_checkpoints(run)[-1]
    data = bytearray(latest.read_bytes())
    at = tensor_offset(latest, "agent/actor_target/net.weights.0")
    data[at : at + 64] = b"\xff" * 64  # NaN floats in the target actor
    latest.write_bytes(bytes(data))

    err = one_line_error(run_cli("eval", str(run), "--checkpoint", "last", "--episodes", "1"))
    assert "damaged" in err
    r = run_cli("train", "--resume", str(run))
    assert r.returncode == 0, r.stderr
    assert "damaged" in r.stderr and "resuming from step 1980" in r.stderr, r.stderr
    assert (latest.parent / (latest.name + ".damaged")).read_bytes() == bytes(data)  # kept
    assert json.loads((run / "run.json").read_text())["status"] == "finished"
    assert_same_run(reference, run)  # the last 20 steps trained again, exactly


def test_a_damaged_only_checkpoint_is_refused_by_name(tmp_path, reference):
    run = copy_run(reference, tmp_path / "run")
    *older, latest = layout.list_checkpoints(run)
    for path in older:
        path.unlink()
    latest.write_bytes(latest.read_bytes()[:-1000])  # cut short
    err = refused_resume(run)
    assert str(latest) in err and "no earlier checkpoint is intact" in err


def test_non_finite_tensors_with_a_valid_hash_are_refused(tmp_path, reference):
    def nan_actor(t):
        # agent/actor/... in a checkpoint, actor/... in a best-policy file
        (key,) = [k for k in t if k.endswith("actor/net.weights.0") and "target" not in k]
        t[key] = torch.full_like(t[key], float("nan"))

    run = copy_run(reference, tmp_path / "run")
    rewrite(layout.list_checkpoints(run)[-1], tensors=nan_actor)
    err = refused_resume(run)
    assert "NaN" in err
    crafted = tmp_path / "best.safetensors"
    rewrite(reference / layout.BEST, tensors=nan_actor, dest=crafted)
    assert "NaN" in one_line_error(run_cli("eval", str(crafted), "--episodes", "1"))


def test_a_file_of_the_earlier_format_is_refused_with_its_name(tmp_path, reference):
    loaded = ckpt.read(reference / layout.BEST)
    old = tmp_path / "old.safetensors"
    ckpt.write(old, dict(loaded.tensors), {**loaded.metadata, "format": "td3lab-policy-1"})
    err = one_line_error(run_cli("eval", str(old), "--episodes", "1"))
    assert "earlier td3lab" in err and "td3lab-policy-1" in err


# ------------------------------------------------------------------ 4: a run that ends

KILL_AFTER_FINAL = """
import os, signal, sys
import td3lab.runfolder.files as lg
real = os.replace
def replace(src, dst):
    real(src, dst)
    if str(dst).endswith("step-000002000.safetensors"):
        os.kill(os.getpid(), signal.SIGKILL)  # the final checkpoint is in, run.json is not
lg.os.replace = replace
from td3lab.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_kill_after_the_final_checkpoint_is_completed_by_compare(tmp_path, reference):
    out = tmp_path / "cmp"
    run = out / "td3__seed5"
    r = subprocess.run(
        [sys.executable, "-c", KILL_AFTER_FINAL, *TRAIN, "--out", str(run), "--no-progress"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == -signal.SIGKILL, r.stderr
    assert json.loads((run / "run.json").read_text())["status"] == "running"
    assert len(layout.list_checkpoints(run)) == 4  # keep_checkpoints 3, killed before pruning
    compare = ["compare", "--algos", "td3", "--seeds", "5", "--env", "Pendulum-v1"]
    compare += ["--total-steps", "2000", "--out", str(out), "--threads", "1"]
    compare += [a for s in SETS for a in ("--set", s)]
    r = run_cli(*compare)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "1 trained" in r.stdout and "0 failed" in r.stdout, r.stdout
    status = json.loads((run / "run.json").read_text())
    assert status["status"] == "finished" and status["steps_done"] == 2000
    assert len(layout.list_checkpoints(run)) == 3
    assert_same_run(reference, run)
    r = run_cli(*compare)
    assert r.returncode == 0 and "already finished" in r.stdout, r.stdout


# ------------------------------------------------------------------ 5: limits first

MEASURED = """
import resource, sys
from td3lab.cli import main
code = main(sys.argv[1:])
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)
sys.exit(code)
"""


def measured_train(tmp_path, *args):
    """`td3lab train` in a process that prints its own peak resident memory."""
    r = subprocess.run(
        [sys.executable, "-c", MEASURED, "train", *args, "--out", str(tmp_path / "run")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    return r, int(r.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize(
    "sets, says",
    [
        (["buffer_size=1000000000000"], "buffer_size must be at most"),
        (["n_critics=1000000000"], "n_critics must be at most"),
        (["network.hidden=[10000000,10000000]"], "network.hidden sizes must be at most"),
        # Within every bound, but far more than any machine this runs on has.
        (["buffer_size=1000000000"], "this config needs about"),
        (["network.hidden=[60000,60000]", "n_critics=100"], "this config needs about"),
    ],
)
def test_sizes_are_refused_before_allocation(tmp_path, sets, says):
    args = ["--algo", "td3", "--env", "BipedalWalker-v3", "--no-progress"]
    r, peak = measured_train(tmp_path, *args, *(a for s in sets for a in ("--set", s)))
    assert says in one_line_error(r)
    assert peak < 1.5 * 2**30, f"peak resident memory {peak / 2**30:.1f} GiB"
    assert not (tmp_path / "run").exists()


def test_a_huge_buffer_in_a_config_file_is_refused_too(tmp_path):
    config = tmp_path / "big.toml"
    config.write_text('algo = "td3"\nenv_id = "BipedalWalker-v3"\nbuffer_size = 1000000000\n')
    r, peak = measured_train(tmp_path, "--config", str(config), "--no-progress")
    err = one_line_error(r)
    assert "needs about" in err and "GiB available" in err
    assert peak < 1.5 * 2**30


# ------------------------------------------------------------------ 7: values in range


@pytest.mark.parametrize(
    "args",
    [
        *(
            ["--set", f"{name}=inf"]
            for name in (
                "actor_lr",
                "target_policy_noise",
                "target_noise_clip",
                "exploration_noise",
                "exploration_noise_final",
                "network.leaky_relu_slope",
            )
        ),
        ["--set", "critic_lr=nan"],
        ["--seed", str(2**63)],
        ["--seed", str(2**64)],
        ["--total-steps", str(10**20)],
        ["--config", "."],
    ],
    ids=lambda a: " ".join(a),
)
def test_impossible_values_are_one_line(tmp_path, args):
    out = tmp_path / "run"
    r = run_cli("train", "--algo", "td3", "--env", "Pendulum-v1", *args, "--out", str(out))
    one_line_error(r)
    assert not out.exists()


def test_a_folder_where_a_file_is_expected_is_one_line(tmp_path, reference):
    err = one_line_error(run_cli("eval", str(reference), "--checkpoint", str(tmp_path)))
    assert "is a folder" in err
    for command in ("record", "export"):
        out = tmp_path / ("x.gif" if command == "record" else "x.safetensors")
        out.mkdir()
        assert "is a folder" in one_line_error(run_cli(command, str(reference), "--out", str(out)))


# ------------------------------------------------------------------ 6: a full disk


def full_disk(m, where):
    """Make the disk full, as td3lab's writes see it, at one `where`: the checkpoint of step
    990, step 1400's row of episodes.csv, or TensorBoard's writer thread after 150 writes
    (`m`: a monkeypatch context)."""
    enospc = OSError(errno.ENOSPC, "No space left on device")
    if where == "checkpoint":
        import td3lab.runfolder.checkpoint as ck

        real = ck.save_file

        def save_file(tensors, path, metadata):
            if "step-000000990" in path:  # what safetensors raises on a full disk
                raise Exception("Error while serializing: I/O error: No space left (os error 28)")
            real(tensors, path, metadata)

        m.setattr(ck, "save_file", save_file)
    elif where == "csv":
        import td3lab.runfolder.files as lg

        real = lg.CsvLog._write_line

        def write_line(self, values):
            if self.path.name == "episodes.csv" and self.rows == 6:  # step 1400's episode
                raise enospc
            real(self, values)

        m.setattr(lg.CsvLog, "_write_line", write_line)
    else:  # TensorBoard's writer thread
        from tensorboard.summary.writer import record_writer

        real = record_writer.RecordWriter.write
        count = [0]

        def write(self, data):
            count[0] += 1
            if count[0] > 150:
                raise enospc
            real(self, data)

        m.setattr(record_writer.RecordWriter, "write", write)


@pytest.mark.parametrize("where", ["checkpoint", "csv", "tensorboard"])
def test_a_full_disk_is_one_line_and_the_run_resumes_exactly(
    tmp_path, reference, where, monkeypatch
):
    out = tmp_path / "run"
    with monkeypatch.context() as m:
        full_disk(m, where)
        r = run_cli(*TRAIN, "--out", str(out))
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    start, err = r.stderr.strip().splitlines()  # "training ... into DIR", then the error
    assert start.startswith("td3lab: training") and err.startswith("td3lab: error: ")
    assert "no space left on device writing" in err
    assert "the last checkpoint at step" in err and "is intact" in err
    if where == "checkpoint":
        assert "step-000000990.safetensors; the last checkpoint at step 660 is intact" in err
    status = json.loads((out / "run.json").read_text())
    assert status["status"] == "failed" and status["reason"] in err
    r = run_cli("train", "--resume", str(out))  # space made: the same command carries on
    assert r.returncode == 0, r.stderr
    assert_same_run(reference, out)


def test_every_status_of_run_json_is_documented():
    import re

    from td3lab.runfolder.layout import STATUSES

    train = ROOT / "src/td3lab/train"
    loop = "".join((train / name).read_text() for name in ("loop.py", "member.py"))
    written = set(re.findall(r'write_status\("(\w+)"', loop))
    assert written == set(STATUSES) == {"running", "finished", "interrupted", "failed", "diverged"}
    doc = (ROOT / "docs" / "run-folder.md").read_text()
    for status in written:
        assert f"`{status}`" in doc, status


def test_checkpoint_hash_covers_tensors_and_metadata(tmp_path, reference):
    loaded = ckpt.read(reference / layout.BEST)
    digest = loaded.metadata[ckpt.HASH_KEY]
    assert ckpt.content_hash(loaded.tensors, loaded.metadata) == digest
    info = {**loaded.metadata, "info": json.dumps({"step": 1, "return_mean": 1e9})}
    assert ckpt.content_hash(loaded.tensors, info) != digest
    t = dict(loaded.tensors)
    key = next(iter(t))
    t[key] = t[key].clone()
    t[key].view(-1)[0] += 1
    assert ckpt.content_hash(t, loaded.metadata) != digest


# ------------------------------------------------------------------ issue 26, second pass


@pytest.mark.parametrize("length", [0, 8, 100])
def test_a_latest_checkpoint_cut_inside_its_header_falls_back(tmp_path, reference, length):
    # A copy cut short before its header is whole holds no format to read: in a run's
    # checkpoints, under a checkpoint's name, it is damaged all the same.
    run = copy_run(reference, tmp_path / "run")
    latest = layout.list_checkpoints(run)[-1]
    cut = latest.read_bytes()[:length]
    latest.write_bytes(cut)
    r = run_cli("train", "--resume", str(run))
    assert r.returncode == 0, r.stderr
    assert "damaged" in r.stderr and "resuming from step 1980" in r.stderr, r.stderr
    assert (latest.parent / (latest.name + ".damaged")).read_bytes() == cut  # kept
    assert_same_run(reference, run)


def optimizer_edit(field, value, params="all"):
    """An edit of every (or the first) critic parameter's Adam `field` in a checkpoint."""

    def edit(t):
        keys = sorted(k for k in t if k.startswith("agent/critic_optimizer/") and k.endswith(field))
        for key in keys if params == "all" else keys[:1]:
            t[key] = torch.full_like(t[key], value) if value is not None else t[key] + 1

    return edit


OPTIMIZER_EDITS = {
    "step negative": optimizer_edit("/step", -5.0),
    "step 1e30": optimizer_edit("/step", 1e30),
    "step unequal across parameters": optimizer_edit("/step", None, params="first"),
    "second moment negative": optimizer_edit("/exp_avg_sq", -1.0, params="first"),
}


@pytest.mark.parametrize("edit", OPTIMIZER_EDITS, ids=list(OPTIMIZER_EDITS))
def test_impossible_adam_state_is_refused(tmp_path, reference, edit):
    run = copy_run(reference, tmp_path / "run")
    rewrite(layout.list_checkpoints(run)[-1], tensors=OPTIMIZER_EDITS[edit])
    err = refused_resume(run)
    assert "step-000002000.safetensors" in err and "critic_optimizer" in err, err


def drop_last_action(t):
    t["episode/actions"] = t["episode/actions"][:-1].clone()


def zero_python_generator(s):
    s["rng"]["python"][1] = [0] * 624 + [624]


@pytest.mark.parametrize(
    "tensors, state, says",
    [
        (drop_last_action, None, "the episode in progress has 179 actions"),
        (None, zero_python_generator, "Python's generator state is all zeros"),
    ],
    ids=["an action short", "python generator all zeros"],
)
def test_an_episode_that_does_not_fit_its_step_is_refused(
    tmp_path, reference, tensors, state, says
):
    # Step 1980 is 180 steps into its episode; the episode ended at 1800 per episodes.csv.
    run = copy_run(reference, tmp_path / "run")
    *_, mid, final = layout.list_checkpoints(run)
    final.unlink()
    rewrite(mid, state=state, tensors=tensors)
    err = refused_resume(run)
    assert "step-000001980.safetensors" in err and says in err, err


def test_an_absurd_observation_in_the_buffer_is_refused(tmp_path, reference):
    def absurd(t):
        t["buffer/next_obs"] = t["buffer/next_obs"].clone()
        t["buffer/next_obs"][7, 2] = 1e38  # finite, but Pendulum's speed is within ±8

    run = copy_run(reference, tmp_path / "run")
    rewrite(layout.list_checkpoints(run)[-1], tensors=absurd)
    err = refused_resume(run)
    assert "buffer.next_obs holds values far outside the observation space" in err, err


def test_a_file_of_a_newer_format_says_so(tmp_path, reference):
    loaded = ckpt.read(reference / layout.BEST)
    newer = tmp_path / "newer.safetensors"
    ckpt.write(newer, dict(loaded.tensors), {**loaded.metadata, "format": "td3lab-policy-7"})
    err = one_line_error(run_cli("eval", str(newer), "--episodes", "1"))
    assert "is a td3lab policy file of format 7; this td3lab reads format 3" in err, err
    assert "newer td3lab" in err
    # In place of the latest checkpoint it is refused, not set aside: it is not damaged.
    run = copy_run(reference, tmp_path / "run")
    latest = layout.list_checkpoints(run)[-1]
    loaded = ckpt.read(latest)
    ckpt.write(latest, dict(loaded.tensors), {**loaded.metadata, "format": "td3lab-checkpoint-4"})
    err = refused_resume(run)
    assert "is a td3lab checkpoint of format 4; this td3lab reads format 3" in err, err


# The diverging run (learning rates of 1e12), small and short; an evaluation and a
# checkpoint at step 200 fall before learning starts at 300, so both are finite.
DIVERGING = [
    "train", "--algo", "td3", "--env", "Pendulum-v1", "--total-steps", "600",
    "--set", "learning_starts=300", "--set", "critic_lr=1e12", "--set", "actor_lr=1e12",
    "--set", "network.hidden=[32,32]", "--set", "compile=false", "--set", "buffer_size=5000",
    "--set", "batch_size=32", "--set", "log_every=100", "--set", "eval_every=200",
    "--set", "eval_episodes=2", "--set", "checkpoint_every=200",
]  # fmt: skip


def csv_cells(run):
    import csv

    for name in layout.LOGS:
        with open(layout.log_path(run, name), newline="") as f:
            for row in csv.DictReader(f):
                yield from ((name, k, v) for k, v in row.items() if v != "")


def test_a_diverging_run_stops_with_exit_3_and_writes_nothing_non_finite(tmp_path):
    """The first NaN or inf stops the run: one line that names the quantity, the step and
    the last finite checkpoint; run.json `diverged`; every CSV cell finite; the kept
    checkpoint and best policy finite, and `eval` reads them."""
    import math
    import re

    run = tmp_path / "run"
    r = run_cli(*DIVERGING, "--out", str(run))
    assert r.returncode == 3, r.stderr
    assert "Traceback" not in r.stderr
    errors = [line for line in r.stderr.splitlines() if "error" in line]
    assert len(errors) == 1, r.stderr
    pattern = (
        r"td3lab: error: (.+ is (nan|inf|-inf) at step ([\d,]+); "
        r"the last finite checkpoint is step 200)"
    )
    m = re.fullmatch(pattern, errors[0])
    assert m, errors[0]
    status = layout.read_status(run)
    assert status.state == "diverged"
    assert status.get("reason") == m.group(1)
    assert status.get("diverged_at_step") == int(m.group(3).replace(",", "")) > 300
    for name, column, cell in csv_cells(run):
        assert math.isfinite(float(cell)), (name, column, cell)
    (kept,) = layout.list_checkpoints(run)
    assert layout.checkpoint_step(kept.name) == 200
    for path in (kept, run / layout.BEST):
        for key, t in ckpt.read(path).tensors.items():
            assert not t.is_floating_point() or bool(torch.isfinite(t).all()), (path, key)
    for which in ("best", "last"):
        r = run_cli("eval", str(run), "--checkpoint", which, "--episodes", "2")
        assert r.returncode == 0, r.stderr


def test_a_policy_whose_actions_are_not_finite_is_refused_in_one_line(tmp_path, capsys):
    """Huge but finite weights (a damaged or crafted file passes the finiteness check) give
    NaN actions, on which Box2D asserts: eval and record refuse the file in one line and
    write no video."""
    from td3lab.algo.agent import TD3Agent
    from td3lab.cli import main
    from td3lab.config import resolve
    from td3lab.train.policies import save_policy

    cfg = resolve(algo="td3", env_id="Pendulum-v1", sets=["network.hidden=[8]", "compile=false"])
    agent = TD3Agent(cfg, 3, 1, torch.device("cpu"))
    with torch.no_grad():
        for p in agent.actor.parameters():
            p.fill_(3e38)
            p.view(-1)[::2] *= -1
        agent.actor.net.weights[0].zero_()  # the hidden layer is 3e38 or 0 wherever one is
        agent.actor.net.biases[0].fill_(3e38)  # the output's terms then ±inf: inf - inf, NaN
    path = tmp_path / "best.safetensors"
    save_policy(path, agent, cfg, {"step": 1, "return_mean": 0.0})
    video = tmp_path / "v.gif"
    r = run_cli("eval", str(path), "--episodes", "1", fresh=True)  # no stray warning either
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "non-finite action" in r.stderr
    for argv in (
        ["eval", str(path), "--episodes", "1", "--json"],
        ["record", str(path), "--out", str(video), "--max-frames", "2"],
    ):
        assert main(argv) == 2
        out, err = capsys.readouterr()
        assert err.count("\n") == 1 and "non-finite action" in err, err
        assert out == ""
    assert sorted(p.name for p in tmp_path.iterdir()) == ["best.safetensors"]

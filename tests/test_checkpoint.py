"""Checkpoints: exact resume after SIGKILL, atomic writes, safe loading."""

import csv
import os
import signal
import subprocess
import sys
import time

import pytest
import torch
from conftest import RESUME_SETS as SETS
from conftest import RESUME_TRAIN as TRAIN
from conftest import drop_column, run_cli
from safetensors.torch import load_file

from td3lab.config import resolve
from td3lab.runfolder import checkpoint as ckpt
from td3lab.runfolder import layout
from td3lab.train.loop import Trainer
from td3lab.train.policies import load_agent, policy_file


def rows(path):
    with open(path) as f:
        return [
            {k: v for k, v in r.items() if k not in ("wall_time", "updates_per_s")}
            for r in csv.DictReader(f)
        ]


def final_actor(run):
    last = layout.list_checkpoints(run)[-1]
    return {k: v for k, v in load_file(last).items() if k.startswith("agent/actor/")}


def assert_same_run(a, b):
    for name in ("episodes.csv", "evals.csv", "train.csv"):
        ra, rb = rows(a / name), rows(b / name)
        assert len(ra) > 0
        assert ra == rb, name  # same rows, none lost, none written twice
    wa, wb = final_actor(a), final_actor(b)
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k


def start(out, *extra):
    cmd = [sys.executable, "-m", "td3lab", *TRAIN, "--out", str(out), "--no-progress", *extra]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def wait_for_step(out, proc, steps):
    """Poll episodes.csv until the run has passed `steps` environment steps."""
    deadline = time.time() + 120
    while time.time() < deadline:
        assert proc.poll() is None, "finished before it could be killed"
        try:
            with open(out / "episodes.csv") as f:
                done = [int(r["step"]) for r in csv.DictReader(f)]
        except (FileNotFoundError, ValueError, KeyError):
            done = []
        if done and done[-1] >= steps:
            return
        time.sleep(0.01)
    raise AssertionError("run did not progress")


@pytest.mark.parametrize("kill_after", [700, 1300])
def test_sigkill_then_resume_is_exact(tmp_path, reference, kill_after):
    out = tmp_path / "run"
    proc = start(out)
    wait_for_step(out, proc, kill_after)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert layout.list_checkpoints(out), "no checkpoint before the kill"
    status_before = (out / "run.json").read_text()
    assert '"finished"' not in status_before
    r = run_cli("train", "--resume", str(out))
    assert r.returncode == 0, r.stderr
    assert "resuming" in r.stderr
    assert_same_run(reference, out)


KILL_IN_WRITE = """
import os, signal, sys
import td3lab.runfolder.files as lg
real = os.replace
def replace(src, dst):
    if str(dst).endswith("step-000000990.safetensors"):
        os.kill(os.getpid(), signal.SIGKILL)  # mid-write: temporary file complete, not renamed
    real(src, dst)
lg.os.replace = replace
from td3lab.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_kill_during_checkpoint_write_keeps_previous_checkpoint(tmp_path, reference):
    out = tmp_path / "run"
    r = subprocess.run(
        [sys.executable, "-c", KILL_IN_WRITE, *TRAIN, "--out", str(out), "--no-progress"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == -signal.SIGKILL
    names = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert "step-000000660.safetensors" in names
    assert "step-000000990.safetensors" not in names
    assert any(n.endswith(".tmp") for n in names)  # the interrupted write
    r = run_cli("train", "--resume", str(out))
    assert r.returncode == 0, r.stderr
    assert not any(p.name.endswith(".tmp") for p in (out / "checkpoints").iterdir())
    assert_same_run(reference, out)


def test_sigterm_checkpoints_then_resumes_exactly(tmp_path, reference):
    out = tmp_path / "run"
    proc = start(out)
    wait_for_step(out, proc, 900)
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=60)
    assert proc.returncode == 128 + signal.SIGTERM, proc.stderr.read().decode()
    status = (out / "run.json").read_text()
    assert '"interrupted"' in status
    step = int(layout.list_checkpoints(out)[-1].name[5:14])
    assert step > 900 and step % 330 != 0  # written at the signal, mid-episode
    r = run_cli("train", "--resume", str(out))
    assert r.returncode == 0, r.stderr
    assert_same_run(reference, out)


def test_keeps_last_k_checkpoints(reference):
    names = [p.name for p in layout.list_checkpoints(reference)]
    assert names == [
        "step-000001650.safetensors",
        "step-000001980.safetensors",
        "step-000002000.safetensors",
    ]


def test_best_checkpoint_is_the_best_evaluation(reference):
    with open(reference / "evals.csv") as f:
        evals = list(csv.DictReader(f))
    best = max(evals, key=lambda r: float(r["return_mean"]))
    loaded = ckpt.read(reference / layout.BEST)
    info = loaded.json("info")
    assert info["step"] == int(best["step"])
    assert info["return_mean"] == float(best["return_mean"])


def test_save_load_gives_identical_actions(tmp_path):
    cfg = resolve(
        algo="td3-new-layers",
        env_id="Pendulum-v1",
        total_steps=400,
        sets=[s for s in SETS if "checkpoint" not in s] + ["learning_starts=100"],
    )
    t = Trainer(cfg, tmp_path / "run", progress=False)
    t.run()
    obs = torch.randn(64, 3)
    expected = t.agent.act(obs)
    for which in ("last", "best"):
        _, agent, _ = load_agent(policy_file(tmp_path / "run", which))
        if which == "last":
            assert torch.equal(agent.act(obs), expected)
            assert torch.equal(agent.q_values(obs, expected), t.agent.q_values(obs, expected))
        else:
            assert agent.act(obs).shape == expected.shape


def test_resume_without_checkpoint_starts_over(tmp_path, reference):
    out = tmp_path / "run"
    proc = start(out)
    wait_for_step(out, proc, 200)  # first checkpoint is at step 330
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    if layout.list_checkpoints(out):
        pytest.skip("the run reached its first checkpoint before the kill")
    r = run_cli("train", "--resume", str(out))
    assert r.returncode == 0, r.stderr
    assert_same_run(reference, out)


# ------------------------------------------------------------------ safety

MALICIOUS = """
import os, pickle
class Boom:
    def __reduce__(self):
        return (os.system, ("touch {marker}",))
with open("{path}", "wb") as f:
    pickle.dump({{"x": Boom()}}, f)
"""


def corrupt_variants(run, tmp_path):
    good = layout.list_checkpoints(run)[-1].read_bytes()
    marker = tmp_path / "pwned"
    variants = {}
    mal = tmp_path / "malicious.safetensors"
    subprocess.run([sys.executable, "-c", MALICIOUS.format(marker=marker, path=mal)], check=True)
    variants["pickle"] = mal.read_bytes()
    torch_pickle = tmp_path / "torch.pt"
    torch.save({"net.actor.x": torch.zeros(1)}, torch_pickle)
    variants["torch.save"] = torch_pickle.read_bytes()
    variants["truncated"] = good[: len(good) // 2]
    variants["empty"] = b""
    variants["garbage"] = os.urandom(4096)
    return variants, marker


def test_bad_checkpoints_are_one_clear_error(tmp_path, reference):
    variants, marker = corrupt_variants(reference, tmp_path)
    for name, data in variants.items():
        path = tmp_path / f"{name}.safetensors"
        path.write_bytes(data)
        r = run_cli("eval", str(reference), "--checkpoint", str(path), "--episodes", "1")
        assert r.returncode == 2, (name, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1, (name, r.stderr)
        # A td3lab file cut short is damaged; anything else is not a td3lab file at all.
        expected = "is damaged" if name == "truncated" else "is not a"
        assert expected in r.stderr, (name, r.stderr)
        assert "Traceback" not in r.stderr
    assert not marker.exists(), "a checkpoint ran code"


def test_malicious_pickle_in_place_of_the_latest_checkpoint(tmp_path, reference):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(reference, run)
    variants, marker = corrupt_variants(reference, tmp_path)
    # a later step than every real checkpoint, so resume picks it
    evil = run / "checkpoints" / "step-000009999.safetensors"
    evil.write_bytes(variants["pickle"])
    (run / "run.json").write_text((run / "run.json").read_text().replace("finished", "running"))
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    r = run_cli("train", "--resume", str(run))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not marker.exists()
    after = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    assert before == after  # nothing overwritten


def test_checkpoint_of_another_network_spec(tmp_path, reference):
    cfg = resolve(
        algo="td3",
        env_id="Pendulum-v1",
        total_steps=350,
        sets=[s for s in SETS if "checkpoint" not in s] + ["network.hidden=[16]"],
    )
    Trainer(cfg, tmp_path / "other", progress=False).run()
    # a checkpoint of [16] placed in a [32, 32] run
    run = tmp_path / "run"
    import shutil

    shutil.copytree(reference, run)
    other = layout.list_checkpoints(tmp_path / "other")[-1]
    shutil.copy(other, run / "checkpoints" / "step-000009999.safetensors")
    r = run_cli("train", "--resume", str(run))
    assert r.returncode == 2 and "different config" in r.stderr
    # wrong shapes inside a file that claims the right config
    loaded = ckpt.read(layout.list_checkpoints(reference)[-1])
    tensors = dict(loaded.tensors)
    tensors["agent/actor/net.weights.0"] = torch.zeros(1, 3, 7)
    bad = tmp_path / "shapes.safetensors"
    ckpt.write(bad, tensors, loaded.metadata)
    r = run_cli("eval", str(reference), "--checkpoint", str(bad), "--episodes", "1")
    assert r.returncode == 2 and "shape" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_checkpoint_asking_for_another_optimizer(tmp_path, reference):
    # The update steps plain Adam; a file whose optimizer settings say amsgrad is refused.
    import json
    import shutil

    run = tmp_path / "run"
    shutil.copytree(reference, run)
    loaded = ckpt.read(layout.list_checkpoints(reference)[-1])
    metadata = dict(loaded.metadata)
    state = json.loads(metadata["state"])
    state["agent"]["critic_optimizer"]["param_groups"][0]["amsgrad"] = True
    metadata["state"] = json.dumps(state)
    ckpt.write(run / "checkpoints" / "step-000009999.safetensors", dict(loaded.tensors), metadata)
    (run / "run.json").write_text((run / "run.json").read_text().replace("finished", "running"))
    r = run_cli("train", "--resume", str(run))
    assert r.returncode == 2 and "not plain Adam" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr


def test_exported_policy_loads_with_the_documented_snippet(tmp_path):
    import re

    from conftest import ROOT

    cfg = resolve(
        algo="td3-new-layers",
        env_id="Pendulum-v1",
        total_steps=400,
        sets=[s for s in SETS if "checkpoint" not in s] + ["learning_starts=100"],
    )
    run = tmp_path / "run"
    Trainer(cfg, run, progress=False).run()
    r = run_cli(
        "export", str(run), "--checkpoint", "last", "--out", str(tmp_path / "policy.safetensors")
    )
    assert r.returncode == 0, r.stderr
    doc = (ROOT / "docs" / "checkpoints.md").read_text()
    snippet = re.search(r"```python\n(.*?)```", doc, re.S).group(1)
    scope: dict = {}
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        exec(snippet, scope)  # the documented code, as a user would paste it
    finally:
        os.chdir(cwd)
    _, agent, _ = load_agent(policy_file(run, "last"))
    obs = torch.randn(32, 3)
    expected = agent.act(obs) * 2.0  # Pendulum's action bounds are ±2
    torch.testing.assert_close(scope["act"](obs), expected, rtol=1e-5, atol=1e-5)


def test_record_and_eval_through_the_cli(tmp_path, reference):
    import imageio.v3 as iio

    gif = tmp_path / "walker.gif"
    r = run_cli("record", str(reference), "--out", str(gif), "--max-frames", "30")
    assert r.returncode == 0, r.stderr
    assert len(iio.imread(gif, index=None)) == 30
    r = run_cli("record", str(reference), "--out", str(tmp_path / "walker.avi"))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "walker.avi").exists()
    r = run_cli("eval", str(reference), "--episodes", "3", "--json")
    assert r.returncode == 0, r.stderr
    import json

    summary = json.loads(r.stdout)
    assert summary["episodes"] == 3 and summary["solved"] is None
    assert summary["return_min"] <= summary["return_mean"] <= summary["return_max"]


def test_a_run_folder_trains_in_one_process_at_a_time(tmp_path):
    out = tmp_path / "run"
    proc = start(out, "--total-steps", "1000000")  # still training while we try
    try:
        wait_for_step(out, proc, 200)
        before = (out / "episodes.csv").read_bytes()
        for args in (["train", "--resume", str(out)], [*TRAIN, "--out", str(out), "--force"]):
            r = run_cli(*args)
            assert proc.poll() is None
            assert r.returncode == 2 and "another process" in r.stderr, r.stderr
        assert (out / "episodes.csv").read_bytes().startswith(before)  # nothing truncated
    finally:
        proc.kill()
        proc.wait()


def test_bipedal_walker_resumes_exactly_mid_episode(tmp_path):
    # Box2D: the episode in progress is rebuilt by replaying its actions in a fresh world.
    train = [
        "train",
        "--algo",
        "td3",
        "--env",
        "BipedalWalker-v3",
        "--seed",
        "1",
        "--total-steps",
        "1500",
        "--set",
        "network.hidden=[32,32]",
        "--set",
        "learning_starts=200",
        "--set",
        "batch_size=32",
        "--set",
        "buffer_size=5000",
        "--set",
        "eval_every=750",
        "--set",
        "eval_episodes=1",
        "--set",
        "log_every=100",
        "--set",
        "checkpoint_every=370",
        # Eager fp32: this tests the replay of Box2D's episode, not the speed modes (whose
        # exact resume tests/test_speed_modes.py tests), and a compile would cost three times.
        "--set",
        "compile=false",
        "--set",
        "precision=fp32",
    ]
    ref = tmp_path / "ref"
    r = run_cli(*train, "--out", str(ref))
    assert r.returncode == 0, r.stderr
    # A checkpoint step at which no episode ends: where episodes end depends on the CPU's
    # arithmetic (a learned policy acts from step 200), so it is read from the reference.
    with open(ref / "episodes.csv") as f:
        ends = {int(r["step"]) for r in csv.DictReader(f)}
    kill_at = next(s for s in (740, 1110, 370) if s not in ends)
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "td3lab", *train, "--out", str(out), "--no-progress"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    deadline = time.time() + 120
    while not any(
        p.name.startswith(f"step-{kill_at:09d}")
        for p in (out / "checkpoints").glob("*")
        if (out / "checkpoints").is_dir()
    ):
        assert proc.poll() is None and time.time() < deadline
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    latest = load_file(layout.list_checkpoints(out)[-1])
    assert latest["episode/actions"].shape[0] > 0  # the kill left an episode half done
    r = run_cli("train", "--resume", str(out))
    assert r.returncode == 0, r.stderr
    assert "did not replay" not in r.stderr
    assert_same_run(ref, out)


def test_a_log_from_before_a_new_column_resumes_with_it(tmp_path, reference):
    """evals.csv written before truncated_fraction existed: the resumed run adds the column,
    empty in the old rows and filled in the new ones, and every other value is unchanged."""
    out = tmp_path / "run"
    proc = start(out)
    wait_for_step(out, proc, 1300)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    drop_column(out / "evals.csv", "truncated_fraction")
    saw = int(layout.list_checkpoints(out)[-1].name[5:14])
    r = run_cli("train", "--resume", str(out))
    assert r.returncode == 0, r.stderr
    got, want = rows(out / "evals.csv"), rows(reference / "evals.csv")
    assert [int(g["step"]) for g in got] == [int(w["step"]) for w in want]
    for g, w in zip(got, want, strict=True):
        before = int(g["step"]) <= saw
        assert g["truncated_fraction"] == ("" if before else w["truncated_fraction"])
        assert {k: v for k, v in g.items() if k != "truncated_fraction"} == {
            k: v for k, v in w.items() if k != "truncated_fraction"
        }
    assert any(g["truncated_fraction"] == "1.0" for g in got)  # Pendulum only truncates


# ---------------------------------------------------------------- extending a run
def train_tiny(out, total, *sets):
    """RESUME_TRAIN's run, eager (compile=false: seconds, not a compile), to `total` steps."""
    argv = [*TRAIN[: TRAIN.index("--total-steps")], "--total-steps", str(total)]
    for item in [*SETS, "compile=false", *sets]:
        argv += ["--set", item]
    return run_cli(*argv, "--out", str(out))


def snapshot(folder):
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_finished_run_extended_is_the_run_trained_that_long(tmp_path):
    """Trained to 500 steps, then `--resume --total-steps 1000`: the rows, every tensor
    of the final checkpoint and of best.safetensors of the run trained to 1,000 from the
    start; config.json and run.json say 1,000."""
    long, short = tmp_path / "long", tmp_path / "short"
    assert train_tiny(long, 1000).returncode == 0
    r = train_tiny(short, 500)
    assert r.returncode == 0, r.stderr
    assert layout.read_status(short).finished(500)
    r = run_cli("train", "--resume", str(short), "--total-steps", "1000")
    assert r.returncode == 0, r.stderr
    assert f"extending {short} from 500 to 1,000 steps" in r.stderr
    assert_same_run(long, short)
    for want, got in (
        (layout.list_checkpoints(long)[-1], layout.list_checkpoints(short)[-1]),
        (long / layout.BEST, short / layout.BEST),
    ):
        want, got = load_file(want), load_file(got)
        assert want.keys() == got.keys()
        assert all(torch.equal(want[k], got[k]) for k in want)
    assert layout.read_config(short) == layout.read_config(long)
    status = layout.read_status(short)
    assert status.finished(1000) and status.get("resumed_from_step") == 500


def test_a_run_is_neither_shortened_nor_extended_past_an_odd_final_evaluation(tmp_path):
    """A smaller --total-steps, and a larger one for a run whose final evaluation came at a
    step that is no multiple of eval_every (600 with eval_every 500: a run trained longer
    never evaluates at 600): one line, exit 2, and not a byte of the folder changed."""
    run = tmp_path / "run"
    r = train_tiny(run, 600)
    assert r.returncode == 0, r.stderr
    before = snapshot(run)
    for total, reason in (("400", "would shorten it"), ("1000", "eval_every=500")):
        r = run_cli("train", "--resume", str(run), "--total-steps", total)
        assert r.returncode == 2, r.stderr
        assert r.stderr.count("\n") == 1 and reason in r.stderr, r.stderr
        assert snapshot(run) == before
    # killed while it wrote its final checkpoint: the evaluation at 600 (and the best policy
    # it saved) are on disk, though the latest checkpoint is from before it
    layout.list_checkpoints(run)[-1].unlink()
    assert layout.resume_step(run) < 600
    before = snapshot(run)
    r = run_cli("train", "--resume", str(run), "--total-steps", "1000")
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "eval_every=500" in r.stderr and snapshot(run) == before


def add_column(path, name):
    """A log as a newer td3lab, with one more column, writes it."""
    lines = path.read_text().splitlines()
    path.write_text("".join(f"{line},{name if i == 0 else ''}\n" for i, line in enumerate(lines)))


def test_an_extension_that_cannot_go_on_changes_nothing(tmp_path):
    """A diverged run (extended, it would diverge again at the same step) and a log with a
    column this td3lab does not write are refused in one line, exit 2, before any file of
    the run changes (here: a kill's leftover temporary file, which resuming removes)."""
    import json

    run = tmp_path / "run"
    r = train_tiny(run, 500)
    assert r.returncode == 0, r.stderr
    (run / ".config.json.1234.tmp").write_text("{")
    status_file = run / layout.STATUS
    status = json.loads(status_file.read_text())
    cases = (
        (lambda: status_file.write_text(json.dumps(
            {**status, "status": "diverged", "diverged_at_step": 400})),
         "diverged at step 400"),
        (lambda: (status_file.write_text(json.dumps(status)),
                  add_column(run / "train.csv", "newer")),
         "columns this td3lab does not write (newer)"),
    )  # fmt: skip
    for change, reason in cases:
        change()
        before = snapshot(run)
        r = run_cli("train", "--resume", str(run), "--total-steps", "1000")
        assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
        assert reason in r.stderr and snapshot(run) == before, r.stderr


def test_a_resumed_run_keeps_the_precision_it_trained_with(tmp_path):
    """A run with precision=auto whose run.json says it trained in the precision `auto`
    does not pick here (as if trained on another CPU) resumes in that precision, and says
    so; a run.json naming no precision td3lab computes in is refused in one line."""
    import json

    from td3lab.algo import fast

    run = tmp_path / "run"
    r = train_tiny(run, 400, "precision='auto'", "checkpoint_every=0", "eval_every=200")
    assert r.returncode == 0, r.stderr
    here = fast.resolve_precision("auto", torch.device("cpu"))
    other = {"fp32": "bf16", "bf16": "fp32"}[here]
    assert layout.read_status(run).get("precision") == here
    status_file = run / layout.STATUS
    status = json.loads(status_file.read_text())
    status_file.write_text(json.dumps({**status, "precision": other}))

    trainer = Trainer.open_run(run, progress=False)
    try:
        assert trainer.agent.precision == other
        assert trainer.notes == [
            f"trained in {other}; resuming in {other} (precision=auto would pick {here} on "
            "this machine)"
        ]
    finally:
        trainer.close_logs()
    r = run_cli("train", "--resume", str(run), "--total-steps", "600")
    assert r.returncode == 0, r.stderr
    assert f"precision=auto would pick {here}" in r.stderr
    assert layout.read_status(run).get("precision") == other  # what the update ran in
    assert layout.read_config(run)["precision"] == "auto"  # the config stays as asked

    status_file.write_text(json.dumps({**status, "precision": "fp16"}))
    r = run_cli("train", "--resume", str(run))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "fp16" in r.stderr, r.stderr

    status_file.write_text("{")  # unreadable: what it trained in is unknown, and said so
    trainer = Trainer.open_run(run, progress=False)
    try:
        assert trainer.agent.precision == here
        assert trainer.notes == [
            f"run.json is not valid JSON, so the arithmetic it trained with is unknown; "
            f"resuming in {here}, what precision=auto picks here"
        ]
    finally:
        trainer.close_logs()


def test_tensorboard_keeps_the_events_up_to_the_checkpoint_resumed_from(tmp_path):
    """Resumed from its checkpoint at step 1000 after a kill (the later ones gone), a run's
    TensorBoard scalars are each step's once: the killed run's past 1000 are purged, and
    the evaluation at 1000, made before that checkpoint, is kept."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from td3lab.config import resolve

    sets = ["network.hidden=[16]", "batch_size=16", "learning_starts=100", "log_every=100",
            "eval_every=500", "eval_episodes=1", "checkpoint_every=500", "keep_checkpoints=5",
            "compile=false", "precision=fp32"]  # fmt: skip
    cfg = resolve(algo="td3", env_id="Pendulum-v1", seed=1, total_steps=1500, sets=sets)
    run = tmp_path / "run"
    Trainer(cfg, run, progress=False).run()
    for path in layout.list_checkpoints(run):
        if layout.checkpoint_step(path.name) > 1000:
            path.unlink()
    resumed = Trainer.resume(run, progress=False)
    assert resumed.step == 1000
    resumed.run()
    events = EventAccumulator(str(run / layout.TENSORBOARD))
    events.Reload()
    steps = [e.step for e in events.Scalars("eval/return_mean")]
    assert steps == [500, 1000, 1500]
    train = [e.step for e in events.Scalars("train/critic_loss")]
    assert train == sorted(train) and len(train) == len(set(train)) == 14

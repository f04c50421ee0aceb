"""`td3lab compare --backend ray` on a real two-node Ray cluster started on 127.0.0.1.

The cluster (a head node and a worker node, each `ray start --block` with its own ports,
temporary folder and one CPU) is started once for the module and stopped at the end, killed
if it does not stop. Every wait is bounded. Without Ray installed these tests skip, except
the one that checks what `--backend ray` says then.
"""

from __future__ import annotations

import csv
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from conftest import run_cli

from td3lab.cli import main

# One xdist worker runs this file: its tests share the module's two-node `cluster`.
pytestmark = pytest.mark.xdist_group("ray")

ROOT = Path(__file__).resolve().parents[1]
RUNS = ["ddpg__seed0", "ddpg__seed1", "td3__seed0", "td3__seed1"]
# 2 presets × 2 seeds on Pendulum-v1, a few thousand steps each, small networks; a
# checkpoint every 500 steps, so that a run has several before it ends. Random actions (fast)
# to step 2,000, where the kills and the Ctrl-C below come, then 2,000 steps of learning:
# the time the tests need to act while the runs train.
SWEEP = [
    "--algos", "ddpg,td3", "--seeds", "0,1", "--env", "Pendulum-v1", "--total-steps", "4000",
    "--set", "network.hidden=[32,32]", "--set", "learning_starts=2000",
    "--set", "buffer_size=5000", "--set", "batch_size=32", "--set", "eval_every=1000",
    "--set", "eval_episodes=1", "--set", "checkpoint_every=500", "--set", "log_every=500",
    # Plain eager fp32 whatever the defaults: this tests the backend, not the speed options.
    "--set", "compile=false", "--set", "precision=fp32",
    "--threads", "1",
]  # fmt: skip
# The tests of one task per run schedule runs one by one; the population test asks for them.
PER_RUN = ["--population", "off"]
POPULATIONS = ["--population", "on"]
VOLATILE = {"wall_time", "updates_per_s"}  # the columns that differ between identical runs


def _free_ports(n: int) -> list[int]:
    socks = []
    for _ in range(n):
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        socks.append(s)
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


@dataclass
class Cluster:
    address: str
    env: dict[str, str]  # for the drivers: PYTHONPATH, no RAY_ADDRESS, no token auth
    tmp: Path  # TMPDIR of both nodes: where the tasks' run folders live while they train
    tag: str  # in the environment of every process the cluster starts


def _processes_tagged(tag: str) -> list[int]:
    """The processes whose environment carries this test's tag: those it started."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            environ = (entry / "environ").read_bytes()
        except OSError:
            continue
        if f"TD3LAB_TEST_CLUSTER={tag}".encode() in environ.split(b"\0"):
            found.append(int(entry.name))
    return found


def _wait_for_line(log: Path, proc: subprocess.Popen, text: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if log.exists() and text in log.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            raise RuntimeError(f"ray start exited {proc.returncode}: {log.read_text()[-2000:]}")
        time.sleep(0.2)
    raise TimeoutError(f"no '{text}' in {log} after {timeout} s: {log.read_text()[-2000:]}")


@pytest.fixture(scope="module")
def cluster() -> Iterator[Cluster]:
    pytest.importorskip("ray")
    if not Path("/proc").is_dir():
        pytest.skip("the cluster test finds its processes through /proc (Linux)")
    tag = uuid.uuid4().hex
    base = Path(tempfile.mkdtemp(prefix="rt-", dir="/tmp"))  # short: Ray's socket paths
    work = base / "tmp"
    work.mkdir()
    src = str(ROOT / "src")
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    env.update(
        PYTHONPATH=os.pathsep.join([src, *filter(None, [os.environ.get("PYTHONPATH")])]),
        RAY_USAGE_STATS_ENABLED="0",
        RAY_AUTH_MODE="disabled",
        OMP_NUM_THREADS="1",
    )
    node_env = dict(env, TMPDIR=str(work), TD3LAB_TEST_CLUSTER=tag)
    ray_cli = [sys.executable, "-m", "ray.scripts.scripts", "start", "--block"]
    procs: list[subprocess.Popen] = []

    def start(name: str, extra: list[str]) -> tuple[subprocess.Popen, Path]:
        ports = _free_ports(6)
        log = base / f"{name}.log"
        cmd = [
            *ray_cli, *extra, "--temp-dir", str(base / name),
            "--node-ip-address", "127.0.0.1", "--num-cpus", "1", "--num-gpus", "0",
            "--object-store-memory", str(100 * 2**20), "--disable-usage-stats",
            "--node-manager-port", str(ports[0]), "--object-manager-port", str(ports[1]),
            "--dashboard-agent-listen-port", str(ports[2]),
            "--dashboard-agent-grpc-port", str(ports[3]),
            "--runtime-env-agent-port", str(ports[4]), "--metrics-export-port", str(ports[5]),
        ]  # fmt: skip
        with open(log, "w") as f:
            proc = subprocess.Popen(
                cmd, stdout=f, stderr=subprocess.STDOUT, env=node_env, start_new_session=True
            )
        procs.append(proc)
        return proc, log

    try:
        port, client, dashboard = _free_ports(3)
        head, head_log = start(
            "head",
            ["--head", "--port", str(port), "--ray-client-server-port", str(client),
             "--dashboard-port", str(dashboard), "--include-dashboard=false"],
        )  # fmt: skip
        _wait_for_line(head_log, head, "Ray runtime started", 120)
        address = f"127.0.0.1:{port}"
        worker, worker_log = start("worker", ["--address", address])
        _wait_for_line(worker_log, worker, "Ray runtime started", 120)
        yield Cluster(address, env, work, tag)
    finally:
        for proc in reversed(procs):  # the worker node first, then the head
            with_signal(proc, signal.SIGTERM)
        deadline = time.monotonic() + 5  # then killed: nothing of theirs is kept
        for proc in procs:
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with_signal(proc, signal.SIGKILL)
                proc.wait(timeout=30)
        for proc in procs:
            with_signal(proc, signal.SIGKILL)  # what is left of each node's process group
        time.sleep(1)
        for pid in _processes_tagged(tag):  # Ray workers run in sessions of their own
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        shutil.rmtree(base, ignore_errors=True)


def with_signal(proc: subprocess.Popen, signum: int) -> None:
    try:
        os.killpg(proc.pid, signum)  # the node's own process group, started by this test
    except (ProcessLookupError, PermissionError):
        pass


def compare_cmd(out: Path, *extra: str, population: bool = False) -> list[str]:
    per_run = POPULATIONS if population else PER_RUN
    return [sys.executable, "-m", "td3lab", "compare", *SWEEP, *per_run, "--out", str(out),
            *extra]  # fmt: skip


def rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k not in VOLATILE} for r in csv.DictReader(f)]


def _train_processes(tmp: Path, run: str) -> list[tuple[int, int]]:
    """(pid, parent pid) of each `td3lab train` training `run` in a task's folder."""
    found = []
    marker = f"{tmp}/td3lab-ray/{run}."
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().decode(errors="replace").split("\0")
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        if "train" in argv and any(a.startswith(marker) for a in argv):
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            found.append((int(entry.name), ppid))
    return found


def _running(pid: int) -> bool:
    """Whether the process runs (a zombie waiting to be reaped does not)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] not in "ZX"
    except (OSError, IndexError):
        return False


def _newest_checkpoint(folder: Path) -> int:
    steps = [int(m.group(1)) for p in folder.glob("checkpoints/step-*.safetensors")
             if (m := re.match(r"step-(\d+)\.", p.name))]  # fmt: skip
    return max(steps, default=0)


def _finished(folder: Path) -> bool:
    try:
        return '"finished"' in (folder / "run.json").read_text()
    except OSError:
        return False


# ---------------------------------------------------------------------------------- tests


def test_without_ray_one_line_says_how_to_install(tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now fails, as without Ray
    out = tmp_path / "sweep"
    assert main(["compare", "--algos", "td3", "--backend", "ray", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install -c constraints.txt -e '.[ray]'" in err, err
    assert not out.exists()


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--address", "auto"], "--address applies to --backend ray only"),
        (["--max-concurrent", "2"], "--max-concurrent applies to --backend ray only"),
        (["--backend", "ray", "--workers", "2"], "--workers applies to --backend local"),
    ],
)
def test_options_of_the_other_backend_are_refused(tmp_path, capsys, extra, message) -> None:
    out = tmp_path / "sweep"
    assert main(["compare", "--algos", "td3", "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert not out.exists()


def test_files_are_written_in_an_order_that_keeps_the_folder_resumable(
    tmp_path, monkeypatch
) -> None:
    from td3lab.runfolder import transfer

    folder = tmp_path / "run"
    (folder / "checkpoints").mkdir(parents=True)
    (folder / "checkpoints" / "step-000000500.safetensors").write_bytes(b"old")
    (folder / "checkpoints" / "step-000001000.safetensors").write_bytes(b"kept")
    (folder / "checkpoints" / ".step-000001500.safetensors.abc.tmp").write_bytes(b"partial")
    (folder / ".lock").write_text("")
    written: list[str] = []
    real = transfer.atomic_write_bytes
    monkeypatch.setattr(
        transfer,
        "atomic_write_bytes",
        lambda path, data: (written.append(Path(path).relative_to(folder).as_posix()),
                            real(path, data)),
    )  # fmt: skip
    files = {
        "run.json": b"{}",
        "checkpoints/step-000001500.safetensors": b"new",
        "episodes.csv": b"step\n1\n",
        "tb/events.out.tfevents.1": b"tb",
    }
    kept = ["step-000001000.safetensors", "step-000001500.safetensors"]
    transfer.write_files(folder, files, kept)
    # The CSVs and the rest, then the checkpoint, then run.json; the old checkpoint goes.
    assert written[-2:] == ["checkpoints/step-000001500.safetensors", "run.json"]
    assert set(written[:2]) == {"episodes.csv", "tb/events.out.tfevents.1"}
    assert transfer.checkpoint_names(folder) == kept
    # What a retried task receives: the newest checkpoint and the rest, no lock, no temporary.
    snapshot = transfer.folder_snapshot(folder)
    assert sorted(snapshot) == ["checkpoints/step-000001500.safetensors", "episodes.csv",
                                "run.json", "tb/events.out.tfevents.1"]  # fmt: skip
    for bad in ("../escape", "/etc/passwd", "a/../../b"):
        with pytest.raises(ValueError):
            transfer.write_files(folder, {bad: b"x"}, None)
    assert not (tmp_path / "escape").exists()


def test_ctrl_c_while_the_driver_writes_what_it_took_loses_nothing(monkeypatch) -> None:
    """The hub lets go of its messages when the driver takes them, and a task counts a file
    as sent once the hub has it: a Ctrl-C between the take and the writes would leave --out
    with a checkpoint that has seen more rows than its CSVs hold. The driver writes all it
    took, then stops; a second Ctrl-C stops it at once."""
    from td3lab.sweep import ray as backend
    from td3lab.sweep.ray import driver

    taken = [[("push", "run", "a1", {"n": 1}), ("push", "run", "a1", {"n": 2})], []]
    sweep = object.__new__(backend.Sweep)
    sweep.hub = type("Hub", (), {"take": type("Take", (), {"remote": lambda _: taken.pop(0)})()})
    sweep.states = {"run": object()}
    written: list[int] = []

    def on_push(st: object, attempt: str, payload: dict) -> None:
        if payload["n"] == 1:
            os.kill(os.getpid(), signal.SIGINT)
        written.append(payload["n"])

    sweep._on_push = on_push
    monkeypatch.setattr(driver.ray, "get", lambda ref, timeout=None: ref)
    before = signal.getsignal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt):
        sweep._drain()
    assert written == [1, 2]
    assert signal.getsignal(signal.SIGINT) is before

    reached: list[int] = []
    with pytest.raises(KeyboardInterrupt), backend.interrupts_held():
        os.kill(os.getpid(), signal.SIGINT)
        reached.append(1)
        os.kill(os.getpid(), signal.SIGINT)
        reached.append(2)
    assert reached == [1]


def test_address_pointing_at_nothing_is_one_line_and_exit_2(tmp_path) -> None:
    pytest.importorskip("ray")
    (port,) = _free_ports(1)  # nothing listens there
    out = tmp_path / "sweep"
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    env["PYTHONPATH"] = str(ROOT / "src")
    started = time.monotonic()
    r = subprocess.run(
        compare_cmd(out, "--backend", "ray", "--address", f"127.0.0.1:{port}"),
        capture_output=True, text=True, timeout=120, env=env,
    )  # fmt: skip
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("td3lab: error: "), r.stderr
    assert f"no Ray cluster answers at 127.0.0.1:{port}" in lines[0]
    assert not out.exists()
    assert time.monotonic() - started < 120


@pytest.mark.slow
def test_sweep_on_two_nodes_survives_ctrl_c_and_killed_tasks(cluster: Cluster, tmp_path) -> None:
    """The comparison of the issue: the same CSVs as the local backend, although the driver
    is interrupted once and two running tasks are killed (a Ray worker process, and a
    training process), each resumed from its last checkpoint."""
    env = cluster.env
    # Streamed back, as without a shared filesystem: the nodes here could see --out.
    ray_args = ["--backend", "ray", "--address", cluster.address, "--transfer", "stream",
                "--progress-every", "2"]  # fmt: skip
    out = tmp_path / "ray"

    # Phase 1: Ctrl-C on the driver once the first checkpoint has reached --out.
    driver = subprocess.Popen(
        compare_cmd(out, *ray_args),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 180
        # Both runs of the first wave (one per node) have sent a checkpoint back.
        while sum(_newest_checkpoint(out / r) > 0 for r in RUNS) < 2:
            assert driver.poll() is None, driver.communicate()
            assert time.monotonic() < deadline, "no checkpoint reached --out"
            time.sleep(0.1)
        driver.send_signal(signal.SIGINT)
        stdout, stderr = driver.communicate(timeout=120)
    finally:
        if driver.poll() is None:
            driver.kill()
            driver.wait()
    assert driver.returncode == 130, stdout + stderr
    assert "Rerun the same command to continue" in stderr
    started = [r for r in RUNS if (out / r).exists()]
    assert len(started) == 2, started  # one CPU per node: two runs at a time
    for r in started:
        status = (out / r / "run.json").read_text()
        assert '"interrupted"' in status, (r, status, stdout, stderr)  # stopped by the cancel
        assert _newest_checkpoint(out / r) > 0
    assert not [p for r in RUNS for p in _train_processes(cluster.tmp, r)]

    # The local backend's results, to compare with (run while nothing else trains), from
    # this process: its trainings are processes of their own.
    local = tmp_path / "local"
    r = run_cli(*compare_cmd(local, "--workers", "2")[3:])
    assert r.returncode == 0, r.stdout + r.stderr

    # Phase 2: the same command again; kill a Ray worker running one task and the training
    # process of another, each once it has sent a checkpoint back.
    victims = [r for r in RUNS if r not in started][:2]
    assert len(victims) == 2, started
    killed: dict[str, tuple[str, int, int]] = {}  # run: (what was killed, step, training pid)
    errors: list[str] = []

    def killer(stop: threading.Event) -> None:
        while not stop.is_set() and len(killed) < len(victims):
            for run, how in zip(victims, ("worker", "training"), strict=True):
                if run in killed or _finished(out / run):
                    continue
                step = _newest_checkpoint(out / run)
                procs = _train_processes(cluster.tmp, run)
                if step >= 1000 and len(procs) == 1:
                    pid, ppid = procs[0]
                    if how == "worker":
                        parent = Path(f"/proc/{ppid}/cmdline").read_bytes().decode()
                        if not parent.startswith("ray::"):  # not the Ray worker: stop
                            errors.append(f"parent of the training is {parent!r}")
                            return
                        os.kill(ppid, signal.SIGKILL)
                    else:
                        os.kill(pid, signal.SIGKILL)
                    killed[run] = (how, step, pid)
            time.sleep(0.05)

    stop = threading.Event()
    thread = threading.Thread(target=killer, args=(stop,), daemon=True)
    thread.start()
    try:
        r = subprocess.run(
            compare_cmd(out, *ray_args), capture_output=True, text=True, timeout=400, env=env
        )
    finally:
        stop.set()
        thread.join(timeout=10)
    print(r.stdout, r.stderr)  # shown when the test fails
    for log in sorted((out / "logs").glob("*.log")):
        print(f"--- {log.name}\n{log.read_text()[-3000:]}")
    assert not errors, errors
    assert r.returncode == 0, r.stdout + r.stderr
    assert set(killed) == set(victims), (killed, r.stdout)
    assert "4 trained, 0 skipped" in r.stdout, r.stdout
    assert len(re.findall(r"^\[\d/4\] (ddpg|td3) seed [01]: finished", r.stdout, re.M)) == 4
    # Progress: one line per running run, with steps, steps/s and the last evaluation.
    assert re.search(r"^  td3 seed [01]: [\d,]+/4,000 steps, [\d,]+ steps/s, last eval -?\d",
                     r.stdout, re.M), r.stdout  # fmt: skip

    # Each killed run resumed from the checkpoint it had sent, not from step 0; the summary
    # says so, and so do its files.
    for run, (how, step, pid) in killed.items():
        label = run.replace("__seed", " seed ")
        note = re.search(rf"^  retried: {label}: (.*)$", r.stdout, re.M)
        assert note, r.stdout
        resumed = re.findall(r"attempt 2 on [^;]* from step ([\d,]+)", note.group(1))
        assert resumed and int(resumed[0].replace(",", "")) >= step, note.group(1)
        lost = "worker process or node was lost" if how == "worker" else "SIGKILL"
        assert lost in note.group(1), note.group(1)
        status = (out / run / "run.json").read_text()
        resumed_from = int(re.search(r'"resumed_from_step": (\d+)', status).group(1))
        assert resumed_from == int(resumed[0].replace(",", "")) >= 1000
        log = (out / "logs" / f"{run}.log").read_text()
        assert log.count("=== ") == 2 and f"resuming {cluster.tmp}" in log, log
        assert not _running(pid)  # the killed worker's training died with it
    # The runs stopped in phase 1 resumed too.
    for run in started:
        assert "resuming" in (out / "logs" / f"{run}.log").read_text()
        assert f"{run.replace('__seed', ' seed ')} on " in r.stdout

    # Same results as the local backend: nothing lost, nothing written twice.
    for run in RUNS:
        assert _finished(out / run), run
        for name in ("episodes.csv", "evals.csv", "train.csv"):
            got, want = rows(out / run / name), rows(local / run / name)
            assert got == want, (run, name, len(got), len(want))
        assert sorted(p.name for p in (out / run).iterdir()) == sorted(
            p.name for p in (local / run).iterdir() if p.name != ".lock"
        )
        assert sorted(p.name for p in (out / run / "checkpoints").iterdir()) == sorted(
            p.name for p in (local / run / "checkpoints").iterdir()
        )
    # Both nodes trained, and no task left a training or a folder behind.
    nodes = set(re.findall(r"\(node ([0-9a-f]{8})\)", r.stdout))
    assert len(nodes) == 2, r.stdout
    assert not [p for run in RUNS for p in _train_processes(cluster.tmp, run)]
    assert not list((cluster.tmp / "td3lab-ray").glob("*__seed*"))

    # Rerunning finds everything finished and trains nothing, without even connecting.
    r = subprocess.run(
        compare_cmd(out, "--backend", "ray", "--address", "127.0.0.1:1"),
        capture_output=True, text=True, timeout=120, env=env,
    )  # fmt: skip
    assert r.returncode == 0 and "0 trained, 4 skipped" in r.stdout, r.stdout + r.stderr


def test_a_training_killed_with_no_retry_left_is_judged_by_its_signal(
    cluster: Cluster, tmp_path
) -> None:
    """With --max-retries 0, a training SIGTERMed from outside is stopped (it checkpoints, and
    the next compare resumes it) and a SIGKILLed one failed, as with the local backend."""
    out = tmp_path / "noretry"
    cmd = compare_cmd(out, "--backend", "ray", "--address", cluster.address,
                      "--transfer", "stream", "--max-retries", "0")  # fmt: skip
    cmd[cmd.index("ddpg,td3")] = "td3"
    victims = {"td3__seed0": signal.SIGTERM, "td3__seed1": signal.SIGKILL}
    killed: set[str] = set()

    def killer(stop: threading.Event) -> None:
        while not stop.is_set() and len(killed) < len(victims):
            for run, signum in victims.items():
                procs = _train_processes(cluster.tmp, run)
                if run not in killed and _newest_checkpoint(out / run) >= 1000 and procs:
                    os.kill(procs[0][0], signum)
                    killed.add(run)
            time.sleep(0.05)

    stop = threading.Event()
    thread = threading.Thread(target=killer, args=(stop,), daemon=True)
    thread.start()
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=cluster.env)
    finally:
        stop.set()
        thread.join(timeout=10)
    assert killed == set(victims), r.stdout + r.stderr
    assert r.returncode == 1, r.stdout + r.stderr
    assert re.search(r"^\[\d/2\] td3 seed 0: stopped by a signal at [\d,]+/4,000", r.stdout, re.M)
    assert re.search(r"^\[\d/2\] td3 seed 1: FAILED \(exit -9, .*SIGKILL", r.stdout, re.M)
    assert "0 trained, 0 skipped (already finished), 1 stopped, 1 failed" in r.stdout, r.stdout
    assert '"interrupted"' in (out / "td3__seed0" / "run.json").read_text()


def test_shared_out_trains_in_place_one_run_at_a_time(cluster: Cluster, tmp_path) -> None:
    """Where the nodes see --out (here: one machine), --transfer shared writes in place;
    --max-concurrent 1 runs one task at a time although the cluster has room for two."""
    out = tmp_path / "shared"
    cmd = compare_cmd(out, "--backend", "ray", "--address", cluster.address,
                      "--transfer", "shared", "--max-concurrent", "1")  # fmt: skip
    cmd[cmd.index("ddpg,td3")] = "td3"
    cmd[cmd.index("4000")] = "1500"
    cmd[cmd.index("learning_starts=2000")] = "learning_starts=500"  # 1,000 updates each
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=cluster.env)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "2 trained" in r.stdout and r.stdout.count("(shared --out)") == 2, r.stdout
    order = re.findall(r"^(?:  started (td3 seed \d)|\[\d/2\] (td3 seed \d): finished)",
                       r.stdout, re.M)  # fmt: skip
    events = [f"start {a}" if a else f"end {b}" for a, b in order]
    first, second = (
        ("td3 seed 0", "td3 seed 1") if "0" in events[0] else ("td3 seed 1", "td3 seed 0")
    )
    want = [f"start {first}", f"end {first}", f"start {second}", f"end {second}"]
    assert events == want, r.stdout  # the second starts only after the first has ended
    for run in ("td3__seed0", "td3__seed1"):
        log = (out / "logs" / f"{run}.log").read_text()
        assert f"--out {out.resolve() / run}" in log, log  # trained in place
        assert _finished(out / run) and _newest_checkpoint(out / run) == 1500
    assert not list((out / "logs").glob(".ray-shared-*"))  # the marker is gone


def test_a_population_is_one_task_and_gives_the_local_backends_runs(
    cluster: Cluster, tmp_path
) -> None:
    """ddpg's two seeds and td3's two seeds: two populations, one Ray task each, streamed
    back member by member; a training process killed after a checkpoint reached --out is
    retried from there. The CSVs are the local backend's populations'."""
    out, local = tmp_path / "ray", tmp_path / "local"

    def cmd(folder: Path, *extra: str) -> list[str]:
        argv = compare_cmd(folder, *extra, population=True)
        argv[argv.index("4000")] = "2000"  # a checkpoint every 500: four before the end
        argv[argv.index("learning_starts=2000")] = "learning_starts=500"
        return argv

    r = run_cli(*cmd(local, "--workers", "1")[3:])  # from this process, as above
    assert r.returncode == 0, r.stdout + r.stderr
    killed: list[int] = []

    def killer(stop: threading.Event) -> None:
        while not stop.is_set() and not killed:
            procs = _train_processes(cluster.tmp, "td3__seed0+1")
            if _newest_checkpoint(out / "td3__seed1") >= 1000 and len(procs) == 1:
                os.kill(procs[0][0], signal.SIGKILL)
                killed.append(procs[0][0])
            time.sleep(0.05)

    stop = threading.Event()
    thread = threading.Thread(target=killer, args=(stop,), daemon=True)
    thread.start()
    try:
        r = subprocess.run(
            cmd(out, "--backend", "ray", "--address", cluster.address, "--transfer", "stream"),
            capture_output=True, text=True, timeout=400, env=cluster.env,
        )  # fmt: skip
    finally:
        stop.set()
        thread.join(timeout=10)
    print(r.stdout, r.stderr)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "populations: 2 job(s) of 2, 2 run(s)" in r.stdout
    assert killed and "retried: td3 seed 0" in r.stdout
    assert "4 trained, 0 skipped" in r.stdout
    for job in ("ddpg__seed0+1", "td3__seed0+1"):
        log = (out / "logs" / f"{job}.log").read_text()
        assert "as one population" in log, log
    for run in RUNS:
        assert _finished(out / run), run
        for name in ("episodes.csv", "evals.csv", "train.csv"):
            assert rows(out / run / name) == rows(local / run / name), (run, name)
    assert not list((cluster.tmp / "td3lab-ray").glob("*__seed*"))

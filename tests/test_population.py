"""Populations (`algo.population`, `train.population`): K agents as one computation give
each agent the update it would make alone, and a population run is exact and resumable."""

import re

import numpy as np
import pytest
import torch
from conftest import diverging_compare

from td3lab.algo.agent import TD3Agent
from td3lab.algo.population import PopulationAgent
from td3lab.algo.td3 import Batch
from td3lab.config import resolve

# One xdist worker runs this file: its tests share the module's `reference` population.
pytestmark = pytest.mark.xdist_group("population")

OBS, ACT, B = 6, 3, 32


def make_agents(algo, seeds_lrs, *sets, mode=("fp32", False)):
    agents = []
    for seed, lr, tau in seeds_lrs:
        cfg = resolve(
            algo=algo,
            seed=seed,
            sets=[
                "network.hidden=[32,24]",
                f"precision='{mode[0]}'",
                f"compile={'true' if mode[1] else 'false'}",
                f"actor_lr={lr}",
                f"critic_lr={lr * 2}",
                f"tau={tau}",
                *sets,
            ],
        )
        torch.manual_seed(seed)
        agents.append(TD3Agent(cfg, OBS, ACT, torch.device("cpu")))
    return agents


def batches(k, seed):
    g = torch.Generator().manual_seed(seed)
    return [
        Batch(
            torch.randn(B, OBS, generator=g),
            torch.rand(B, ACT, generator=g) * 2 - 1,
            torch.randn(B, generator=g),
            torch.randn(B, OBS, generator=g),
            (torch.rand(B, generator=g) < 0.1).float(),
        )
        for _ in range(k)
    ]


def stack(bs):
    return Batch(*(torch.stack(f) for f in zip(*bs, strict=True)))


MEMBERS = [(0, 1e-3, 0.005), (1, 3e-4, 0.01), (2, 2e-3, 0.05)]
# TD7's target parts and LAP (each member its own τ on its targets every 3 updates).
TD7_PARTS = ["lap=true", "target_value_clip=true", "target_update_every=3", "actor_q='mean'"]


@pytest.mark.parametrize(
    "algo,sets,updates",
    [
        ("td3", [], 4),
        ("ddpg", [], 4),
        ("td3-3c", [], 4),
        ("td3-3c", ["target_critics=2"], 4),
        ("td3", ["gamma=0.9", "target_policy_noise=0.3", "target_noise_clip=0.4"], 4),
        ("td3-new-layers", ["network.hidden=[32,24]"], 1),
        ("td3", TD7_PARTS, 7),
    ],
)
def test_population_update_equals_separate_updates(algo, sets, updates):
    """fp32 eager: population updates on given batches = each agent's updates alone.

    With batch norm, one update: the biases of the layers that batch norm follows have a
    gradient that is zero but for rounding, which Adam turns into steps of up to lr in
    either direction, so they are held to lr and everything else to 1e-5."""
    solo = make_agents(algo, MEMBERS, *sets)
    pop_agents = make_agents(algo, MEMBERS, *sets)
    pop = PopulationAgent(pop_agents)
    for u in range(updates):
        bs = batches(len(MEMBERS), seed=u)
        for agent, b in zip(solo, bs, strict=True):
            agent.update(b)
        pop.update(stack(bs))
        assert all(a.target_updated == pop.target_updated for a in solo)
        if pop.priorities is not None:  # LAP: row k is agent k's
            for i, alone in enumerate(solo):
                assert torch.allclose(pop.priorities[i], alone.priorities, atol=1e-5)
    hidden = len(solo[0].cfg.network.hidden)
    norm_biases = (
        {f"net.biases.{j}" for j in range(hidden)} if solo[0].cfg.network.batch_norm else set()
    )
    for i, (alone, member) in enumerate(zip(solo, pop_agents, strict=True)):
        pop.write_member(i)
        a, m = alone.state_dict(), member.state_dict()
        for name in ("actor", "critics", "actor_target", "critics_target"):
            for key, t in a[name].items():
                lr = alone.cfg.actor_lr if name.startswith("actor") else alone.cfg.critic_lr
                atol = 1.01 * lr if key in norm_biases else 1e-5
                assert torch.allclose(m[name][key].float(), t.float(), atol=atol, rtol=0), (
                    i,
                    name,
                    key,
                )
        for opt in ("actor_optimizer", "critic_optimizer"):
            for key, s in a[opt].items():
                if key == "param_groups":
                    continue
                assert torch.equal(m[opt][key]["step"], s["step"])
                assert torch.allclose(m[opt][key]["exp_avg"], s["exp_avg"], atol=1e-5)
        assert m["updates"] == a["updates"] == updates
        assert m["actor_updates"] == a["actor_updates"]
        assert torch.allclose(m["stats"]["sums"], a["stats"]["sums"], rtol=1e-5)
        assert torch.equal(m["generator"], a["generator"])
        for key, t in a.get("value_clip", {}).items():
            assert torch.allclose(m["value_clip"][key], t, atol=1e-5), key
        # The member's state is a valid single agent's state, loadable by a fresh agent.
        fresh = make_agents(algo, [MEMBERS[i]], *sets)[0]
        fresh.load_state_dict(m)


def test_population_acts_as_each_agent():
    agents = make_agents("td3-new-layers", MEMBERS)
    pop = PopulationAgent(agents)
    obs = np.random.default_rng(0).normal(size=(len(MEMBERS), 5, OBS)).astype(np.float32)
    actions = pop.policy(obs)
    for i, agent in enumerate(agents):
        for e in range(5):
            np.testing.assert_allclose(actions[i, e], agent.policy(obs[i, e]), atol=1e-6)


@pytest.mark.parametrize(
    "algo,sets", [("td3", []), ("td3-3c", ["target_critics=2"]), ("td3", TD7_PARTS)]
)
def test_compiled_population_update_equals_eager(algo, sets):
    """fp32+compile computes the population update of fp32 eager (critic and full stage)."""
    pytest.importorskip("torch._inductor")
    from td3lab.algo.fast import compiler_missing

    if compiler_missing(torch.device("cpu")) is not None:
        pytest.skip("no C++ compiler")
    eager = PopulationAgent(make_agents(algo, MEMBERS, *sets))
    compiled = PopulationAgent(make_agents(algo, MEMBERS, *sets, mode=("fp32", True)))
    assert compiled.compiled
    for u in range(4 if "lap=true" in sets else 2):
        b = stack(batches(len(MEMBERS), seed=u))
        eager.update(b)
        compiled.update(b)
        if eager.priorities is not None:
            assert torch.allclose(eager.priorities, compiled.priorities, atol=1e-5)
    if eager.value_clip is not None:
        for x, y in zip(eager.value_clip, compiled.value_clip, strict=True):
            assert torch.allclose(x, y, atol=1e-5)
    for name, net in eager.networks().items():
        other = compiled.networks()[name]
        for (key, t), u in zip(net.state_dict().items(), other.state_dict().values(), strict=True):
            assert torch.allclose(t.float(), u.float(), atol=1e-5), (name, key)
    assert torch.allclose(eager.sums, compiled.sums, rtol=1e-5)


def test_population_evaluation_is_each_agents_evaluation():
    from td3lab.train.evaluation import evaluate, evaluate_population

    agents = []
    for seed in (0, 1, 2):
        cfg = resolve(algo="td3", env_id="Pendulum-v1", seed=seed, sets=["network.hidden=[16,16]"])
        torch.manual_seed(seed)
        agents.append(TD3Agent(cfg, 3, 1, torch.device("cpu")))
    pop = PopulationAgent(agents)
    seeds = [[10 * i, 10 * i + 1] for i in range(3)]
    together = evaluate_population(pop, "Pendulum-v1", seeds, [0.99, 0.9, 0.99])
    for i, agent in enumerate(agents):
        alone = evaluate(agent, "Pendulum-v1", seeds[i], [0.99, 0.9, 0.99][i])
        for field in ("returns", "lengths", "q_estimates", "q_min_estimates", "discounted_returns"):
            np.testing.assert_allclose(
                getattr(together[i], field), getattr(alone, field), rtol=1e-4, err_msg=field
            )


# ---------------------------------------------------------------- population runs
TINY = ["network.hidden=[32,32]", "learning_starts=300", "buffer_size=5000", "batch_size=32",
        "log_every=100", "eval_every=500", "eval_episodes=2", "checkpoint_every=500",
        "compile=false"]  # fmt: skip
WALL = {"wall_time", "updates_per_s"}


def compare_argv(out, algos="td3"):
    argv = ["compare", "--algos", algos, "--seeds", "0-2", "--env", "Pendulum-v1",
            "--total-steps", "1500", "--out", str(out), "--progress-every", "0",
            "--population", "on", "--threads", "1"]  # fmt: skip
    for item in TINY:
        argv += ["--set", item]
    return argv


def rows(run, name):
    import csv

    with open(run / f"{name}.csv", newline="") as f:
        return [{k: v for k, v in r.items() if k not in WALL} for r in csv.DictReader(f)]


def final_tensors(run):
    from safetensors.torch import load_file

    from td3lab.runfolder import layout

    return load_file(layout.list_checkpoints(run)[-1])


def assert_same_runs(a, b, names):
    for name in names:
        for log in ("episodes", "evals", "train"):
            assert rows(a / name, log) == rows(b / name, log), (name, log)
        ta, tb = final_tensors(a / name), final_tensors(b / name)
        assert ta.keys() == tb.keys()
        for key in ta:
            assert torch.equal(ta[key], tb[key]), (name, key)


MEMBER_NAMES = [f"td3__seed{s}" for s in range(3)]


def start_population(root):
    """The three members' folders under `root`, with their configs, and the population's
    `td3lab train --resume` started on them (its stderr piped)."""
    import subprocess
    import sys

    from td3lab.runfolder import layout
    from td3lab.sweep.process import child_env

    folders = [root / n for n in MEMBER_NAMES]
    for folder, seed in zip(folders, range(3), strict=True):
        folder.mkdir()
        cfg = resolve(algo="td3", env_id="Pendulum-v1", seed=seed, total_steps=1500, sets=TINY)
        layout.write_config(folder, cfg.to_dict())
    child = subprocess.Popen(
        [sys.executable, "-m", "td3lab", "train", "--resume", *map(str, folders),
         "--no-progress", "--threads", "1"],
        env=child_env(1), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    return folders, child


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """One uninterrupted population of three td3 seeds on Pendulum-v1."""
    from td3lab.cli import main

    out = tmp_path_factory.mktemp("reference")
    assert main(compare_argv(out)) == 0
    return out


@pytest.mark.slow
def test_a_killed_population_resumes_exactly(reference, tmp_path):
    """SIGKILL at a random moment after the members' checkpoints at step 1000, with the
    later members' checkpoints removed (as if the kill came between two members' writes):
    the same compare command gives the rows and final weights of a run never stopped."""
    import random
    import signal
    import time

    from td3lab.cli import main
    from td3lab.runfolder import layout

    assert main([*compare_argv(tmp_path), "--dry-run"]) == 0
    folders, child = start_population(tmp_path)
    deadline = time.monotonic() + 300
    wanted = layout.checkpoint_name(1000)
    while not all((layout.checkpoint_dir(f) / wanted).exists() for f in folders):
        assert child.poll() is None and time.monotonic() < deadline
        time.sleep(0.02)
    time.sleep(random.uniform(0, 0.3))
    child.send_signal(signal.SIGKILL)
    child.communicate()
    if not layout.read_status(folders[0]).finished(1500):
        for f in folders[1:]:
            (layout.checkpoint_dir(f) / wanted).unlink()
    assert main(compare_argv(tmp_path)) == 0
    assert_same_runs(reference, tmp_path, MEMBER_NAMES)  # another process, the same run
    for seed, f in enumerate(folders):
        status = layout.read_status(f)
        assert status.finished(1500) and status.get("seed") == seed
        assert status.get("population") == MEMBER_NAMES
        assert len(rows(f, "evals")) == 3
    for f in folders:  # nothing left beside the kept checkpoints
        assert sorted(p.name for p in layout.checkpoint_dir(f).iterdir()) == [
            layout.checkpoint_name(1000),
            layout.checkpoint_name(1500),
        ]


def test_a_member_continues_alone(reference, tmp_path):
    """A member's folder holds all it needs: `train --resume MEMBER` carries it on alone
    (not bit-identical to the population's continuation, but the same schedule)."""
    import shutil

    from td3lab.cli import main
    from td3lab.runfolder import layout

    member = tmp_path / "member"
    shutil.copytree(reference / MEMBER_NAMES[1], member)
    for path in layout.list_checkpoints(member)[1:]:
        path.unlink()  # back to the checkpoint at step 1000
    assert layout.resume_step(member) == 1000
    assert main(["train", "--resume", str(member), "--no-progress"]) == 0
    for log in ("episodes", "evals", "train"):
        mine, theirs = rows(member, log), rows(reference / MEMBER_NAMES[1], log)
        assert [r["step"] for r in mine] == [r["step"] for r in theirs]
        assert mine[: len(mine) // 2] == theirs[: len(theirs) // 2]  # before step 1000
    assert layout.read_status(member).finished(1500)
    assert main(["eval", str(member), "--episodes", "1"]) == 0


def test_a_members_process_generators_are_its_own_run_alones(reference, tmp_path):
    """A member's checkpoint keeps the process generators as a run of its seed alone
    leaves them, not as the last member's seeding left the shared process."""
    from td3lab.runfolder import checkpoint as ckpt
    from td3lab.runfolder import layout
    from td3lab.train.loop import Trainer

    def rng(run):
        state = ckpt.read_state(ckpt.read(layout.list_checkpoints(run)[-1]))["rng"]
        return state["torch"], state["python"]

    cfg = resolve(algo="td3", env_id="Pendulum-v1", seed=1, total_steps=500, sets=TINY)
    Trainer(cfg, tmp_path / "alone", progress=False).run()
    (torch_alone, python_alone), (torch_member, python_member) = (
        rng(tmp_path / "alone"), rng(reference / MEMBER_NAMES[1])
    )  # fmt: skip
    assert torch.equal(torch_alone, torch_member) and python_alone == python_member
    assert not torch.equal(torch_member, rng(reference / MEMBER_NAMES[2])[0])


def test_runs_that_cannot_share_a_population_are_refused_in_one_line(reference, capsys):
    from td3lab.cli import main

    other = resolve(algo="ddpg", env_id="Pendulum-v1", total_steps=1500, sets=TINY)
    from td3lab.runfolder import layout

    folder = reference.parent / "ddpg-alone"
    folder.mkdir(exist_ok=True)
    layout.write_config(folder, other.to_dict())
    code = main(["train", "--resume", str(reference / MEMBER_NAMES[0]), str(folder)])
    assert code == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "cannot train as one population" in line
    assert sorted(p.name for p in folder.iterdir()) == ["config.json"]  # nothing written


def test_ctrl_c_stops_every_member_with_a_checkpoint(reference, tmp_path):
    """SIGINT: every member checkpoints where it stands and says interrupted (exit 130);
    the same command then finishes them as if never stopped."""
    import signal
    import time

    from td3lab.cli import main
    from td3lab.runfolder import layout

    folders, child = start_population(tmp_path)
    deadline = time.monotonic() + 300
    while not all(layout.resume_step(f) >= 500 for f in folders):
        assert child.poll() is None and time.monotonic() < deadline
        time.sleep(0.02)
    child.send_signal(signal.SIGINT)
    _, err = child.communicate(timeout=120)
    if child.returncode == 0:
        pytest.skip("the population finished before the signal arrived")
    assert child.returncode == 130, err
    assert "checkpoints saved, resume with td3lab train --resume" in err
    steps = {layout.resume_step(f) for f in folders}
    assert len(steps) == 1 and 500 <= steps.pop() < 1500
    for f in folders:
        assert layout.read_status(f).get("status") == "interrupted"
    assert main(compare_argv(tmp_path)) == 0
    assert_same_runs(reference, tmp_path, MEMBER_NAMES)


def test_runs_that_did_not_train_together_are_not_rolled_back(reference, tmp_path, capsys):
    """A finished run beside a new one of the same shape: resuming them as one population
    would retrain the finished one from step 0; refused, and nothing is changed."""
    import shutil

    from td3lab.cli import main
    from td3lab.runfolder import layout

    done = tmp_path / "done"
    shutil.copytree(reference / MEMBER_NAMES[0], done)
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    cfg = resolve(algo="td3", env_id="Pendulum-v1", seed=7, total_steps=1500, sets=TINY)
    layout.write_config(fresh, cfg.to_dict())
    before = sorted(p.name for p in layout.checkpoint_dir(done).iterdir())
    assert main(["train", "--resume", str(done), str(fresh)]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "did not train in a population of exactly these runs" in line
    assert "resume them one by one" in line
    assert sorted(p.name for p in layout.checkpoint_dir(done).iterdir()) == before
    assert sorted(p.name for p in fresh.iterdir()) == ["config.json"]


@pytest.mark.parametrize("sets", [[], TD7_PARTS], ids=["td3", "td7-parts"])
def test_bf16_population_update_is_each_agents_bf16_update(sets):
    """In bf16 the population computes each agent's bf16 update (same casts, same order of
    the batched products' members), up to rounding of the stacked products."""
    solo = make_agents("td3", MEMBERS, *sets, mode=("bf16", False))
    pop = PopulationAgent(make_agents("td3", MEMBERS, *sets, mode=("bf16", False)))
    for u in range(4 if sets else 2):
        bs = batches(len(MEMBERS), seed=u)
        for agent, b in zip(solo, bs, strict=True):
            agent.update(b)
        pop.update(stack(bs))
    for i, alone in enumerate(solo):
        pop.write_member(i)
        a, m = alone.state_dict(), pop.agents[i].state_dict()
        for name in ("actor", "critics"):
            for key, t in a[name].items():
                assert torch.allclose(m[name][key], t, atol=1e-4), (i, name, key)
        assert torch.allclose(m["stats"]["sums"], a["stats"]["sums"], rtol=1e-3)
        for key, t in a.get("value_clip", {}).items():
            assert torch.allclose(m["value_clip"][key], t, atol=1e-3), key
        if pop.priorities is not None:
            assert torch.allclose(pop.priorities[i], alone.priorities, rtol=1e-3)


def test_a_config_naming_a_module_needs_the_users_env(tmp_path, capsys):
    """Resuming a population reads each member's config.json: an environment id that names
    a module to import (module:Env) is refused unless the user gives the same --env, before
    any environment is made."""
    from td3lab.cli import main
    from td3lab.runfolder import layout

    folders = []
    for seed in (0, 1):
        cfg = resolve(algo="td3", env_id="Pendulum-v1", seed=seed, total_steps=1500, sets=TINY)
        values = cfg.to_dict()
        values["env_id"] = "td3lab_no_such_module:Env"
        folder = tmp_path / f"m{seed}"
        folder.mkdir()
        layout.write_config(folder, values)
        folders.append(str(folder))
    assert main(["train", "--resume", *folders]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "--env" in line
    assert main(["train", "--resume", folders[0], folders[0] + "/."]) == 2
    assert "twice" in capsys.readouterr().err


def test_the_report_summarises_each_member_and_the_job(reference, tmp_path):
    """`td3lab report` of a population's compare: summary.csv has a row per member with
    what its own files say, summary.json the compare command, the commit, the machine,
    and the job's wall time with the population counted once."""
    import csv
    import json

    from td3lab.cli import main
    from td3lab.runfolder import layout
    from td3lab.train.runinfo import device_kind

    out = tmp_path / "report"
    assert main(["report", str(reference), "--out", str(out), "--bootstrap", "100"]) == 0
    with open(out / "summary.csv", newline="") as f:
        rows = {r["folder"]: r for r in csv.DictReader(f)}
    assert sorted(rows) == MEMBER_NAMES
    walls = []
    for name in MEMBER_NAMES:
        r, evals = rows[name], rows_of(reference / name, "evals")
        assert float(r["final_eval_return"]) == pytest.approx(float(evals[-1]["return_mean"]))
        best = max(evals, key=lambda e: float(e["return_mean"]))
        assert float(r["best_eval_return"]) == pytest.approx(float(best["return_mean"]))
        assert int(r["best_eval_step"]) == int(best["step"])
        returns = [float(e["return"]) for e in rows_of(reference / name, "episodes")]
        assert float(r["train_return_last_100"]) == pytest.approx(np.mean(returns[-100:]))
        assert r["population"] == "3" and r["steps_done"] == "1500"
        assert r["first_step_at_threshold"] == "" and r["threshold"] == ""  # no threshold
        status = layout.read_status(reference / name)
        assert r["td3lab_commit"] == (status.get("td3lab_commit") or "")
        assert r["device_kind"] == status.get("device_kind") == device_kind(torch.device("cpu"))
        assert int(r["cpu_cores"]) >= 1
        walls.append(float(r["wall_time_s"]))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["total_wall_time_s"] == pytest.approx(walls[0])  # one process for all 3
    assert len(summary["commands"]) == 1
    assert " td3lab compare --algos td3 --seeds 0-2 " in summary["commands"][0]


def rows_of(run, name):
    import csv

    with open(run / f"{name}.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_a_member_that_diverges_stops_the_population_and_the_others_go_on(tmp_path, capsys):
    """Two members, one with a critic learning rate of 1e12: the population stops with
    exit 3, the diverging member's run.json says diverged, the other is checkpointed and
    interrupted at the same step, and compare trains it on alone to the end."""
    import re

    from td3lab.cli import main
    from td3lab.runfolder import layout

    out = tmp_path / "pop"
    argv = [*diverging_compare(out, "on"), "--threads", "1"]
    diverging, healthy = out / "td3__critic_lr=1e12__seed0", out / "td3__critic_lr=3e-4__seed0"
    assert main(argv) == 1
    text = capsys.readouterr().out
    assert "td3 (critic_lr=1e12) seed 0: DIVERGED after" in text, text
    m = re.search(r"td3 \(critic_lr=3e-4\) seed 0: stopped at ([\d,]+)/600 steps, a member of "
                  r"its population diverged; it goes on alone", text)  # fmt: skip
    assert m, text
    assert "td3 (critic_lr=3e-4) seed 0: finished (600/600 steps)" in text, text
    status = layout.read_status(diverging)
    assert status.state == "diverged"
    assert status.get("reason").endswith("the last finite checkpoint is step 200")
    log = (out / "logs" / "td3__critic_lr=1e12__seed0+1.log").read_text()
    errors = [line for line in log.splitlines() if line.startswith("td3lab: error:")]
    stopped_at = m.group(1)
    assert errors == [
        f"td3lab: error: td3__critic_lr=1e12__seed0: {status.get('reason')}; the other 1 "
        f"member(s) are checkpointed at step {stopped_at}: resume each alone with td3lab "
        "train --resume RUN"
    ], log
    assert layout.read_status(healthy).finished(600)
    assert layout.read_status(healthy).get("resumed_from_step") == int(stopped_at)


def snapshot(folder):
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_population_is_extended_exactly(reference, tmp_path, capsys):
    """A population trained to 1,000 steps and extended to 1,500, by `train --resume` of
    its members and by compare (which says so before it starts, and whose --dry-run says
    it too and changes nothing), gives each member the rows and the final checkpoint of
    the population trained to 1,500 from the start."""
    import shutil

    from td3lab.cli import main
    from td3lab.runfolder import layout

    short = tmp_path / "short"
    argv = compare_argv(short)
    argv[argv.index("--total-steps") + 1] = "1000"
    assert main(argv) == 0
    by_compare, half = tmp_path / "by_compare", tmp_path / "half"
    shutil.copytree(short, by_compare)
    shutil.copytree(short, half)
    capsys.readouterr()

    folders = [str(short / name) for name in MEMBER_NAMES]
    assert main(["train", "--resume", *folders, "--total-steps", "1500", "--no-progress"]) == 0
    assert f"extending {', '.join(folders)} from 1,000 to 1,500 steps" in capsys.readouterr().err
    assert_same_runs(reference, short, MEMBER_NAMES)

    before = snapshot(by_compare)
    assert main([*compare_argv(by_compare), "--dry-run"]) == 0
    printed = capsys.readouterr().out
    assert "extends 3 runs from 1,000 to 1,500 steps" in printed.splitlines()[0]
    planned = re.findall(
        r"resumes at 1,000/1,500 steps, extends from 1,000, .+ left at its [\d,.]+ steps/s "
        r"(?:so far|over its last [\d,]+ steps) "
        r"\(population of 3\)",
        printed,
    )
    assert len(planned) == 3, printed
    assert snapshot(by_compare) == before
    assert main(compare_argv(by_compare)) == 0
    assert "extends 3 runs from 1,000 to 1,500 steps" in capsys.readouterr().out
    assert_same_runs(reference, by_compare, MEMBER_NAMES)
    for name in MEMBER_NAMES:
        status = layout.read_status(by_compare / name)
        assert status.finished(1500) and status.get("population") == MEMBER_NAMES
        assert status.get("resumed_from_step") == 1000

    # a kill between two members' config.json writes: the first is at 1,500 already
    first = half / MEMBER_NAMES[0]
    layout.write_config(first, {**layout.read_config(first), "total_steps": 1500})
    folders = [str(half / name) for name in MEMBER_NAMES]
    assert main(["train", "--resume", *folders, "--no-progress"]) == 2
    assert capsys.readouterr().err == (
        "td3lab: error: these runs train to 1,000 and 1,500 steps: their extension was "
        "interrupted; finish it with --total-steps 1500\n"
    )
    assert main(["train", "--resume", *folders, "--total-steps", "1500", "--no-progress"]) == 0
    assert f"extending {', '.join(folders)} from 1,000 to 1,500 steps" in capsys.readouterr().err
    assert_same_runs(reference, half, MEMBER_NAMES)

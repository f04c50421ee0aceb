"""Populations: what training K agents as one computation gives, measured in one run.

    python bench/population.py speed           # about 10 minutes on 2 cores
    python bench/population.py speed --quick   # every code path in about two minutes
    python bench/population.py parity          # about 15 minutes on 2 cores

speed: end-to-end environment steps/s once learning has started, on BipedalWalker-v3 with
the td3 preset in the default mode, of one `td3lab train` run and of populations of K = 3,
5 and 10 (`td3lab train --resume RUN RUN ...`, what `td3lab compare` starts): the
aggregate agent-steps/s (K × each member's steps/s) and its ratio to the single run; then
the peak resident memory of a population of K agents with full 1,000,000-transition
buffers while it trains, evaluates and writes its checkpoints, and the projection of the
paper's study (15 runs × 1,000,000 steps, evaluations included) from these rates.

parity: the learning test's settings on Pendulum-v1 (td3, 64-64, 15,000 steps), five
seeds trained one by one and as one population: their final evaluation returns. The
population passes when its mean is within the larger spread (std over seeds) of the
solo mean and every seed learned (final return above -400).

Writes bench/results/population-<what>-<date>-<host>.json and .md.
"""

from __future__ import annotations

import argparse
import csv
import json
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import date
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from common import rate_summary, windows  # noqa: E402
from host import machine  # noqa: E402
from memory import TreeRss  # noqa: E402

from td3lab.config import resolve  # noqa: E402
from td3lab.runfolder import layout  # noqa: E402
from td3lab.runfolder.files import atomic_write_text  # noqa: E402
from td3lab.sweep.process import child_env  # noqa: E402

RESULTS = HERE / "results"
LEARNED = -400.0
STUDY_RUNS, STUDY_STEPS = 15, 1_000_000


def new_folders(root: Path, k: int, sets: list[str], env_id: str, steps: int) -> list[Path]:
    folders = []
    for seed in range(k):
        cfg = resolve(algo="td3", env_id=env_id, seed=seed, total_steps=steps, sets=sets)
        folder = root / f"seed{seed}"
        folder.mkdir(parents=True)
        layout.write_config(folder, cfg.to_dict())
        folders.append(folder)
    return folders


def train(folders: list[Path], threads: int, timeout: float) -> dict[str, Any]:
    """`td3lab train --resume` of the folders (one run, or a population); its peak RSS."""
    cmd = [sys.executable, "-m", "td3lab", "train", "--resume", *map(str, folders)]
    cmd += ["--no-progress", "--threads", str(threads)]
    started = time.perf_counter()
    sampler = TreeRss()
    sampler.start()
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=child_env(threads))
    sampler.stop()
    if p.returncode != 0:
        raise SystemExit(f"bench: {' '.join(cmd)} failed:\n{p.stderr[-2000:]}")
    return {"process_s": time.perf_counter() - started, "peak_rss_bytes": sampler.peak}


def speed(a: argparse.Namespace) -> dict[str, Any]:
    starts, steps, window = (300, 400, 100) if a.quick else (2_000, 3_000, 250)
    sets = [f"learning_starts={starts}", "eval_episodes=0", "checkpoint_every=0",
            f"log_every={window}", "buffer_size=100000"]  # fmt: skip
    if a.quick:  # the code paths, not the speed: no compile time
        sets.append("compile=false")
    sizes = [1, 3] if a.quick else [1, 3, 5, 10]
    out: dict[str, Any] = {"settings": {"learning_starts": starts, "learning_steps": steps,
                                        "window_updates": window, "threads": a.threads,
                                        "sets": sets}}  # fmt: skip
    rows = {}
    with tempfile.TemporaryDirectory(prefix="td3lab-pop-") as tmp:
        for k in sizes:
            folders = new_folders(Path(tmp) / f"k{k}", k, sets, "BipedalWalker-v3", starts + steps)
            proc = train(folders, a.threads, 1800)
            with open(folders[0] / "train.csv") as f:
                marks = [(float(r["step"]), float(r["wall_time"])) for r in csv.DictReader(f)]
            rate = rate_summary(windows(marks))
            status = json.loads((folders[0] / layout.STATUS).read_text())
            rows[k] = {
                "agents": k,
                "steps_per_s": rate,
                "agent_steps_per_s": k * rate["median"],
                "compile_s": status.get("compile_seconds"),
                "mode": f"{status.get('precision')}+"
                f"{'compile' if status.get('compiled') else 'eager'}",
                **proc,
            }
            print(
                f"bench: K={k:2d}  {rate['median']:7.1f} steps/s each, "
                f"{k * rate['median']:7.1f} agent-steps/s, {proc['process_s']:.0f} s",
                flush=True,
            )
    single = rows[1]["agent_steps_per_s"]
    for r in rows.values():
        r["ratio_to_single"] = r["agent_steps_per_s"] / single
    out["rates"] = rows
    out["memory"] = memory(a)
    out["evaluation"] = evaluation_cost(a)
    out["projection"] = projection(rows, out["evaluation"])
    return out


def memory(a: argparse.Namespace) -> dict[str, Any]:
    """Peak RSS of a population with every page of its K full buffers touched."""
    k = 2 if a.quick else 5
    cmd = [sys.executable, str(Path(__file__).resolve()), "worker-rss", "--k", str(k)]
    cmd += ["--threads", str(a.threads)] + (["--quick"] if a.quick else [])
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=1800, env=child_env(a.threads))
    if p.returncode != 0:
        raise SystemExit(f"bench: worker-rss failed:\n{p.stderr[-2000:]}")
    r = json.loads(p.stdout.strip().splitlines()[-1])
    limit = 2**30 + k * 250 * 2**20
    r["target_bytes"] = limit
    print(f"bench: K={k} full buffers: peak RSS {r['peak_rss_bytes'] / 2**20:.0f} MiB "
          f"(target {limit / 2**20:.0f} MiB)", flush=True)  # fmt: skip
    return r


def worker_rss(a: argparse.Namespace) -> None:
    import torch

    from td3lab.train.population import Population

    torch.set_num_threads(a.threads)
    steps = 300 if a.quick else 1000
    sets = ["learning_starts=0", "eval_episodes=1", f"eval_every={steps}", "log_every=100"]
    if a.quick:  # the code path: small buffers, no compile time
        sets += ["buffer_size=20000", "compile=false"]
    with tempfile.TemporaryDirectory(prefix="td3lab-pop-rss-") as tmp:
        folders = new_folders(Path(tmp), a.k, sets, "BipedalWalker-v3", steps)
        pop = Population.resume(folders, progress=False)
        for m in pop.members:
            buf = m.buffer
            g = torch.Generator().manual_seed(0)
            for t in buf.fields():
                t.copy_(torch.rand(t.shape, generator=g))  # every page
            buf.size, buf.pos = buf.capacity, 0
        pop.run()  # trains, evaluates once and writes K checkpoints of full buffers
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        capacity = pop.members[0].buffer.capacity
    print(json.dumps({"agents": a.k, "buffer_transitions": capacity, "peak_rss_bytes": peak,
                      "training_steps": steps}))  # fmt: skip


def evaluation_cost(a: argparse.Namespace) -> dict[str, Any]:
    """Seconds of one evaluation (the preset's 10 episodes) of one agent and of a
    population of 5 batched, with untrained td3 actors on BipedalWalker-v3."""
    import torch

    from td3lab.algo.agent import TD3Agent
    from td3lab.algo.population import PopulationAgent
    from td3lab.train.evaluation import evaluate, evaluate_population

    torch.set_num_threads(a.threads)
    episodes = 2 if a.quick else 10
    out = {}
    for k in (1, 5):
        agents = []
        for seed in range(k):
            cfg = resolve(algo="td3", seed=seed)
            torch.manual_seed(seed)
            agents.append(TD3Agent(cfg, 24, 4, torch.device("cpu")))
        seeds = [[1000 * i + j for j in range(episodes)] for i in range(k)]
        start = time.perf_counter()
        if k == 1:
            r = [evaluate(agents[0], "BipedalWalker-v3", seeds[0], 0.99)]
        else:
            r = evaluate_population(PopulationAgent(agents), "BipedalWalker-v3", seeds, [0.99] * k)
        seconds = time.perf_counter() - start
        env_steps = int(sum(x.lengths.sum() for x in r))
        out[k] = {"seconds": seconds, "episodes": k * episodes, "env_steps": env_steps,
                  "seconds_per_1000_env_steps": 1000 * seconds / env_steps}  # fmt: skip
    return out


def projection(rows: dict[int, Any], evaluation: dict[int, Any]) -> dict[str, Any]:
    """The paper's study (15 runs × 1M steps) on this machine: as populations of 3 runs
    (5 presets × 3 seeds, what `make train` forms), and one run at a time. Evaluations:
    every 5,000 steps, 10 episodes, at the measured seconds per environment step, at the
    longest (1,600 steps an episode, a walker that neither falls nor finishes)."""
    evals_per_run = STUDY_STEPS // 5_000
    worst_eval_steps = 10 * 1_600
    out = {}
    for k in (1, 3):
        if k not in rows:
            continue
        rate = rows[k]["agent_steps_per_s"]
        cost = evaluation[5 if k > 1 else 1]["seconds_per_1000_env_steps"] / 1000
        train_s = STUDY_RUNS * STUDY_STEPS / rate
        eval_s = STUDY_RUNS * evals_per_run * worst_eval_steps * cost
        out[f"K={k}"] = {"train_hours": train_s / 3600, "eval_hours_at_most": eval_s / 3600,
                         "total_hours_at_most": (train_s + eval_s) / 3600}  # fmt: skip
    return out


def parity(a: argparse.Namespace) -> dict[str, Any]:
    seeds = [0, 1] if a.quick else [0, 1, 2, 3, 4]
    steps = 3_000 if a.quick else 15_000
    sets = ["network.hidden=[64,64]", "learning_starts=1000", "buffer_size=20000",
            "eval_every=5000", "eval_episodes=5"]  # fmt: skip
    out: dict[str, Any] = {"settings": {"seeds": seeds, "steps": steps, "sets": sets}}
    with tempfile.TemporaryDirectory(prefix="td3lab-pop-parity-") as tmp:
        solo_root, pop_root = Path(tmp) / "solo", Path(tmp) / "population"
        pop = new_folders(pop_root, len(seeds), sets, "Pendulum-v1", steps)
        solo = new_folders(solo_root, len(seeds), sets, "Pendulum-v1", steps)
        started = time.perf_counter()
        for folder in solo:
            train([folder], a.threads, 3600)
        solo_s = time.perf_counter() - started
        started = time.perf_counter()
        train(pop, a.threads, 3600)
        pop_s = time.perf_counter() - started
        for name, folders, seconds in (("solo", solo, solo_s), ("population", pop, pop_s)):
            finals = []
            for folder in folders:
                with open(folder / "evals.csv") as f:
                    finals.append(float(list(csv.DictReader(f))[-1]["return_mean"]))
            out[name] = {"final_returns": finals, "mean": statistics.mean(finals),
                         "std": statistics.pstdev(finals), "seconds": seconds}  # fmt: skip
    spread = max(out["solo"]["std"], out["population"]["std"])
    gap = out["population"]["mean"] - out["solo"]["mean"]
    learned = all(r > LEARNED for r in out["population"]["final_returns"])
    out["verdict"] = {"gap": gap, "spread": spread, "all_learned": learned,
                      "pass": abs(gap) <= spread and learned}  # fmt: skip
    print(f"bench: solo {out['solo']['mean']:.1f} ± {out['solo']['std']:.1f}, population "
          f"{out['population']['mean']:.1f} ± {out['population']['std']:.1f}: "
          f"{'pass' if out['verdict']['pass'] else 'FAIL'}", flush=True)  # fmt: skip
    return out


def markdown(what: str, r: dict[str, Any]) -> str:
    lines = [f"# Populations: {what}, {r['date']}", "", f"Command: `{r['command']}`", "",
             f"Machine: {json.dumps(r['machine'])}", ""]  # fmt: skip
    if what == "speed":
        lines += ["| agents K | steps/s each (median) | agent-steps/s | × single run | "
                  "process s | peak RSS MiB |", "|---|---|---|---|---|---|"]  # fmt: skip
        for row in r["rates"].values():
            lines.append(
                f"| {row['agents']} | {row['steps_per_s']['median']:.1f} | "
                f"{row['agent_steps_per_s']:.1f} | {row['ratio_to_single']:.2f} | "
                f"{row['process_s']:.0f} | {row['peak_rss_bytes'] / 2**20:.0f} |"
            )
        m = r["memory"]
        lines += ["", f"Full buffers: a population of {m['agents']} with "
                  f"{m['buffer_transitions']:,}-transition buffers peaked at "
                  f"{m['peak_rss_bytes'] / 2**20:.0f} MiB (target {m['target_bytes'] / 2**20:.0f}"
                  " MiB).", ""]  # fmt: skip
        for k, e in r["evaluation"].items():
            lines.append(f"Evaluation, K={k}: {e['episodes']} episodes, {e['env_steps']:,} "
                         f"steps in {e['seconds']:.1f} s")  # fmt: skip
        lines.append("")
        for k, p in r["projection"].items():
            lines.append(f"Study projection, {k}: training {p['train_hours']:.1f} h + "
                         f"evaluations ≤ {p['eval_hours_at_most']:.1f} h = "
                         f"≤ {p['total_hours_at_most']:.1f} h")  # fmt: skip
    else:
        for name in ("solo", "population"):
            x = r[name]
            finals = ", ".join(f"{v:.1f}" for v in x["final_returns"])
            lines.append(f"- {name}: {x['mean']:.1f} ± {x['std']:.1f} ({finals}); "
                         f"{x['seconds']:.0f} s")  # fmt: skip
        v = r["verdict"]
        lines.append(f"- gap {v['gap']:.1f}, spread {v['spread']:.1f}, all learned "
                     f"{v['all_learned']}: {'pass' if v['pass'] else 'FAIL'}")  # fmt: skip
    return "\n".join(lines) + "\n"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("what", choices=("speed", "parity", "worker-rss"))
    p.add_argument("--quick", action="store_true")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--k", type=int, default=5)
    p.add_argument("--out", type=Path, default=RESULTS)
    a = p.parse_args()
    if a.what == "worker-rss":
        worker_rss(a)
        return 0
    started = time.perf_counter()
    result: dict[str, Any] = {
        "date": date.today().isoformat(),
        "command": f"python bench/population.py {a.what}" + (" --quick" if a.quick else ""),
        "machine": machine(),
    }
    result.update(speed(a) if a.what == "speed" else parity(a))
    result["bench_s"] = time.perf_counter() - started
    a.out.mkdir(parents=True, exist_ok=True)
    quick = "-quick" if a.quick else ""
    stem = a.out / f"population-{a.what}{quick}-{result['date']}-{platform.node() or 'host'}"
    atomic_write_text(stem.with_suffix(".json"), json.dumps(result, indent=2) + "\n")
    atomic_write_text(stem.with_suffix(".md"), markdown(a.what, result))
    print(f"bench: wrote {stem}.json and .md", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

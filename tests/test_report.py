"""`td3lab report` on synthetic run folders whose curves imply known numbers."""

from __future__ import annotations

import csv
import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import drop_column

from td3lab.cli import main
from td3lab.config import resolve
from td3lab.report import stats
from td3lab.report.build import analyse, build_report
from td3lab.report.metrics import PAPER_TABLE2
from td3lab.runfolder import layout
from td3lab.runfolder.layout import LOGS

ROOT = Path(__file__).resolve().parents[1]
EP_LEN = 100  # steps per synthetic episode
EVAL_EVERY = 1000


def write_csv(path: Path, header: list[str], rows: list[list], tail: str = "") -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(header)
        w.writerows(rows)
        f.write(tail)


def write_run(
    folder: Path,
    algo: str,
    seed: int,
    returns: np.ndarray,
    eval_returns: np.ndarray,
    bias: float = 0.0,
    time_per_episode: float = 0.5,
    status: str = "finished",
    env_id: str = "BipedalWalker-v3",
    total_steps: int | None = None,
    truncated: float = 0.0,
    **config: object,
) -> dict:
    """A run folder as docs/run-folder.md describes it: episodes of EP_LEN steps, one
    evaluation every EVAL_EVERY steps, q_estimate = discounted_return + bias."""
    folder.mkdir(parents=True)
    n = len(returns)
    total = total_steps or n * EP_LEN
    sets = [f"{k}={json.dumps(v)}" for k, v in config.items()]
    cfg = resolve(algo=algo, env_id=env_id, seed=seed, total_steps=total, sets=sets).to_dict()
    (folder / "config.json").write_text(json.dumps(cfg))
    wall = time_per_episode * np.arange(1, n + 1)
    wall_end = float(wall[-1]) if n else 0.0
    sigma = np.where(np.arange(n) < 10, 0.0, 0.2)
    write_csv(
        folder / "episodes.csv",
        LOGS["episodes"],
        [[EP_LEN * (e + 1), e, returns[e], EP_LEN, sigma[e], wall[e]] for e in range(n)],
    )
    rows = []
    for k, r in enumerate(eval_returns):
        step = EVAL_EVERY * (k + 1)
        disc = 50.0 + k
        t = wall[step // EP_LEN - 1]
        values = {
            "step": step, "return_mean": r, "return_std": 1.0, "return_min": r - 1,
            "return_max": r + 1, "length_mean": EP_LEN, "truncated_fraction": truncated,
            "q_estimate": disc + bias, "q_min_estimate": disc + bias - 3,
            "discounted_return": disc, "wall_time": t,
        }  # fmt: skip
        rows.append([values[k] for k in LOGS["evals"]])  # whichever columns this td3lab has
    write_csv(folder / "evals.csv", LOGS["evals"], rows)
    n_critics = cfg["n_critics"]
    write_csv(
        folder / "train.csv",
        LOGS["train"],
        [
            [s, s, 1.0, -1.0, 10.0, 0.5 if n_critics > 1 else "", "", 100.0, wall[s // EP_LEN - 1]]
            for s in range(EVAL_EVERY, n * EP_LEN + 1, EVAL_EVERY)
        ],
    )
    (folder / "run.json").write_text(
        json.dumps(
            {
                "status": status,
                "algo": algo,
                "env_id": env_id,
                "seed": seed,
                "total_steps": total,
                "steps_done": total if status == "finished" else total // 2,
                "episodes_done": n,
                "updates_done": total - 10_000,
                "wall_time": wall_end,
                "steps_per_s": total / wall_end if n else None,
                "updates_per_s": (total - 10_000) / wall_end if n else None,
                "device": "cpu",
            }
        )
    )
    return cfg


# The td3-3c curve: flat at -100 + c for 200 episodes, a ramp of slope A up to 380 + c, flat.
A = 0.8
RAMP_START, RISE = 200, 480.0
RAMP_END = RAMP_START + int(RISE / A)  # 800
N_EPISODES = 1500
OFFSETS = {0: -12.0, 1: 0.0, 2: 12.0}  # seed -> c


def ramp(c: float) -> np.ndarray:
    e = np.arange(N_EPISODES, dtype=float)
    return -100.0 + c + A * np.clip(e - RAMP_START, 0, RAMP_END - RAMP_START)


def alternating(center: float, amplitude: float, n: int) -> np.ndarray:
    return center + amplitude * (-1.0) ** np.arange(n)


@pytest.fixture
def synthetic(tmp_path: Path) -> Path:
    root = tmp_path / "runs"
    n_evals = N_EPISODES * EP_LEN // EVAL_EVERY  # 150
    for seed, c in OFFSETS.items():
        write_run(
            root / f"td3-3c__seed{seed}",
            "td3-3c",
            seed,
            ramp(c),
            alternating(300.0 + c, 20.0, n_evals),
            bias=5.0 * (seed + 1),
            time_per_episode=0.5 * (1 + 0.1 * seed),
        )
    # ddpg: flat at 0 for 500 episodes, then flat at -60; never solved.
    for seed, c in {0: -5.0, 1: 5.0}.items():
        returns = np.where(np.arange(1000) < 500, 0.0, -60.0)
        write_run(root / f"ddpg__seed{seed}", "ddpg", seed, returns, alternating(-50 + c, 40, 100))
    return root


def by_algo(analysis) -> dict:
    return {gm.group.algo: gm for gm in analysis.metrics}


def test_table_numbers_follow_from_the_known_curves(synthetic: Path) -> None:
    a = analyse([synthetic], window=100)
    assert a.thresholds == {"BipedalWalker-v3": 300.0}  # gymnasium's registry
    g = by_algo(a)
    td3, ddpg = g["td3-3c"], g["ddpg"]
    assert [gm.group.algo for gm in a.metrics] == ["ddpg", "td3-3c"]  # preset order
    assert td3.n_seeds == 3 and td3.n_finished == 3

    # Last 10 evaluations alternate 300 + c ± 20: mean 300 + c; over seeds 300 ± std(c).
    c = np.array(list(OFFSETS.values()))
    assert td3.eval_last.mean == pytest.approx(300.0)
    assert td3.eval_last.std == pytest.approx(np.std(c, ddof=1))
    assert td3.eval_last.n == 3
    # The last 100 episodes sit on the plateau 380 + c.
    assert td3.train_last.mean == pytest.approx(380.0)
    assert td3.train_last.std == pytest.approx(12.0)
    # The last 20% of training: 30 evaluations, half at +20 and half at -20: std 20.
    assert [m.eval_std_late_n for m in td3.runs] == [30, 30, 30]
    assert td3.eval_std_late.mean == pytest.approx(20.0)
    assert ddpg.eval_std_late.mean == pytest.approx(40.0)
    # A curve that only rises never drops; ddpg's moving average falls from 0 to -60.
    assert td3.max_drop.mean == pytest.approx(0.0, abs=1e-9)
    assert ddpg.max_drop.mean == pytest.approx(60.0)
    # Words: td3-3c std 20/300 < 10%, drop 0: High; ddpg std 40/300 < 20%, drop 60/300 < 40%.
    assert td3.stability == "High"
    assert ddpg.stability == "Moderate"

    # The full 100-episode mean on the ramp is ramp(e) - 49.5 A: it first reaches 300 at the
    # first e >= RAMP_START + (400 - c) / A + 49.5.
    for m in td3.runs:
        c_s = OFFSETS[m.run.seed]
        e_star = math.ceil(RAMP_START + (400.0 - c_s) / A + 49.5)
        assert m.reach_episode == e_star
        assert m.reach_step == EP_LEN * (e_star + 1)
        assert m.reach_time == pytest.approx(0.5 * (1 + 0.1 * m.run.seed) * (e_star + 1))
    assert td3.reach_step.n == 3
    assert ddpg.reach_step.n == 0

    # The moving average of a ramp is a ramp of the same slope once its window is inside it:
    # the learning rate is A, between the 10% and 90% rise points of the 480 rise.
    for m in td3.runs:
        assert m.rise.slope == pytest.approx(A)
        assert m.rise.start == math.ceil(RAMP_START + 0.1 * RISE / A + 49.5)
        assert m.rise.end == math.ceil(RAMP_START + 0.9 * RISE / A + 49.5)
    assert td3.learning_rate.mean == pytest.approx(A)

    # Inflection points: the two bends, each rounded over a window by the trailing average
    # and so centred (window - 1) / 2 = 49.5 episodes after the raw bend.
    bends = td3.inflections
    assert len(bends) == 2
    assert abs(bends[0].index - (RAMP_START + 49.5)) <= 1
    assert abs(bends[1].index - (RAMP_END + 49.5)) <= 1
    assert bends[0].change > 0 > bends[1].change

    # Overestimation: q_estimate - discounted_return = 5 (seed + 1); min over critics 3 less.
    assert td3.overestimation.mean == pytest.approx(10.0)
    assert td3.overestimation.std == pytest.approx(5.0)
    assert td3.overestimation_min.mean == pytest.approx(7.0)
    assert td3.critic_disagreement.mean == pytest.approx(0.5)
    assert math.isnan(ddpg.critic_disagreement.mean)  # one critic: nothing to disagree

    # Training time comes from run.json.
    walls = [0.5 * (1 + 0.1 * s) * N_EPISODES for s in OFFSETS]
    assert td3.wall_time.mean == pytest.approx(np.mean(walls))
    assert td3.steps_per_s.mean == pytest.approx(np.mean([150_000 / w for w in walls]))
    assert td3.devices == "cpu"


def test_inflection_points_without_smoothing_are_the_raw_bends(synthetic: Path) -> None:
    td3 = by_algo(analyse([synthetic], window=1))["td3-3c"]
    assert [p.index for p in td3.inflections] == [RAMP_START, RAMP_END]
    assert td3.inflections[0].slope_before == pytest.approx(0.0, abs=1e-9)
    assert td3.inflections[0].slope_after == pytest.approx(A)


def test_report_files_and_rendered_table(synthetic: Path, tmp_path: Path) -> None:
    out = tmp_path / "report"
    result = build_report([synthetic], out, window=100, reps=500)
    md = result.markdown.read_text()
    for name in ("report.md", "report.html", "training_td3-3c.png", "training_ddpg.png"):
        assert (out / name).is_file(), name
    assert "300.0 ± 12.0" in md  # eval return of td3-3c
    assert "380.0 ± 12.0" in md  # train return of td3-3c
    # The paper's values sit beside ours for its presets on its environment.
    reward, stability, _ = PAPER_TABLE2["td3-3c"]
    table2 = section(md, "Table 2 in numbers")
    row = next(line for line in table2.splitlines() if line.startswith("| td3-3c | 3 |"))
    assert f"| {reward:.0f} | {stability} |" in row
    assert "3/3" in md and "0/2" in md  # seeds reaching the threshold
    # rliable-style section: IQM of three seeds is their mean; td3-3c always beats ddpg,
    # but against ddpg's 2 seeds a bootstrap interval would only say [1.00, 1.00].
    assert "Probability of improvement" in md
    p_row = next(line for line in md.splitlines() if line.startswith("| td3-3c | 1.00"))
    assert "1.00 (2 seeds, too few for a CI)" in p_row
    for png in out.glob("*.png"):
        assert f"]({png.name})" in md


def section(md: str, heading: str) -> str:
    """The text of one `## heading` section of report.md."""
    start = md.index(f"\n## {heading}\n")
    end = md.find("\n## ", start + 1)
    return md[start : None if end < 0 else end]


def test_at_a_glance_ranks_groups_beside_the_paper(synthetic: Path, tmp_path: Path) -> None:
    """The first section: each group's final score with its interval, best first, the
    paper's value beside it, and the evaluation curves against steps."""
    md = build_report([synthetic], tmp_path / "report", reps=500).markdown.read_text()
    glance = section(md, "At a glance")
    assert md.index("## At a glance") < md.index("## Runs")
    rows = [line for line in glance.splitlines() if line.startswith("| td3-3c |")
            or line.startswith("| ddpg |")]  # fmt: skip
    assert [r.split("|")[1].strip() for r in rows] == ["td3-3c", "ddpg"]  # best first
    cells = [c.strip() for c in rows[0].split("|")[1:-1]]
    assert cells[:3] == ["td3-3c", "3", "150,000"]
    # each seed's last 10 evaluations average 300 + c, c in {-12, 0, 12}
    point, lo, hi = (float(v) for v in re.findall(r"-?\d+\.\d", cells[3]))
    assert point == 300.0 and 288.0 <= lo < point < hi <= 312.0
    assert cells[4] == "380.0 ± 12.0" and cells[5] == "3/3"
    assert cells[6] == "0.00 ± 0.00"  # no evaluation episode ran out the clock
    assert cells[7] == f"{PAPER_TABLE2['td3-3c'][0]:.0f}"
    ddpg = [c.strip() for c in rows[1].split("|")[1:-1]]
    assert ddpg[3] == "-50.0 (2 seeds, too few for a CI)" and ddpg[5] == "0/2"
    assert "td3-3c 300.0 > ddpg -50.0" in glance
    assert "](compare_steps.png)" in glance


def test_at_a_glance_of_a_grid_over_a_paper_preset(tmp_path: Path) -> None:
    """Groups of one paper preset split by a grid value each stand beside its value, and
    the figure marks it; a group with no evaluation yet is listed last, unscored."""
    from td3lab.report import figures

    root = tmp_path / "runs"
    for lr in (0.001, 0.0003):
        for seed in range(3):
            write_run(root / f"td3-3c__actor_lr={lr}__seed{seed}", "td3-3c", seed,
                      ramp(0.0), alternating(100.0 + seed, 1.0, 10), actor_lr=lr)  # fmt: skip
    write_run(root / "td3__seed0", "td3", 0, ramp(0.0), np.zeros(0))
    a = analyse([root])
    md = build_report([root], tmp_path / "report", reps=200).markdown.read_text()
    glance = section(md, "At a glance")
    rows = [line for line in glance.splitlines() if line.startswith("| td3")]
    assert [r.split("|")[1].strip() for r in rows][-1] == "td3"  # unscored: last
    assert sum(r.endswith("| 270 |") for r in rows) == 2 and rows[-1].endswith("| — |")
    assert "`td3` is not in the paper" in glance
    assert "markers on the right edge are the paper's Table 2 values" in glance
    _, marked = figures.comparison_figure(a.metrics, 300.0, 200, "steps")
    assert marked
    _, marked = figures.comparison_figure(a.metrics, 300.0, 200, "time")
    assert not marked  # the paper gives no time to compare with


def test_long_group_labels_leave_the_plot_its_width(tmp_path: Path, monkeypatch) -> None:
    """A grid over several fields gives labels of ~90 characters; beside the axes on one
    line they would squeeze the evaluation figure into a strip."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from td3lab.report import figures

    root = tmp_path / "runs"
    for noise, gamma, buffer in ((0.2, 0.99, 1_000_000), (0.1, 0.98, 200_000)):
        write_run(root / f"td3__{noise}__seed0", "td3", 0, ramp(0.0), alternating(50.0, 5.0, 10),
                  exploration_noise=noise, exploration_noise_final=noise, gamma=gamma,
                  buffer_size=buffer)  # fmt: skip
    a = analyse([root])
    assert all(len(gm.group.label) > 80 for gm in a.metrics)
    drawn = []
    monkeypatch.setattr(figures, "_png", lambda fig: drawn.append(fig) or b"")
    figures.comparison_figure(a.metrics, 300.0, 200, "steps")
    (fig,) = drawn
    renderer = FigureCanvasAgg(fig).get_renderer()
    whole = fig.get_tightbbox(renderer).width * fig.dpi  # the saved image: bbox "tight"
    plot = fig.axes[0].get_window_extent(renderer).width
    assert plot > 0.6 * whole


def test_a_group_has_one_colour_in_every_figure(tmp_path: Path, monkeypatch) -> None:
    """The critic-disagreement figure leaves out one-critic groups; the groups it draws
    keep the colours the comparison figure gives them."""
    from td3lab.report import figures

    root = tmp_path / "runs"
    for algo in ("ddpg", "td3-1c", "td3", "td3-3c"):
        write_run(root / f"{algo}__seed0", algo, 0, ramp(0.0), alternating(50.0, 5.0, 10))
    a = analyse([root])
    drawn = []
    monkeypatch.setattr(figures, "_png", lambda fig: drawn.append(fig) or b"")
    figures.comparison_figure(a.metrics, 300.0, 200, "steps")
    figures.disagreement_figure(a.metrics, 200)
    compared, disagreement = ({ln.get_label().split(" (")[0]: ln.get_color()
                               for ln in fig.axes[0].get_lines()} for fig in drawn)  # fmt: skip
    assert {"ddpg", "td3-1c", "td3", "td3-3c"} <= compared.keys()
    assert {"td3", "td3-3c"} == disagreement.keys()
    assert all(disagreement[g] == compared[g] for g in disagreement)
    assert len({compared[g] for g in ("ddpg", "td3-1c", "td3", "td3-3c")}) == 4


def test_a_group_keeps_its_colour_across_the_environments_of_a_report(
    tmp_path: Path, monkeypatch
) -> None:
    """Each environment has its own comparison figures, drawing only its groups; a group
    has one colour in them and in the critic-disagreement figure, which draws them all."""
    from td3lab.report import figures

    root = tmp_path / "runs"
    for algo, env in (
        ("ddpg", "Pendulum-v1"),
        ("td3", "Pendulum-v1"),
        ("td3-3c", "BipedalWalker-v3"),
    ):
        write_run(root / f"{algo}-{env}__seed0", algo, 0, ramp(0.0), alternating(50.0, 5.0, 10),
                  env_id=env)  # fmt: skip
    drawn = []
    monkeypatch.setattr(figures, "_png", lambda fig: drawn.append(fig) or b"")
    build_report([root], tmp_path / "report", reps=200)
    seen: dict[str, list] = {}
    for fig in drawn:
        for line in fig.axes[0].get_lines():
            group = line.get_label().split(" (")[0]
            if group in ("ddpg", "td3", "td3-3c"):
                seen.setdefault(group, []).append(line.get_color())
    assert seen.keys() == {"ddpg", "td3", "td3-3c"}
    assert len(seen["td3-3c"]) == 4  # steps, time and time-limit figures, and disagreement
    assert all(len(set(colours)) == 1 for colours in seen.values())
    assert len({colours[0] for colours in seen.values()}) == 3


def test_at_a_glance_before_any_evaluation(tmp_path: Path) -> None:
    write_run(tmp_path / "runs" / "ddpg__seed0", "ddpg", 0, ramp(0.0), np.zeros(0))
    md = build_report([tmp_path / "runs"], tmp_path / "report", reps=200).markdown.read_text()
    glance = section(md, "At a glance")
    assert "No group has an evaluation yet." in glance and "ranked" not in glance
    assert "markers on the right edge" not in glance and "`td3` is not" not in glance


def test_grid_values_split_a_preset_into_groups(tmp_path: Path) -> None:
    for lr in (1e-3, 3e-4):
        for seed in (0, 1):
            write_run(
                tmp_path / f"td3__lr{lr}__seed{seed}", "td3", seed,
                np.zeros(50), np.zeros(5), actor_lr=lr,
            )  # fmt: skip
    a = analyse([tmp_path])
    assert sorted(gm.group.label for gm in a.metrics) == [
        "td3 (actor_lr=0.0003)",
        "td3 (actor_lr=0.001)",
    ]
    assert all(gm.n_seeds == 2 for gm in a.metrics)


@pytest.mark.parametrize("episodes, reached", [(99, None), (150, 99)])
def test_solved_takes_a_full_window_of_training_episodes(tmp_path, episodes, reached) -> None:
    write_run(tmp_path / "run", "td3", 0, np.full(episodes, 350.0), np.zeros(3))
    (gm,) = analyse([tmp_path / "run"]).metrics
    assert gm.runs[0].reach_episode == reached


def test_a_report_needs_only_the_runs_metric_files(reference: Path, tmp_path: Path) -> None:
    """A published result keeps each run's config.json, run.json and CSVs, not its
    checkpoints, best policy or TensorBoard files: its report is the same from those alone."""
    import shutil

    whole, kept = tmp_path / "whole" / "run", tmp_path / "kept" / "run"
    shutil.copytree(reference, whole)
    kept.mkdir(parents=True)
    for name in layout.METRIC_FILES:
        shutil.copy2(whole / name, kept / name)
    assert {p.name for p in whole.iterdir()} > layout.METRIC_FILES  # the rest stays behind
    for folder in (whole.parent, kept.parent):
        assert main(["report", str(folder)]) == 0
    for name in ("report.md", "summary.csv", "summary.json"):
        a = (whole.parent / "report" / name).read_text().replace(str(whole.parent), "OUT")
        b = (kept.parent / "report" / name).read_text().replace(str(kept.parent), "OUT")
        assert a == b, name


def _copy_run(reference: Path, folder: Path, commands: str | None = None) -> Path:
    import shutil

    shutil.copytree(reference, folder)
    if commands is not None:
        layout.sweep_logs(folder.parent).mkdir(parents=True, exist_ok=True)
        (layout.sweep_logs(folder.parent) / layout.COMMANDS).write_text(commands)
    return folder


def _folders(out: Path) -> list[str]:
    with open(out / "summary.csv", newline="") as f:
        return [r["folder"] for r in csv.DictReader(f)]


def test_kept_runs_give_the_same_report_and_are_refreshed(
    reference: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """--keep-runs copies each run's metric files, and its sweep's compare commands, under
    the run's name in the report (a row still being written left out); the report is read
    from the copies and is the one `report DIR` writes; a later keep refreshes the copies it
    makes, adds the commands started since, and leaves the other runs kept there alone."""
    from td3lab.report import keep

    study = tmp_path / "study"
    a = _copy_run(reference, study / "sweep-a" / "run", "2026-12-20 td3lab compare A\n")
    b = _copy_run(reference, study / "sweep-b" / "run")
    with open(b / "episodes.csv", "a") as f:
        f.write("12345,9")  # a row the run is writing
    kept, out = tmp_path / "kept", tmp_path / "report"
    copy = keep.keep

    def copy_then_lose_the_originals(folders: dict[Path, Path]) -> None:
        copy(folders)
        for source in folders:
            (source / "evals.csv").rename(source / "evals.csv.away")

    monkeypatch.setattr(keep, "keep", copy_then_lose_the_originals)
    argv = ["report", str(study / "sweep-a"), str(study / "sweep-b"), "--bootstrap", "50"]
    assert main([*argv, "--out", str(out), "--keep-runs", str(kept)]) == 0
    monkeypatch.undo()
    for run in (a, b):
        (run / "evals.csv.away").rename(run / "evals.csv")
    files = sorted(str(p.relative_to(kept)) for p in kept.rglob("*") if p.is_file())
    assert files == sorted(
        [f"sweep-a/logs/{layout.COMMANDS}"]
        + [f"sweep-{s}/run/{name}" for s in "ab" for name in layout.METRIC_FILES]
    )
    assert (kept / "sweep-b/run/episodes.csv").read_bytes() == (a / "episodes.csv").read_bytes()
    again = tmp_path / "again"
    assert main(["report", str(kept), "--out", str(again), "--bootstrap", "50"]) == 0
    for name in ("report.md", "summary.csv"):
        assert (out / name).read_text() == (again / name).read_text(), name
    commands = json.loads((out / "summary.json").read_text())["commands"]
    assert commands == ["2026-12-20 td3lab compare A"]

    # sweep-b's machine is gone, its copy stays; sweep-a trained on, was started once more
    import shutil

    shutil.rmtree(study / "sweep-b")
    evals = (a / "evals.csv").read_text()
    (a / "evals.csv").write_text(evals + evals.splitlines()[-1] + "\n")
    with open(layout.sweep_logs(a.parent) / layout.COMMANDS, "a") as f:
        f.write("2026-12-21 td3lab compare A\n")
    leftover = kept / "sweep-a" / ".run.x1y2.new"  # what a killed keep leaves
    shutil.copytree(kept / "sweep-a" / "run", leftover)
    assert main(["report", str(study), "--out", str(out), "--keep-runs", str(kept)]) == 0
    assert (kept / "sweep-a/run/evals.csv").read_bytes() == (a / "evals.csv").read_bytes()
    assert (kept / "sweep-b/run/run.json").is_file() and not leftover.exists()
    assert (kept / "sweep-a/logs" / layout.COMMANDS).read_text().splitlines() == [
        "2026-12-20 td3lab compare A", "2026-12-21 td3lab compare A"
    ]  # fmt: skip
    assert _folders(out) == ["sweep-a/run"]  # named as in `report kept`, from kept/


def test_a_kept_copy_further_along_than_its_run_is_kept(
    reference: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """A run started again from zero where a lost machine had trained it (its copy got
    further) leaves the copy as it is, says so, and the report reads the copy."""
    run = _copy_run(reference, tmp_path / "study" / "sweep" / "run")
    kept = tmp_path / "kept"
    argv = ["report", str(tmp_path / "study"), "--out", str(tmp_path / "r"), "--keep-runs"]
    assert main([*argv, str(kept)]) == 0
    before = {p: p.read_bytes() for p in kept.rglob("*") if p.is_file()}
    status = json.loads((run / "run.json").read_text())
    steps = status["steps_done"]
    status.update(steps_done=steps // 2, status="interrupted")
    (run / "run.json").write_text(json.dumps(status))
    capsys.readouterr()
    assert main([*argv, str(kept)]) == 0
    assert "is kept as it is: its" in capsys.readouterr().err
    assert {p: p.read_bytes() for p in kept.rglob("*") if p.is_file()} == before
    with open(tmp_path / "r" / "summary.csv", newline="") as f:
        (row,) = csv.DictReader(f)
    assert int(row["steps_done"]) == steps


def test_kept_runs_never_overwrite_a_run_folder_or_the_report(
    reference: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """Each refusal is one line, exit 2, before anything is written: a copy into a run
    folder, onto one, onto a copy of another run, into the PATHs read or the report."""
    study = tmp_path / "study"
    run = _copy_run(reference, study / "sweep" / "run")
    _copy_run(reference, tmp_path / "other" / "sweep" / "run")  # a real run folder there
    foreign = tmp_path / "foreign" / "sweep" / "run"
    foreign.mkdir(parents=True)
    for name in layout.METRIC_FILES:
        (foreign / name).write_bytes((run / name).read_bytes())
    config = json.loads((foreign / "config.json").read_text())
    (foreign / "config.json").write_text(json.dumps({**config, "seed": config["seed"] + 1}))
    report = tmp_path / "report"
    for dest, message in [
        (run / "kept", "lies in the run folder"),
        (tmp_path / "other", "holds best.safetensors"),
        (tmp_path / "foreign", "is a copy of another run"),
        (study / "sweep", "holds the run folder"),
        (study / "kept", "would lie in"),
        (report / "runs", "lies in the report's folder"),
        (run / "config.json", "would write config.json"),
    ]:
        before = sorted(tmp_path.rglob("*"))
        argv = ["report", str(study), "--out", str(report), "--keep-runs", str(dest)]
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
        assert sorted(tmp_path.rglob("*")) == before


def test_single_run_folder(synthetic: Path, tmp_path: Path) -> None:
    run = synthetic / "td3-3c__seed1"
    assert main(["report", str(run), "--out", str(tmp_path / "r")]) == 0
    md = (tmp_path / "r" / "report.md").read_text()
    assert "1 run folder(s) in 1 group(s)" in md
    assert "(1 seed, no CI)" in md


def test_out_replaces_only_an_earlier_reports_folder(
    synthetic: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """A report replaces its --out folder whole: a folder of the user's pictures, which
    holds no report.md, is refused in one line and kept; an earlier report is replaced."""
    pictures = tmp_path / "pictures"
    pictures.mkdir()
    (pictures / "holiday.png").write_bytes(b"not a figure of ours")
    assert main(["report", str(synthetic), "--out", str(pictures), "--bootstrap", "10"]) == 2
    err = capsys.readouterr().err
    assert "holds holiday.png but no report.md" in err and err.count("\n") == 1, err
    assert sorted(p.name for p in pictures.iterdir()) == ["holiday.png"]
    out = tmp_path / "r"
    for _ in range(2):
        assert main(["report", str(synthetic), "--out", str(out), "--bootstrap", "10"]) == 0
    assert (out / "report.md").is_file()


def _damage_config(run: Path, key: str, value: object) -> None:
    config = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**config, key: value}))


def _damage_cell(run: Path, name: str, column: str, value: str) -> None:
    lines = (run / name).read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[3].split(",")
    cells[header.index(column)] = value
    lines[3] = ",".join(cells)
    (run / name).write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize(
    "damage, says",
    [
        (lambda r: _damage_config(r, "total_steps", float("inf")), "'total_steps' is not a whole"),
        (lambda r: _damage_config(r, "n_critics", "x"), "'n_critics' is not a whole"),
        (lambda r: _damage_config(r, "n_critics", 0), "'n_critics' is not a whole"),
        (lambda r: _damage_cell(r, "evals.csv", "step", "nan"), "step nan is no step"),
        (lambda r: _damage_cell(r, "evals.csv", "step", "1e400"), "step inf is no step"),
        (lambda r: _damage_cell(r, "train.csv", "step", "-5"), "step -5 is no step"),
        (lambda r: _damage_cell(r, "evals.csv", "return_mean", "1.7e308"), "which no run writes"),
    ],
)
def test_a_damaged_run_folder_is_refused_in_one_line(
    synthetic: Path, tmp_path: Path, capsys: pytest.CaptureFixture, damage, says
) -> None:
    damage(synthetic / "td3-3c__seed0")
    out = tmp_path / "r"
    assert main(["report", str(synthetic), "--out", str(out), "--bootstrap", "10"]) == 2
    err = capsys.readouterr().err
    assert says in err and err.count("\n") == 1, err
    assert not out.exists()


@pytest.mark.parametrize(
    "option, says",
    [
        (["--threshold", "nan"], "expected a finite number"),
        (["--threshold", "inf"], "expected a finite number"),
        (["--bootstrap", "100000000000"], "must be at most 1,000,000"),
    ],
)
def test_impossible_report_options_are_refused(
    synthetic: Path, tmp_path: Path, capsys: pytest.CaptureFixture, option, says
) -> None:
    out = tmp_path / "r"
    assert main(["report", str(synthetic), "--out", str(out), *option]) == 2
    err = capsys.readouterr().err
    assert says in err and err.count("\n") == 1, err
    assert not out.exists()


def test_a_run_whose_run_json_is_broken_says_so(synthetic: Path, tmp_path: Path) -> None:
    (synthetic / "td3-3c__seed0" / "run.json").write_text("{not json")
    out = tmp_path / "r"
    assert main(["report", str(synthetic), "--out", str(out), "--bootstrap", "10"]) == 0
    md = (out / "report.md").read_text()
    assert "td3-3c__seed0: run.json is not valid JSON; treated as unfinished" in md
    assert "no run.json" not in md  # its status column says why, not that it is missing


def test_run_in_progress(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    done = tmp_path / "runs" / "td3__seed0"
    write_run(done, "td3", 0, np.linspace(-100, 0, 40), np.zeros(4))
    live = tmp_path / "runs" / "td3__seed1"
    write_run(live, "td3", 1, np.linspace(-100, 0, 40), np.zeros(4), status="running")
    # The trainer is in the middle of writing a row of each CSV.
    for name, partial in (
        ("episodes.csv", "4100,40,-3.5"),
        ("evals.csv", "5000,-1"),
        ("train.csv", "5"),
    ):
        with open(live / name, "a") as f:
            f.write(partial)
    # And a run killed right after it started: a header without rows, no run.json.
    fresh = tmp_path / "runs" / "td3__seed2"
    write_run(fresh, "td3", 2, np.zeros(0), np.zeros(0), total_steps=4000)
    (fresh / "run.json").unlink()

    assert main(["report", str(tmp_path / "runs")]) == 0
    captured = capsys.readouterr()
    assert "2 run(s) unfinished" in captured.out
    assert "td3__seed1: running" in captured.out
    assert "td3__seed2: no run.json" in captured.out
    md = (tmp_path / "runs" / "report" / "report.md").read_text()
    assert "**2 run(s) unfinished**" in md
    assert "| 3 (1 finished) |" in md
    a = analyse([tmp_path / "runs"])
    (gm,) = a.metrics
    live_m = next(m for m in gm.runs if m.run.seed == 1)
    assert live_m.run.episodes["return"].size == 40  # the cut-off row is not read
    assert live_m.run.evals["step"].size == 4


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda p: p.mkdir(), "no run folders under"),
        (lambda p: (p.mkdir(), (p / "notes.txt").write_text("hi")), "no run folders under"),
        (lambda p: None, "does not exist"),
    ],
)
def test_no_runs_is_a_usage_error(tmp_path, capsys, make, message) -> None:
    target = tmp_path / "target"
    make(target)
    assert main(["report", str(target)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("td3lab: error: ") and message in err


@pytest.mark.parametrize(
    "name, corrupt, message",
    [
        ("episodes.csv", lambda t: t.replace("\n300,2,", "\n300,2,abc", 1), "line 4"),
        ("evals.csv", lambda t: t + "1,2,3\n", "fewer fields"),
        ("episodes.csv", lambda t: "stp,ret\n1,2\n", "header lacks"),
        ("config.json", lambda t: t[: len(t) // 2], "not valid JSON"),
    ],
)
def test_corrupted_run_is_a_usage_error(tmp_path, capsys, name, corrupt, message) -> None:
    run = tmp_path / "run"
    write_run(run, "td3", 0, np.zeros(20), np.zeros(2))
    path = run / name
    path.write_text(corrupt(path.read_text()))
    assert main(["report", str(run)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and name in err


def test_usage_error_through_the_real_cli(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    r = subprocess.run(
        [sys.executable, "-m", "td3lab", "report", str(tmp_path / "empty")],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2
    assert r.stderr.startswith("td3lab: error: no run folders under") and r.stderr.count("\n") == 1


# ---------------------------------------------------------------------------- statistics


def test_moving_average_and_full_window() -> None:
    x = np.array([1.0, 3.0, 5.0, 7.0])
    assert stats.moving_average(x, 2).tolist() == [1.0, 2.0, 4.0, 6.0]
    assert stats.moving_average(x, 10).tolist() == [1.0, 2.0, 3.0, 4.0]
    full = stats.full_window_mean(x, 3)
    assert np.isnan(full[:2]).all() and full[2:].tolist() == [3.0, 5.0]


def test_iqm_matches_the_trimmed_mean() -> None:
    assert stats.iqm(np.arange(1.0, 9.0)) == pytest.approx(4.5)  # mean of 3, 4, 5, 6
    # Eight values: two cut from each end, whatever their size.
    assert stats.iqm(np.array([1000.0, 0, 20, 0, 2, 0, 10, 1])) == pytest.approx(13 / 4)
    assert stats.iqm(np.array([1.0, 2.0, 100.0])) == pytest.approx(103.0 / 3)  # n < 4: mean
    rows = np.array([[8.0, 1, 2, 7, 3, 6, 4, 5], [1, 1, 1, 1, 9, 9, 9, 9]])
    assert stats.iqm(rows, axis=-1).tolist() == [4.5, 5.0]


def test_probability_of_improvement() -> None:
    assert stats.probability_of_improvement([1.0, 2.0], [1.5, 3.0]) == 0.25
    assert stats.probability_of_improvement([1.0], [1.0]) == 0.5  # a tie counts half
    p, lo, hi = stats.probability_of_improvement_ci(np.array([5.0, 6]), np.array([1.0, 2]))
    assert (p, lo, hi) == (1.0, 1.0, 1.0)


def test_bootstrap_ci_covers_the_point_and_shrinks_with_more_seeds() -> None:
    rng = np.random.default_rng(1)
    few, many = rng.normal(size=5), rng.normal(size=200)
    p1, lo1, hi1 = stats.stratified_bootstrap_ci([few], np.mean, reps=2000)
    p2, lo2, hi2 = stats.stratified_bootstrap_ci([many], np.mean, reps=2000)
    assert lo1 <= p1 <= hi1 and lo2 <= p2 <= hi2
    assert hi2 - lo2 < hi1 - lo1
    # Two strata keep their sizes: a stratum of constant scores never varies.
    p, lo, hi = stats.stratified_bootstrap_ci([np.ones(4), np.full(4, 3.0)], np.mean)
    assert (p, lo, hi) == (2.0, 2.0, 2.0)


def test_trend_change_is_the_slope_change_at_a_bend() -> None:
    curve = np.concatenate([np.zeros(20), 0.5 * np.arange(1, 21)])  # bend at index 19
    c = stats.trend_changes(curve, 5)
    assert np.isnan(c[:5]).all() and np.isnan(c[-5:]).all()
    assert c[19] == pytest.approx(0.5)
    assert np.allclose(c[5:14], 0) and np.allclose(c[25:35], 0)
    assert int(np.nanargmax(c)) == 19


def test_solved_needs_a_full_window_of_episodes() -> None:
    # Above the threshold from the first episode: solved only once 100 episodes exist.
    assert stats.first_reach(stats.full_window_mean(np.full(150, 350.0), 100), 300) == 99
    assert stats.first_reach(stats.full_window_mean(np.full(99, 350.0), 100), 300) is None


def test_max_drop_and_rise() -> None:
    assert stats.max_drop(np.array([0.0, 5, 2, 8, 1, 3])) == 7.0
    assert stats.max_drop(np.arange(5.0)) == 0.0
    r = stats.rise(np.array([3.0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 10, 9]))
    # From the low 0 (index 2, the last before the climb) to the peak 10: 10% = 1, 90% = 9.
    assert (r.start, r.end, r.low, r.high, r.slope) == (3, 11, 0.0, 10.0, pytest.approx(1.0))
    assert stats.rise(np.array([5.0, 4, 3])) is None


def test_collapses_count_falls_below_the_running_peak_until_it_is_regained() -> None:
    from td3lab.report.summary import collapses

    assert collapses(np.array([0, 10, -60, -50, 10, -55, 20]), 60) == 2
    assert collapses(np.array([0, 10, -40, -49, 30]), 60) == 0
    assert collapses(np.array([0, -30, -70, -100, -20]), 60) == 1  # one fall, however deep
    assert collapses(np.array([]), 60) == 0


def test_summary_rows_follow_from_the_known_curves(synthetic: Path, tmp_path: Path) -> None:
    """summary.csv: one row per run, each value what its CSVs give (the ramps of td3-3c
    reach 300 and never fall; ddpg's 60-point fall is one collapse at S = 300)."""
    from td3lab.report.summary import COLUMNS

    out = tmp_path / "report"
    result = build_report([synthetic], out, reps=200)
    assert [p.name for p in result.summary] == ["summary.csv", "summary.json"]
    with open(out / "summary.csv", newline="") as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames) == COLUMNS
        rows = {(r["algo"], int(r["seed"])): r for r in reader}
    assert len(rows) == 5
    n_evals = N_EPISODES * EP_LEN // EVAL_EVERY
    for seed, c in OFFSETS.items():
        r = rows[("td3-3c", seed)]
        evals = alternating(300.0 + c, 20.0, n_evals)
        assert float(r["final_eval_return"]) == pytest.approx(evals[-1])
        assert float(r["best_eval_return"]) == pytest.approx(evals.max())
        assert int(r["best_eval_step"]) == EVAL_EVERY  # the first of the maxima
        assert float(r["train_return_last_100"]) == pytest.approx(ramp(c)[-100:].mean())
        first = int(r["first_step_at_threshold"])
        # the first full 100-episode window whose mean reaches 300
        means = np.convolve(ramp(c), np.ones(100) / 100, "valid")
        assert first == EP_LEN * (int(np.argmax(means >= 300)) + 100)
        assert r["collapses"] == "0" and r["status"] == "finished"
        assert r["threshold"] == "300.0" and r["population"] == "1"
        # the first evaluation is 320 + c, the lowest 280 + c: walks and solves at once
        assert r["first_walking_eval_step"] == r["first_eval_step_at_threshold"] == "1000"
        assert r["evals_falling_after_threshold"] == "0"
    for seed in (0, 1):
        r = rows[("ddpg", seed)]
        assert r["first_step_at_threshold"] == "" and r["collapses"] == "1"
        assert r["first_walking_eval_step"] == r["first_eval_step_at_threshold"] == ""
        assert r["evals_falling_after_threshold"] == ""
        assert float(r["largest_drop"]) == pytest.approx(60.0)
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["runs"]) == 5
    walls = [float(r["wall_time_s"]) for r in rows.values()]
    assert summary["total_wall_time_s"] == pytest.approx(sum(walls))


def test_run_folders_are_named_relative_to_the_paths_given(tmp_path: Path) -> None:
    """Run folders given from different parents are named from the folder they share, a
    single run folder by its own name: never by an absolute path or '.'; the compare
    commands that trained them are kept, from a run folder's own --out too, once each."""
    study, other = tmp_path / "study" / "sweep", tmp_path / "targeted"
    write_run(study / "td3__seed0", "td3", 0, ramp(0.0), alternating(50.0, 5.0, 10))
    write_run(other / "td3-zoo", "td3", 0, ramp(0.0), alternating(60.0, 5.0, 10), gamma=0.98)
    layout.sweep_logs(study).mkdir()
    layout.record_command(study, ["compare", "--algos", "td3"])
    out = tmp_path / "report"
    build_report([study / "td3__seed0", other / "td3-zoo"], out, reps=200)
    with open(out / "summary.csv", newline="") as f:
        folders = sorted(r["folder"] for r in csv.DictReader(f))
    assert folders == ["study/sweep/td3__seed0", "targeted/td3-zoo"]
    assert "`targeted/td3-zoo`" in (out / "report.md").read_text()
    (command,) = json.loads((out / "summary.json").read_text())["commands"]  # the run's --out
    assert command.endswith(" td3lab compare --algos td3")
    build_report([other / "td3-zoo"], out, reps=200)
    with open(out / "summary.csv", newline="") as f:
        assert [r["folder"] for r in csv.DictReader(f)] == ["td3-zoo"]
    build_report([study, other, study], out, reps=200)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["commands"] == [command]  # each sweep folder once
    assert sorted(r["folder"] for r in summary["runs"]) == folders


def test_a_diverged_run_is_shown_as_diverged_not_as_nan_curves(tmp_path: Path) -> None:
    """A run whose run.json says diverged is listed with its step and reason; a folder an
    older td3lab wrote on through a divergence (NaN rows, run.json "finished") is shown as
    diverged at its first NaN row, its curves cut there."""
    root = tmp_path / "runs"
    write_run(root / "td3__seed0", "td3", 0, ramp(0.0), alternating(50.0, 5.0, 10))
    new = root / "td3__seed1"
    write_run(new, "td3", 1, ramp(0.0)[:300], alternating(50.0, 5.0, 3), status="diverged",
              total_steps=150_000)  # fmt: skip
    reason = "critic_loss is nan at step 30,000; the last finite checkpoint is step 25,000"
    status = json.loads((new / "run.json").read_text())
    status.update(reason=reason, diverged_at_step=30_000, steps_done=30_000)
    (new / "run.json").write_text(json.dumps(status))
    old = root / "td3__seed2"
    write_run(old, "td3", 2, ramp(0.0), alternating(50.0, 5.0, 10))
    at = 5 * EVAL_EVERY  # the old td3lab wrote NaN from its fifth evaluation on
    for name in ("evals", "train"):
        path = layout.log_path(old, name)
        lines = path.read_text().splitlines()
        for i, line in enumerate(lines[1:], 1):
            cells = line.split(",")
            if float(cells[0]) >= at:
                lines[i] = ",".join([cells[0], *("nan" for _ in cells[1:-1]), cells[-1]])
        path.write_text("\n".join(lines) + "\n")
    result = build_report([root], tmp_path / "report", reps=200)
    assert sorted(result.unfinished) == [
        f"td3__seed1: diverged at step 30,000 ({reason}), 30,000/150,000 steps",
        f"td3__seed2: diverged at step {at:,} (its CSVs hold NaN or infinite values from "
        f"there on), {at:,}/150,000 steps",
    ]
    assert any("td3__seed2: its CSVs hold NaN" in w for w in result.warnings), result.warnings
    md = result.markdown.read_text()
    assert "| diverged |" in md
    for run in analyse([root]).runs:
        assert np.isfinite(run.evals["return_mean"]).all()
        assert np.isfinite(run.train["critic_loss"]).all()
    assert "nan" not in (tmp_path / "report" / "summary.csv").read_text().lower()


# Values of the wrong type in a hand-edited run.json, each in the summary column that shows
# it (the column is empty: unknown) or, for fields the summary has no column for, nowhere.
MISTYPED_STATUS = [
    ("td3lab_commit", {"a": 1}, "td3lab_commit"),
    ("torch_version", [1], "torch_version"),
    ("cpu_cores", -1e999, "cpu_cores"),
    ("population", [{"a": 1}], None),
    ("device_name", [1], "device_name"),
    ("device_kind", 17, "device_kind"),
    ("compiled", "yes", "compiled"),
    ("status", {"a": 1}, "status"),
]


@pytest.mark.parametrize("field, value, column", MISTYPED_STATUS)
def test_a_mistyped_run_json_value_is_unknown_and_a_report_is_written_whole(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, field: str, value: object, column: str
) -> None:
    """A run.json value of the wrong type is shown as unknown, never a traceback; and a
    report that fails part-way leaves the earlier report as it was, with no new file in it
    and no temporary folder beside it."""
    from td3lab.report import build

    run = tmp_path / "run"
    write_run(run, "td3", 0, np.linspace(-100, 0, 40), np.zeros(4))
    status = json.loads((run / "run.json").read_text())
    status[field] = value
    (run / "run.json").write_text(json.dumps(status))
    out = tmp_path / "report"
    assert main(["report", str(run), "--out", str(out), "--bootstrap", "50"]) == 0
    with open(out / "summary.csv", newline="") as f:
        (row,) = csv.DictReader(f)
    if column is not None:
        assert row[column] == ("unknown" if column == "status" else ""), row[column]
    assert row["population"] == "1"
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    def fail(*args: object, **kwargs: object) -> None:
        raise RuntimeError("killed while writing the summary")

    monkeypatch.setattr(build, "write_summary", fail)
    with pytest.raises(RuntimeError):
        build_report([run], out, window=5, reps=50)  # other figures than the first report's
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report", "run"]


def test_a_walker_that_stands_is_called_so(tmp_path: Path) -> None:
    """Late evaluations that run out the clock far below the threshold: the stability word
    says "(stands)", At a glance says how many seeds stand, summary.csv has the share, and
    the time-limit figure is drawn. Running out the clock with a high return is not standing."""
    n = 200
    flat = np.full(n, -50.0)
    for seed in (0, 1, 2):
        write_run(tmp_path / f"td3-3c__seed{seed}", "td3-3c", seed, flat, np.full(20, -50.0),
                  truncated=1.0)  # fmt: skip
        write_run(tmp_path / f"td3__seed{seed}", "td3", seed, flat + 250, np.full(20, 200.0),
                  truncated=1.0)  # fmt: skip
    out = tmp_path / "report"
    result = build_report([tmp_path], out=out, reps=200)
    md = result.markdown.read_text()
    table2 = md[md.index("## Average reward and stability") :]
    row = next(line for line in table2.splitlines() if line.startswith("| td3-3c"))
    assert "(stands)" in row
    row = next(line for line in table2.splitlines() if line.startswith("| td3 "))
    assert "(stands)" not in row  # slow, but past half the threshold: not standing
    assert "Standing, not walking: td3-3c in 3 of 3 seeds" in md
    assert "(3/3 stand)" in md
    assert (out / "truncated.png").is_file()
    with open(out / "summary.csv") as f:
        rows = {r["group"] + r["seed"]: r for r in csv.DictReader(f)}
    assert float(rows["td3-3c0"]["truncated_fraction_last_20pct"]) == 1.0
    assert rows["td3-3c0"]["stands"] == "True" and rows["td30"]["stands"] == "False"


def test_standing_is_asked_only_where_the_time_limit_means_failure(tmp_path: Path) -> None:
    """On InvertedPendulum-v5 a solved run scores 1,000 with every episode cut by the time
    limit: it reaches the threshold and "walks" by its return alone, and does not stand;
    a BipedalWalker-v3 run logged before the time-limit share has no `stands` value."""
    from conftest import drop_column

    n = 200
    for seed in (0, 1, 2):
        run = tmp_path / "pendulum" / f"td3__seed{seed}"
        write_run(run, "td3", seed, np.full(n, 1000.0), np.full(20, 1000.0), truncated=1.0)
        cfg = json.loads((run / "config.json").read_text())
        (run / "config.json").write_text(json.dumps({**cfg, "env_id": "InvertedPendulum-v5"}))
    old = tmp_path / "walker" / "td3-3c__seed0"
    write_run(old, "td3-3c", 0, np.full(n, -50.0), np.full(20, -50.0), truncated=1.0)
    drop_column(old / "evals.csv", "truncated_fraction")
    result = build_report([tmp_path], out=tmp_path / "report", reps=50)
    md = result.markdown.read_text()
    assert not [line for line in md.splitlines() if line.startswith("|") and "stand" in line]
    assert "Standing, not walking" not in md
    with open(tmp_path / "report" / "summary.csv") as f:
        rows = {r["env_id"] + r["seed"]: r for r in csv.DictReader(f)}
    for seed in (0, 1, 2):
        row = rows[f"InvertedPendulum-v5{seed}"]
        assert row["stands"] == "" and float(row["truncated_fraction_last_20pct"]) == 1.0
        assert row["first_walking_eval_step"] == row["first_eval_step_at_threshold"] == "1000"
    assert rows["BipedalWalker-v30"]["stands"] == ""


def test_walking_milestones_of_a_scripted_run() -> None:
    """The first walking evaluation (≥ 250 with under half cut by the time limit: a slow
    walker that runs out the clock does not count), the first at 300, and the evaluations
    below 200 after that, on BipedalWalker-v3's threshold of 300."""
    from td3lab.report.metrics import milestones

    step = np.arange(1, 9) * 5000
    returns = np.array([-100, 260, 255, 310, 150, 199, 200, 320.0])
    cut = np.array([1.0, 1.0, 0.2, 0.0, 0.0, 0.0, 0.0, 0.0])
    m = milestones(step, returns, cut, 300.0)
    assert (m.walk_step, m.reach_step, m.falls) == (15_000, 20_000, 2)
    # the bounds: 250 walks when under half are cut, 300 reaches, 200 is no fall
    m = milestones(step[:4], np.array([250.0, 250, 300, 200]), np.array([0.5, 0.49, 0, 0]), 300)
    assert (m.walk_step, m.reach_step, m.falls) == (10_000, 15_000, 0)
    m = milestones(step, returns, np.full(8, np.nan), 300.0)  # logged before the share
    assert (m.walk_step, m.reach_step, m.falls) == (10_000, 20_000, 2)
    m = milestones(step[:3], returns[:3], cut[:3], 300.0)
    assert (m.walk_step, m.reach_step, m.falls) == (15_000, None, None)
    for threshold in (None, -100.0):  # Pendulum-v1 has no course to cross
        m = milestones(step, returns, cut, threshold)
        assert (m.walk_step, m.reach_step, m.falls) == (None, None, None)


def test_a_milestones_median_counts_the_seeds_that_never_got_there_as_last() -> None:
    from td3lab.report.metrics import median_first

    assert median_first([30_000, None, 10_000]) == 30_000
    assert median_first([30_000, 10_000]) == 20_000
    assert median_first([30_000, None]) is None  # half the seeds never did
    assert median_first([None, None, 5]) is None and median_first([]) is None


@pytest.mark.parametrize("k,n", [(0, 1), (0, 3), (1, 3), (3, 5), (5, 5), (7, 20)])
def test_the_exact_interval_of_a_share_of_seeds_is_clopper_pearsons(k: int, n: int) -> None:
    """Against its definition by beta quantiles (scipy, where rliable brings it)."""
    beta = pytest.importorskip("scipy.stats").beta
    lo, hi = stats.clopper_pearson(k, n)
    assert lo == (0.0 if k == 0 else pytest.approx(beta.ppf(0.025, k, n - k + 1), abs=1e-9))
    assert hi == (1.0 if k == n else pytest.approx(beta.ppf(0.975, k + 1, n - k), abs=1e-9))
    with pytest.raises(ValueError):
        stats.clopper_pearson(n + 1, n)


def test_the_report_says_how_many_seeds_walk_and_when(tmp_path: Path) -> None:
    """Walking, by evaluation: two seeds of three walk (the third scores 260 running out the
    clock), one never at 300; the median first walk is the later walker's, and a fall
    after 300 is counted per seed."""
    walker = np.concatenate([np.linspace(-100, 320, 10), [150, 320, 330]])
    slow = np.concatenate([np.linspace(-100, 240, 10), [260, 270, 280]])
    out_of_time = np.full(13, 260.0)  # every episode cut by the time limit: not walking
    for seed, evals in enumerate((walker, slow, out_of_time)):
        write_run(tmp_path / f"td3__seed{seed}", "td3", seed, np.linspace(-100, 200, 130),
                  evals, truncated=1.0 if seed == 2 else 0.0)  # fmt: skip
    out = tmp_path / "report"
    md = build_report([tmp_path], out=out, reps=50).markdown.read_text()
    section = md[md.index("## Walking, by evaluation") : md.index("## Overestimation")]
    row = next(line for line in section.splitlines() if line.startswith("| td3 "))
    assert [c.strip() for c in row.strip("|").split("|")] == [
        "td3", "3", "2/3 [9%, 99%]", "11,000", "1/3 [1%, 91%]", "not by the median seed",
        "1, —, —"
    ]  # fmt: skip
    assert "Clopper-Pearson" in section
    assert "at least 250" in section and "below 200" in section
    status = json.loads((tmp_path / "td3__seed2" / "run.json").read_text())
    (tmp_path / "td3__seed2" / "run.json").write_text(json.dumps({**status, "status": "running"}))
    md = build_report([tmp_path], out=out, reps=50).markdown.read_text()
    row = next(
        line for line in md[md.index("## Walking") :].splitlines() if line.startswith("| td3 ")
    )
    assert "| 3 (2 finished) |" in row and "not by the median seed yet" in row


def test_runs_written_before_the_time_limit_column_still_report(tmp_path: Path) -> None:
    """evals.csv without truncated_fraction (an older td3lab): the report is whole, with the
    share unknown and no time-limit figure."""
    run = tmp_path / "td3__seed0"
    write_run(run, "td3", 0, np.linspace(-100, 200, 200), np.linspace(-100, 200, 20))
    drop_column(run / "evals.csv", "truncated_fraction")
    out = tmp_path / "report"
    build_report([run], out=out, reps=200)
    assert (out / "report.md").is_file() and not (out / "truncated.png").exists()
    with open(out / "summary.csv") as f:
        (row,) = csv.DictReader(f)
    assert row["truncated_fraction_last_20pct"] == "" and row["stands"] == ""

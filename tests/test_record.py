import json
import os
import subprocess
import sys
import textwrap

import imageio.v3 as iio
import numpy as np
import pytest
import torch
from conftest import ROOT
from PIL import Image

from td3lab.algo.agent import TD3Agent
from td3lab.config import resolve
from td3lab.errors import UsageError
from td3lab.train.envs import RECORD_STREAM, episode_seed, make_env
from td3lab.train.evaluation import evaluate
from td3lab.train.record import record_video

# Pendulum-v1: 500x500 at 30 fps, every episode 200 steps (time limit).
# BipedalWalker-v3: 600x400 at 50 fps; the untrained actor falls within ~100 steps.
DIMS = {"Pendulum-v1": (3, 1), "BipedalWalker-v3": (24, 4)}


def make_agent(env_id: str) -> TD3Agent:
    cfg = resolve(algo="td3", env_id=env_id, sets=["network.hidden=[16,16]"])
    torch.manual_seed(0)
    return TD3Agent(cfg, *DIMS[env_id], torch.device("cpu"))


def unrendered(agent: TD3Agent, env_id: str, episodes: int, seed: int = 0):
    """The same episodes without rendering, through the evaluation protocol."""
    seeds = [episode_seed(seed, RECORD_STREAM, i) for i in range(episodes)]
    return evaluate(agent, env_id, seeds, gamma=0.99)


def first_render(env_id: str, seed: int) -> np.ndarray:
    """The episode's first frame as the env draws it, without the overlay."""
    env = make_env(env_id, render_mode="rgb_array")
    try:
        env.reset(seed=seed)
        return env.render()
    finally:
        env.close()


def read(path) -> np.ndarray:
    """Every frame of the file, decoded by the backend that wrote it."""
    return iio.imread(path, index=None, plugin=plugin(path))


def plugin(path) -> str:
    return "FFMPEG" if str(path).lower().endswith(".mp4") else "pillow"


def diff(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a.astype(np.int16) - b.astype(np.int16)).mean())


def gif_durations(path) -> list[int]:
    with Image.open(path) as im:
        durations = []
        for i in range(im.n_frames):
            im.seek(i)
            durations.append(im.info["duration"])
    return durations


def only_outputs(folder, *names):
    """Nothing else in the folder: in particular no temporary file left behind."""
    assert sorted(p.name for p in folder.iterdir()) == sorted(names)


def test_mp4_frames_overlay_hold_cap_and_returns(tmp_path):
    env_id = "Pendulum-v1"
    agent = make_agent(env_id)
    out = tmp_path / "pendulum.mp4"
    # Episode 1 whole (201 frames + 30 held), episode 2 cut by the cap after 19 frames.
    res = record_video(agent, env_id, out, episodes=2, seed=3, max_frames=250)
    only_outputs(tmp_path, "pendulum.mp4", "pendulum.mp4.json")

    assert res.path == out and res.frames == 250 and res.fps == 30.0
    video = read(out)
    assert video.shape == (250, 500, 500, 3)
    meta = iio.immeta(out, plugin="FFMPEG")
    assert meta["codec"] == "h264" and meta["pix_fmt"].startswith("yuv420p")
    assert meta["fps"] == 30.0

    # Returns and lengths are those of the unrendered episodes, the cut one included.
    ref = unrendered(agent, env_id, 2, seed=3)
    assert res.returns == ref.returns.tolist()
    assert res.lengths == ref.lengths.tolist() == [200, 200]
    side = json.loads(res.sidecar.read_text())
    assert res.sidecar == tmp_path / "pendulum.mp4.json"
    assert side["frames"] == 250 and side["fps"] == 30.0
    assert (side["width"], side["height"]) == (500, 500)
    assert [e["return"] for e in side["episodes"]] == ref.returns.tolist()
    assert [e["seed"] for e in side["episodes"]] == [
        episode_seed(3, RECORD_STREAM, i) for i in (0, 1)
    ]
    assert [(e["episode"], e["length"], e["frames"], e["cut"]) for e in side["episodes"]] == [
        (0, 200, 231, False),
        (1, 200, 19, True),
    ]

    # The overlay darkens the top-left corner and leaves the rest of the picture as rendered.
    raw = first_render(env_id, res.seeds[0])
    assert diff(video[0][:16, :120], raw[:16, :120]) > 60
    assert diff(video[0][100:], raw[100:]) < 2
    # Episode 2 starts right after episode 1's hold.
    raw2 = first_render(env_id, res.seeds[1])
    assert diff(video[231][100:], raw2[100:]) < 2
    assert diff(video[230][100:], raw2[100:]) > diff(video[231][100:], raw2[100:])

    # The hold: 30 copies (1 s) of the last step, with the final return in place of the step.
    last_step, hold = video[200], video[201:231]
    assert max(diff(f, hold[0]) for f in hold) < 1
    assert diff(hold[0][40:], last_step[40:]) < 1
    assert diff(hold[0][:30, :300], last_step[:30, :300]) > 3
    # The step counter changes the overlay from frame to frame.
    assert diff(video[1][:30, :300], video[100][:30, :300]) > 1


def test_gif_subsampled_half_size_looping_real_time(tmp_path):
    env_id = "Pendulum-v1"
    agent = make_agent(env_id)
    out = tmp_path / "pendulum.gif"
    res = record_video(agent, env_id, out, episodes=1)
    only_outputs(tmp_path, "pendulum.gif", "pendulum.gif.json")

    # 30 fps -> every 2nd step at 15 fps: steps 0, 2, ..., 200 and one held frame.
    assert res.frames == 200 // 2 + 1 + 1 == 102 and res.fps == 15.0
    frames = read(out)
    assert frames.shape == (102, 250, 250, 3)
    assert iio.immeta(out, plugin="pillow")["loop"] == 0

    # Each frame's time adds up to real time, and the held frame stays 1 s.
    durations = gif_durations(out)
    assert durations[-1] == 1000
    assert abs(sum(durations[:-1]) - 101 * 1000 / 15) <= 10
    assert set(durations[:-1]) <= {60, 70}

    side = json.loads(res.sidecar.read_text())
    assert side["frames"] == 102 and side["frame_stride"] == 2 and side["fps"] == 15.0
    assert (side["width"], side["height"]) == (250, 250)
    ref = unrendered(agent, env_id, 1)
    assert res.returns == [e["return"] for e in side["episodes"]] == ref.returns.tolist()

    small = np.asarray(Image.fromarray(first_render(env_id, res.seeds[0])).reduce(2))
    assert diff(frames[0][:10, :60], small[:10, :60]) > 60
    assert diff(frames[0][60:], small[60:]) < 2


def test_gif_max_frames(tmp_path):
    env_id = "Pendulum-v1"
    agent = make_agent(env_id)
    res = record_video(agent, env_id, tmp_path / "p.gif", episodes=3, max_frames=7)
    assert res.frames == 7 and len(read(res.path)) == 7
    # Only the episode in the video is run; it still runs to its end for its return.
    assert res.lengths == [200] and res.returns == unrendered(agent, env_id, 1).returns.tolist()
    assert json.loads(res.sidecar.read_text())["episodes"][0]["cut"] is True


def test_bipedal_walker_capped_mp4(tmp_path):
    env_id = "BipedalWalker-v3"
    agent = make_agent(env_id)
    ref = unrendered(agent, env_id, 2, seed=1)
    # Whole episodes take 1 + length + 50 held frames; cap inside the second one.
    first = 1 + int(ref.lengths[0]) + 50
    cap = first + 40
    res = record_video(agent, env_id, tmp_path / "walker.mp4", episodes=2, seed=1, max_frames=cap)
    assert res.frames == cap and res.fps == 50.0
    video = read(res.path)
    assert video.shape == (cap, 400, 600, 3)
    assert res.returns == ref.returns.tolist() and res.lengths == ref.lengths.tolist()
    side = json.loads(res.sidecar.read_text())
    assert [(e["frames"], e["cut"]) for e in side["episodes"]] == [(first, False), (40, True)]
    raw = first_render(env_id, res.seeds[0])
    assert diff(video[0][:16, :150], raw[:16, :150]) > 60
    assert diff(video[0][60:], raw[60:]) < 3


def test_fps_sets_playback_rate_and_hold(tmp_path):
    agent = make_agent("Pendulum-v1")
    res = record_video(agent, "Pendulum-v1", tmp_path / "p.mp4", fps=10, max_frames=5)
    assert res.fps == 10.0 and iio.immeta(res.path, plugin="FFMPEG")["fps"] == 10.0
    assert len(read(res.path)) == 5


@pytest.mark.parametrize("name", ["walker.avi", "walker", "walker.mp4.part", "walker.webm"])
def test_bad_extension_is_a_usage_error_and_writes_nothing(tmp_path, name):
    with pytest.raises(UsageError, match=r"\.mp4 or \.gif"):
        record_video(make_agent("Pendulum-v1"), "Pendulum-v1", tmp_path / name)
    only_outputs(tmp_path)


def test_extension_is_case_insensitive(tmp_path):
    res = record_video(make_agent("Pendulum-v1"), "Pendulum-v1", tmp_path / "P.GIF", max_frames=2)
    assert res.frames == 2 and len(read(res.path)) == 2


@pytest.mark.parametrize("ext", [".mp4", ".gif"])
def test_failure_leaves_old_output_and_no_temp_file(tmp_path, ext):
    agent = make_agent("Pendulum-v1")
    out = tmp_path / f"walker{ext}"
    out.write_bytes(b"old video")
    (tmp_path / f"walker{ext}.json").write_text("old sidecar")
    real_policy, calls = agent.eval_policy, []

    def failing_policy(obs):
        calls.append(1)
        if len(calls) == 30:
            raise RuntimeError("boom")
        return real_policy(obs)

    agent.eval_policy = failing_policy  # record acts with the evaluated policy
    with pytest.raises(RuntimeError, match="boom"):
        record_video(agent, "Pendulum-v1", out)
    assert out.read_bytes() == b"old video"
    assert (tmp_path / f"walker{ext}.json").read_text() == "old sidecar"
    only_outputs(tmp_path, f"walker{ext}", f"walker{ext}.json")


def test_headless_without_sdl_settings(tmp_path):
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("SDL_VIDEODRIVER", "SDL_AUDIODRIVER", "DISPLAY", "WAYLAND_DISPLAY")
    }
    env.pop("XDG_RUNTIME_DIR", None)
    script = textwrap.dedent(
        f"""
        import os, sys, torch
        from pathlib import Path
        sys.path.insert(0, {str(ROOT / "tests")!r})
        from test_record import make_agent
        from td3lab.train.record import record_video
        res = record_video(make_agent("Pendulum-v1"), "Pendulum-v1",
                           Path({str(tmp_path / "h.mp4")!r}), max_frames=4)
        print(res.frames, os.environ["SDL_VIDEODRIVER"])
        """
    )
    proc = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["4", "dummy"]
    # Without the dummy driver, SDL probes for a Wayland/X display and complains on stderr.
    assert "XDG_RUNTIME_DIR" not in proc.stderr
    assert len(read(tmp_path / "h.mp4")) == 4

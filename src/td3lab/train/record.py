"""Videos of a policy: deterministic episodes rendered to an MP4 or a GIF, with a text overlay,
and their returns beside the file as JSON. See docs/record.md."""

from __future__ import annotations

import contextlib
import json
import math
import os
import secrets
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym

from td3lab.algo.agent import TD3Agent
from td3lab.errors import UsageError
from td3lab.runfolder.files import fsync_path
from td3lab.train.envs import RECORD_STREAM, ActionScaler, episode_seed, make_env
from td3lab.train.evaluation import check_policy_action
from td3lab.train.video import GifSink, Mp4Sink, Sink

FORMATS = (".mp4", ".gif")


@dataclass
class RecordResult:
    path: Path  # the video
    sidecar: Path  # `<path>.json`
    returns: list[float]  # full episode returns, even where max_frames cut the video short
    lengths: list[int]
    seeds: list[int]  # each episode's reset seed
    frames: int  # frames in the file, as a reader counts them
    fps: float  # the file's playback rate


def record_video(
    agent: TD3Agent,
    env_id: str,
    out: Path,
    episodes: int = 1,
    seed: int = 0,
    fps: int | None = None,
    max_frames: int | None = None,
) -> RecordResult:
    """Render `episodes` deterministic episodes of `agent` on `env_id` into `out` (.mp4 or
    .gif, by extension) and write their returns to `<out>.json`.

    Episode `i` is reset with `episode_seed(seed, RECORD_STREAM, i)`. `fps` is the playback
    rate (default: the env's `render_fps`, i.e. real time); one frame is rendered per env
    step. `max_frames` caps the frames in the file: the episode being filmed when it is hit
    still runs to its end unrendered, so its return is the true one, and later episodes are
    not run. Both files are written to temporary files in the same folder and renamed into
    place, so a failure never leaves a partial video or sidecar behind.
    """
    out = Path(out)
    _check_request(out, episodes, fps, max_frames)
    _render_headless()
    rows, sink = _film(agent, env_id, out, episodes, seed, fps, max_frames)
    result = RecordResult(
        path=out,
        sidecar=out.with_name(out.name + ".json"),
        returns=[r["return"] for r in rows],
        lengths=[r["length"] for r in rows],
        seeds=[r["seed"] for r in rows],
        frames=sink.frames,
        fps=sink.fps,
    )
    sidecar = {
        "env_id": env_id,
        "seed": seed,
        "seed_stream": RECORD_STREAM,
        "episodes_requested": episodes,
        "format": out.suffix.lower()[1:],
        "fps": sink.fps,
        "frames": sink.frames,
        "frame_stride": sink.stride,
        "width": sink.size[0],
        "height": sink.size[1],
        "max_frames": max_frames,
        "episodes": rows,
    }
    with _replace_when_done(result.sidecar) as tmp:
        tmp.write_text(json.dumps(sidecar, indent=2) + "\n")
        fsync_path(tmp)
    return result


def _check_request(out: Path, episodes: int, fps: int | None, max_frames: int | None) -> None:
    """Refuse, before any environment is made, what `record_video` cannot do."""
    if out.suffix.lower() not in FORMATS:
        raise UsageError(
            f"cannot record to '{out}': the file name must end in .mp4 or .gif "
            f"(got '{out.suffix or 'no extension'}')"
        )
    if out.is_dir():
        raise UsageError(f"cannot record to '{out}': it is a folder")
    sidecar = out.with_name(out.name + ".json")
    if sidecar.is_dir():  # else the video would be written and its returns not
        raise UsageError(f"cannot record to '{out}': its returns' file {sidecar} is a folder")
    if episodes < 1:
        raise UsageError(f"episodes must be at least 1 (got {episodes})")
    if fps is not None and fps <= 0:
        raise UsageError(f"fps must be positive (got {fps})")
    if max_frames is not None and max_frames < 1:
        raise UsageError(f"max_frames must be at least 1 (got {max_frames})")


def _render_headless() -> None:
    """Headless machines: SDL must not look for a display or a sound card when Gymnasium's
    renderers call pygame.init(); rgb_array rendering needs neither. A user's own setting
    wins."""
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")


def _film(
    agent: TD3Agent,
    env_id: str,
    out: Path,
    episodes: int,
    seed: int,
    fps: int | None,
    max_frames: int | None,
) -> tuple[list[dict], Sink]:
    """Film the episodes into `out` (renamed into place only once whole): each episode's
    row, and the closed sink, which knows the file's frames, rate and size."""
    env = make_env(env_id, render_mode="rgb_array")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        source_fps = float(fps or env.metadata.get("render_fps") or 30)
        scale = ActionScaler(env.action_space)
        budget = max_frames if max_frames is not None else math.inf
        rows: list[dict] = []
        with _replace_when_done(out) as tmp:
            sink: Sink = (
                Mp4Sink(tmp, source_fps)
                if out.suffix.lower() == ".mp4"
                else GifSink(tmp, source_fps)
            )
            try:
                for i in range(episodes):
                    if sink.frames >= budget:
                        break
                    if i > 0:  # a fresh environment per episode, as in evaluation
                        env.close()
                        env = make_env(env_id, render_mode="rgb_array")
                    rows.append(_film_episode(agent, env, scale, sink, i, episodes, seed, budget))
                sink.close()
            except BaseException:
                sink.abort()
                raise
        return rows, sink
    finally:
        env.close()


def _film_episode(
    agent: TD3Agent,
    env: gym.Env,
    scale: ActionScaler,
    sink: Sink,
    index: int,
    episodes: int,
    seed: int,
    budget: float,
) -> dict:
    """Run one deterministic episode to its end, filming while the frame budget lasts."""
    ep_seed = episode_seed(seed, RECORD_STREAM, index)
    label = f"episode {index + 1}/{episodes}"
    start = sink.frames
    obs, _ = env.reset(seed=ep_seed)
    total, t, complete = 0.0, 0, False
    sink.add(env.render(), f"{label}   step 0   return 0.0")
    while True:
        action = agent.eval_policy(obs)
        check_policy_action(action)
        obs, reward, terminated, truncated, _ = env.step(scale(action))
        total += float(reward)
        t += 1
        done = bool(terminated or truncated)
        # Past the budget the episode still runs, unrendered, so that its return is the
        # true one; skipped steps are not rendered either, rendering being the slow part.
        if sink.frames < budget and (sink.keeps(t) or done):
            raw = env.render()
            if sink.keeps(t):
                sink.add(raw, f"{label}   step {t}   return {total:.1f}")
            if done and sink.frames < budget:
                # The hold may be cut short by the budget, never overrun it.
                n = int(min(sink.hold_frames, budget - sink.frames))
                sink.hold(raw, f"{label}   final return {total:.1f}", n)
                complete = n == sink.hold_frames
        if done:
            break
    return {
        "episode": index,
        "seed": ep_seed,
        "return": total,
        "length": t,
        "frames": sink.frames - start,
        "cut": not complete,  # max_frames ended the video before this episode's end
    }


@contextlib.contextmanager
def _replace_when_done(path: Path) -> Iterator[Path]:
    """A fresh temporary path beside `path`, with its extension (writers pick the format from
    it), renamed over `path` when the block succeeds and deleted when it fails."""
    tmp = path.with_name(f".{path.stem}.tmp{secrets.token_hex(4)}{path.suffix}")
    # Created here, not by mkstemp, so that the final file gets the umask's permissions
    # rather than mkstemp's owner-only 0600: videos are made to be shared.
    os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise

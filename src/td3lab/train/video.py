"""How rendered frames become a video file: the text overlay, and the MP4 and GIF writers
(`Mp4Sink`, `GifSink`) that `record.record_video` films into."""

from __future__ import annotations

import contextlib
import math
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from td3lab.runfolder.files import fsync_path

# How long the last frame of each episode stays on screen with the final return.
HOLD_SECONDS = 1.0

# GIF frames are stored in 1/100 s units and browsers slow down anything faster than 50 fps
# to 10 fps, so every `stride`-th frame is kept to stay at or under this rate.
GIF_MAX_FPS = 25.0

# A GIF stores every changed pixel with at most 256 colours: even at half width and height it
# is over twice the size of the full-size MP4 (docs/record.md has measured sizes).
GIF_REDUCE = 2

# libx264 constant-rate factor, via imageio's 0-10 quality scale (6 -> crf 20): the flat
# colours of Box2D renders stay sharp, and a 1600-step BipedalWalker episode is under 1 MB.
MP4_QUALITY = 6.0


class Sink:
    """Frames on their way into a file: which env steps to keep, the overlay, the hold."""

    def __init__(self, path: Path, source_fps: float, stride: int, reduce: int) -> None:
        self.path = path
        self.stride = stride
        self.reduce = reduce
        self.source_fps = source_fps
        self.fps = source_fps / stride
        self.frames = 0
        self.size: tuple[int, int] = (0, 0)
        self._font: ImageFont.FreeTypeFont | ImageFont.ImageFont | None = None

    @property
    def hold_frames(self) -> int:
        return 1

    def keeps(self, step: int) -> bool:
        return step % self.stride == 0

    def add(self, raw: np.ndarray, text: str) -> None:
        self._write(self._prepare(raw, text), 1, self.stride / self.source_fps)
        self.frames += 1

    def hold(self, raw: np.ndarray, text: str, n: int) -> None:
        """The episode's last frame, `n` frames of the file (at most `hold_frames`)."""
        if n > 0:
            self._write(self._prepare(raw, text), n, HOLD_SECONDS)
            self.frames += n

    def _prepare(self, raw: np.ndarray, text: str) -> np.ndarray:
        frame = np.ascontiguousarray(raw[..., :3], dtype=np.uint8)
        if self.reduce > 1:
            # Averages reduce x reduce blocks: smooth edges, and 3x faster than a resize.
            frame = np.asarray(Image.fromarray(frame).reduce(self.reduce))
        # The overlay goes on after reducing so that its text stays crisp at any size.
        frame = _pad_even(_overlay(frame, text, self._font_for(frame.shape[0])))
        if self.frames == 0:
            self.size = (frame.shape[1], frame.shape[0])
        return frame

    def _font_for(self, height: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
        if self._font is None:
            # Scaled with the picture: 14 px on BipedalWalker's 400. Pillow built without
            # FreeType ignores the size and gives its fixed bitmap font.
            self._font = ImageFont.load_default(size=max(10, round(height / 28)))
        return self._font

    def _write(self, frame: np.ndarray, n: int, seconds: float) -> None:
        """Put `frame` in the file as `n` frames shown for `seconds` in all."""
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def abort(self) -> None:
        raise NotImplementedError


class Mp4Sink(Sink):
    """H.264 in yuv420p through imageio's ffmpeg writer, one frame per env step."""

    def __init__(self, path: Path, source_fps: float) -> None:
        super().__init__(path, source_fps, stride=1, reduce=1)
        self._writer = None

    @property
    def hold_frames(self) -> int:
        return max(1, round(HOLD_SECONDS * self.fps))

    def _write(self, frame: np.ndarray, n: int, seconds: float) -> None:
        # A constant frame rate: the time on screen is the number of copies.
        if self._writer is None:
            import imageio.v2 as imageio

            self._writer = imageio.get_writer(
                self.path,
                format="FFMPEG",
                mode="I",
                fps=self.fps,
                codec="libx264",
                pixelformat="yuv420p",
                quality=MP4_QUALITY,
                # Frames are already padded to even sizes (yuv420p halves chroma both ways);
                # imageio's default of 16 would instead rescale them, stretching the picture.
                macro_block_size=2,
                ffmpeg_log_level="error",
                # The index at the front lets browsers start playing before the download ends;
                # veryfast encodes these simple scenes faster than medium and, measured,
                # into smaller files.
                output_params=["-movflags", "+faststart", "-preset", "veryfast"],
            )
        for _ in range(n):
            self._writer.append_data(frame)

    def close(self) -> None:
        if self._writer is None:
            raise RuntimeError("no frames were rendered")
        writer, self._writer = self._writer, None
        writer.close()
        fsync_path(self.path)

    def abort(self) -> None:
        writer, self._writer = self._writer, None
        if writer is not None:
            with contextlib.suppress(Exception):
                writer.close()


class GifSink(Sink):
    """An endlessly looping GIF, `GIF_REDUCE` times smaller and at most `GIF_MAX_FPS`, via Pillow.

    Pillow writes a GIF in one call, so frames are kept in memory until `close`, already
    reduced to 256-colour palette images (a quarter of the bytes of RGB)."""

    def __init__(self, path: Path, source_fps: float) -> None:
        stride = max(1, math.ceil(source_fps / GIF_MAX_FPS - 1e-9))
        super().__init__(path, source_fps, stride=stride, reduce=GIF_REDUCE)
        self._images: list[Image.Image] = []
        self._durations: list[int] = []
        self._clock_ms = 0.0  # exact playback time so far, before rounding to GIF's 10 ms

    def _write(self, frame: np.ndarray, n: int, seconds: float) -> None:
        # A hold is one frame with a long duration (hold_frames is 1): Pillow would merge
        # repeated identical frames into one anyway, and readers must count what we report.
        # Fast octree: much faster than Pillow's default median cut and, on these flat-coloured
        # renders, half the file size; no dithering, which would only add noise to compress.
        img = Image.fromarray(frame).quantize(
            256, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE
        )
        start = _round10(self._clock_ms)
        self._clock_ms += seconds * 1000.0
        # Rounding the running clock, not each frame, keeps playback real time on average
        # when a frame time is not a whole number of 10 ms (e.g. 66.7 ms at 15 fps).
        self._durations.append(max(10, _round10(self._clock_ms) - start))
        self._images.append(img)

    def close(self) -> None:
        if not self._images:
            raise RuntimeError("no frames were rendered")
        first, *rest = self._images
        first.save(
            self.path,
            format="GIF",
            save_all=True,
            append_images=rest,
            duration=self._durations,
            loop=0,
        )
        self._images, self._durations = [], []
        fsync_path(self.path)

    def abort(self) -> None:
        self._images, self._durations = [], []


def _round10(ms: float) -> int:
    return int(round(ms / 10.0)) * 10


def _overlay(
    frame: np.ndarray, text: str, font: ImageFont.FreeTypeFont | ImageFont.ImageFont
) -> np.ndarray:
    """`text` in white on a darkened box in the top-left corner: readable on the white or
    sky-blue backgrounds of Gymnasium's renders without hiding the scene behind it."""
    pad = max(3, frame.shape[0] // 80)
    _, _, right, bottom = font.getbbox(text)
    arr = np.array(frame)
    arr[: int(bottom) + 2 * pad, : int(right) + 2 * pad] //= 3
    img = Image.fromarray(arr)
    ImageDraw.Draw(img).text((pad, pad), text, fill=(255, 255, 255), font=font)
    return np.asarray(img)


def _pad_even(frame: np.ndarray) -> np.ndarray:
    """Repeat the last row/column where a side is odd: yuv420p needs even sizes, and padding
    keeps the picture's proportions where a resize would stretch it."""
    h, w = frame.shape[:2]
    if h % 2 == 0 and w % 2 == 0:
        return frame
    return np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")

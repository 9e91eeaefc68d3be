"""Episode videos: every camera the policy uses, side by side, with what happened drawn on.

The design in full: docs/design/actors.video.md.
"""

from __future__ import annotations

import io
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw, ImageFont

PANEL_PX = 336
"""Target panel side in pixels (84 px frames at 4x)."""
GAP = 8
BAR = 26
FAILED_RGB = (110, 110, 110)
BACKGROUND = (18, 18, 18)
TEXT = (235, 235, 235)
RED = (235, 70, 70)
GREEN = (90, 220, 110)
MAX_SECONDS = 20.0
"""Long episodes play faster: fps = max(`MIN_FPS`, frames / MAX_SECONDS)."""
MIN_FPS = 10


_WIDEST_STATUS = (
    "step 1000/1000   reward -10.000   return -1000.00   success yes",
    "end of episode (1000 steps)   return -1000.00   success yes",
)
"""The longest status lines `EpisodeVideo` draws (episodes of up to 1,000 decisions)."""


def _font(size: int) -> Any:
    try:
        return ImageFont.load_default(size=size)  # FreeType (Pillow >= 10.1)
    except (TypeError, OSError):
        return ImageFont.load_default()


def _up16(n: int) -> int:
    return -(-n // 16) * 16


@dataclass(frozen=True)
class _Step:
    images: dict[str, np.ndarray]
    """Newest (3, H, W) frame of each delivering camera (copies)."""
    status: str
    success: bool


@dataclass(frozen=True)
class VideoInfo:
    path: Path
    frames: int
    size: tuple[int, int]
    """(width, height) in pixels."""
    fps: int


class EpisodeVideo:
    """The frames of one episode (see the module docstring)."""

    def __init__(
        self,
        cameras: Sequence[str],
        image_side: int,
        *,
        title: str,
        panel_px: int = PANEL_PX,
        onlookers: Sequence[str] = (),
    ) -> None:
        """`onlookers`: cameras among `cameras` drawn for whoever watches, not the policy's."""
        if not cameras:
            raise ValueError("a video needs at least one camera")
        self.cameras = tuple(cameras)
        self.onlookers = tuple(onlookers)
        self.scale = max(1, round(panel_px / image_side))
        self.side = image_side * self.scale
        self.title = title
        n = len(self.cameras)
        self.font = _font(15)
        # as wide as the title and the longest status line too: one 32 px camera is 320 px
        probe = ImageDraw.Draw(Image.new("RGB", (1, 1)))
        text = max(probe.textlength(t, font=self.font) for t in (title, *_WIDEST_STATUS))
        self.width = _up16(max(n * self.side + (n + 1) * GAP, math.ceil(text) + 2 * GAP))
        self.height = _up16(3 * BAR + self.side + GAP)
        self.steps: list[_Step] = []
        self.big = _font(max(15, self.side // 10))
        self.ret = 0.0

    def add(
        self,
        obs: Mapping[str, Any],
        delivering: Sequence[str],
        *,
        step: int,
        steps: int,
        reward: float,
        success: bool,
    ) -> None:
        """The frame of decision `step` (0-based) of `steps`: `obs` is what the env gave before
        the action, `reward` and `success` what the step returned."""
        self.ret += float(reward)
        status = (
            f"step {step + 1}/{steps}   reward {reward:+.3f}   return {self.ret:+.2f}   "
            f"success {'yes' if success else 'no'}"
        )
        self._keep(obs, delivering, status, success)

    def finish(self, obs: Mapping[str, Any], delivering: Sequence[str], *, success: bool) -> None:
        """The final observation (after the last step)."""
        status = (
            f"end of episode ({len(self.steps)} steps)   return {self.ret:+.2f}   "
            f"success {'yes' if success else 'no'}"
        )
        self._keep(obs, delivering, status, success)

    def _keep(
        self, obs: Mapping[str, Any], delivering: Sequence[str], status: str, success: bool
    ) -> None:
        images = {c: np.array(np.asarray(obs[c])[-3:]) for c in self.cameras if c in delivering}
        self.steps.append(_Step(images, status, success))

    def __len__(self) -> int:
        """Frames in the video."""
        return len(self.steps)

    def frame(self, k: int) -> np.ndarray:
        """Video frame k, (height, width, 3) uint8."""
        st = self.steps[k]
        return self._compose(st.images, st.status, st.success)

    def _compose(self, images: Mapping[str, np.ndarray], status: str, success: bool) -> np.ndarray:
        img = Image.new("RGB", (self.width, self.height), BACKGROUND)
        draw = ImageDraw.Draw(img)
        draw.text((GAP, 5), self.title, fill=TEXT, font=self.font)
        top = BAR
        for k, cam in enumerate(self.cameras):
            x = GAP + k * (self.side + GAP)
            failed = cam not in images
            if failed:
                draw.rectangle((x, top, x + self.side - 1, top + self.side - 1), fill=FAILED_RGB)
                msg = "camera failed"
                w = draw.textlength(msg, font=self.big)
                draw.text(
                    (x + (self.side - w) / 2, top + self.side / 2 - self.big.size / 2),
                    msg,
                    fill=TEXT,
                    font=self.big,
                )
            else:
                frame = images[cam].transpose(1, 2, 0)  # HWC
                big = frame.repeat(self.scale, axis=0).repeat(self.scale, axis=1)
                img.paste(Image.fromarray(np.ascontiguousarray(big)), (x, top))
            label = cam + ("  (failed)" if failed else "")
            if not failed and cam in self.onlookers:
                label = f"{cam}  (not seen by the policy)"
            draw.text((x, top + self.side + 4), label, fill=RED if failed else TEXT, font=self.font)
        draw.text(
            (GAP, top + self.side + BAR + 4),
            status,
            fill=GREEN if success else TEXT,
            font=self.font,
        )
        return np.asarray(img)

    def fps(self) -> int:
        return max(MIN_FPS, math.ceil(len(self) / MAX_SECONDS))

    def write(self, path: Path) -> VideoInfo:
        """The frames as an H.264 MP4 at `path` (written to a temporary name, then renamed)."""
        import imageio_ffmpeg

        if not self.steps:
            raise ValueError("no frames to write")
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
        fps = self.fps()
        try:
            writer = imageio_ffmpeg.write_frames(
                str(tmp),
                (self.width, self.height),
                fps=fps,
                codec="libx264",
                quality=7,
                macro_block_size=16,
                ffmpeg_log_level="error",
            )
            writer.send(None)  # start ffmpeg
            for k in range(len(self)):
                writer.send(np.ascontiguousarray(self.frame(k)).tobytes())
            writer.close()
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
        return VideoInfo(path, len(self), (self.width, self.height), fps)


TB_SCALE = 0.5
TB_MAX_FRAMES = 100


def gif_bytes(video: EpisodeVideo, *, scale: float = TB_SCALE) -> bytes:
    """An animated GIF of the video's frames (at most `TB_MAX_FRAMES`, evenly subsampled),
    `scale`d: what TensorBoard's image dashboard plays as a video."""
    step = max(1, math.ceil(len(video) / TB_MAX_FRAMES))
    picked = [video.frame(k) for k in range(0, len(video), step)]
    h, w = picked[0].shape[:2]
    size = (max(16, int(w * scale)), max(16, int(h * scale)))
    images = [Image.fromarray(f).resize(size, Image.Resampling.BILINEAR) for f in picked]
    buf = io.BytesIO()
    images[0].save(
        buf,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        duration=int(1000 * step / video.fps()),
        loop=0,
    )
    return buf.getvalue()


class TensorBoardVideos:
    """Episode videos as animated GIF image summaries in a TensorBoard log folder (the run's
    tb/, beside the learner's scalars: a file of this writer's own). TensorBoard's `add_video`
    needs moviepy; a GIF in an image summary is what it writes, done here with PIL."""

    def __init__(self, logdir: Path, suffix: str) -> None:
        self.logdir = logdir
        self.suffix = suffix
        self._writer: Any = None

    def add(self, tag: str, video: EpisodeVideo, step: int) -> None:
        from tensorboard.compat.proto.summary_pb2 import Summary

        if self._writer is None:
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(str(self.logdir), filename_suffix=f".{self.suffix}")
        gif = gif_bytes(video)
        w, h = Image.open(io.BytesIO(gif)).size
        image = Summary.Image(height=h, width=w, colorspace=3, encoded_image_string=gif)
        summary = Summary(value=[Summary.Value(tag=tag, image=image)])
        self._writer.file_writer.add_summary(summary, step)
        self._writer.flush()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


def read_video(path: Path) -> tuple[list[np.ndarray], tuple[int, int], float]:
    """Decode an MP4: (frames as HxWx3 uint8, (width, height), fps). For tests and stills."""
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    w, h = meta["size"]
    frames = [np.frombuffer(b, np.uint8).reshape(h, w, 3) for b in reader]
    return frames, (w, h), float(meta["fps"])


__all__ = ["EpisodeVideo", "TensorBoardVideos", "VideoInfo", "gif_bytes", "read_video"]

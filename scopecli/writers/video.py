"""The annotated video: tracks, the regions the detector saw, and a key-frame badge."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from scopecli.core.errors import ScopeError
from scopecli.core.files import temporary_name
from scopecli.core.result import FrameResult
from scopecli.writers.base import Clip


def _colour(track_id: int) -> tuple[int, int, int]:
    rng = np.random.default_rng(track_id)
    return tuple(int(v) for v in rng.integers(64, 256, 3))


def annotate(result: FrameResult, names: list[str], size: tuple[int, int] | None = None) -> np.ndarray:
    """Draw tracks (box, id, class), the regions the detector saw, and a key-frame badge, on
    the frame itself or, with `size` (width, height), on a copy scaled to it."""
    image, k = result.image, 1.0
    if size is not None and size != (image.shape[1], image.shape[0]):
        k = size[0] / image.shape[1]
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    scale = max(1, round(image.shape[1] / 1280))
    for x0, y0, x1, y1 in (np.asarray(result.regions, np.float64).reshape(-1, 4) * k).round().astype(int):
        cv2.rectangle(image, (x0, y0), (x1 - 1, y1 - 1), (0, 215, 255), 2 * scale)
    t = result.tracks
    for tid, (x0, y0, x1, y1), cls in zip(t.tracker_id, (t.xyxy * k).astype(int), t.class_id):
        colour = _colour(int(tid))
        cv2.rectangle(image, (x0, y0), (x1, y1), colour, scale)
        label = f"{tid} {names[cls]}" if 0 <= cls < len(names) else str(tid)
        cv2.putText(image, label, (x0, max(10, y0 - 3)), cv2.FONT_HERSHEY_SIMPLEX, 0.35 * scale, colour, scale)
    badge, colour = ("DETECT", (0, 0, 255)) if result.keyframe else ("track", (160, 160, 160))
    cv2.rectangle(image, (0, 0), (150 * scale, 26 * scale), (0, 0, 0), -1)
    cv2.putText(image, f"{badge} {result.index + 1}", (5 * scale, 19 * scale), cv2.FONT_HERSHEY_SIMPLEX,
                0.6 * scale, colour, scale + 1)
    return image


def video_size(width: int, height: int, max_width: int | None) -> tuple[int, int]:
    """The annotated video's size: the frames', or scaled down to `max_width` (even sides, as
    the encoder's 4:2:0 colour needs)."""
    if not max_width or width <= max_width:
        return width, height
    return max_width // 2 * 2, max(2, round(height * max_width / width / 2) * 2)


class VideoEncoderError(ScopeError):
    """The encoder refused these frames (their size): a property of the input, not the disk."""


def mp4_encoder(path: Path, fps: float, width: int, height: int, bitrate: int | None = None) -> cv2.VideoWriter:
    """An MPEG-4 part 2 encoder (every OpenCV build has one); `bitrate` in bit/s caps the size."""
    params = [cv2.VIDEOWRITER_PROP_BITRATE, int(bitrate)] if bitrate else []
    writer = cv2.VideoWriter(str(path), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height), params)
    if not writer.isOpened():
        path.unlink(missing_ok=True)
        raise VideoEncoderError(f"the video encoder cannot take {width}x{height} frames "
                                "(MPEG-4 part 2 takes at most 8191 px a side)")
    return writer


class VideoWriter:
    """Annotated mp4, at most `max_width` wide (None or 0: the frames' size). The encoder reports
    no write errors, so `finish` reads the file back: a video cut short by a full disk has no
    index and does not open."""

    def __init__(self, target: Path, names: list[str], width: int, height: int, fps: float,
                 max_width: int | None = None) -> None:
        self.target, self.names = target, names
        self.temp = temporary_name(target)
        self.frames = 0
        self.size = video_size(width, height, max_width)
        self.writer = mp4_encoder(self.temp, fps, *self.size)

    @classmethod
    def open(cls, target: Path, clip: Clip) -> VideoWriter:
        return cls(target, clip.names, clip.width, clip.height, clip.fps, clip.video_width)

    def write(self, result: FrameResult) -> None:
        self.writer.write(annotate(result, self.names, self.size))
        self.frames += 1

    def finish(self) -> list[tuple[Path, Path]]:
        self.writer.release()
        cap = cv2.VideoCapture(str(self.temp))
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else 0
        cap.release()
        if count != self.frames:
            raise ScopeError(f"{self.target}: cannot write (the encoder stored {count} of {self.frames} frames; "
                             "is the disk full?)")
        return [(self.temp, self.target)]

    def abort(self) -> None:
        self.writer.release()
        self.temp.unlink(missing_ok=True)

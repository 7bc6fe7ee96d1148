"""The annotated video: tracks, the regions the detector saw, and a key-frame badge."""

from __future__ import annotations

import functools
from pathlib import Path

import cv2
import numpy as np

from scopecli.core.errors import ScopeError
from scopecli.core.files import temporary_name
from scopecli.core.result import FrameResult
from scopecli.writers.base import Clip
from scopecli.writers.encoder import Encoding, Mp4Encoder


@functools.lru_cache(maxsize=4096)
def _colour(track_id: int) -> tuple[int, int, int]:
    """A track's colour, the same in every frame and every run. Cached: seeding a generator
    costs 70 us, and the writer thread would hold the interpreter lock for it, per track and
    frame, while the main thread waits for the lock."""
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
    """The annotated video's size: the frames', or scaled down to `max_width`, with even sides
    (the encoders' 4:2:0 colour needs them; an odd side loses one pixel)."""
    if max_width and width > max_width:
        return max_width // 2 * 2, max(2, round(height * max_width / width / 2) * 2)
    return max(2, width // 2 * 2), max(2, height // 2 * 2)


ONE_THREAD_PIXELS = 1920 * 1088


def encoder_threads(size: tuple[int, int]) -> int:
    """x264's threads for the annotated video. Up to 1080p, one: the cores are already busy
    with decoding, the policy and the tracker, and x264's frame threads only take turns with
    them (2 cores, 1080p, 100 vehicles, `scope detect` interleaved: 21.3 fps against 20.0
    with FFmpeg's choice). Larger, FFmpeg's choice (0): one thread encodes a 4K frame
    in about four times as long, and the writer becomes the slowest stage (8.1 fps against 8.3)."""
    return 1 if size[0] * size[1] <= ONE_THREAD_PIXELS else 0


class VideoWriter:
    """Annotated mp4, at most `max_width` wide (None or 0: the frames' size). `finish` reads
    the file back and counts its frames: a video cut short is an error, not a result."""

    def __init__(self, target: Path, names: list[str], width: int, height: int, fps: float,
                 max_width: int | None = None, encoding: Encoding = Encoding()) -> None:
        self.target, self.names = target, names
        self.temp = temporary_name(target)
        self.frames = 0
        self.size = video_size(width, height, max_width)
        self.encoder = Mp4Encoder(self.temp, fps, *self.size, encoding, threads=encoder_threads(self.size))

    @classmethod
    def open(cls, target: Path, clip: Clip) -> VideoWriter:
        return cls(target, clip.names, clip.width, clip.height, clip.fps, clip.video_width, clip.encoding)

    def write(self, result: FrameResult) -> None:
        self.encoder.write(annotate(result, self.names, self.size))
        self.frames += 1

    def finish(self) -> list[tuple[Path, Path]]:
        self.encoder.close()
        cap = cv2.VideoCapture(str(self.temp))
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else 0
        cap.release()
        if count != self.frames:
            raise ScopeError(f"{self.target}: cannot write (the encoder stored {count} of {self.frames} frames; "
                             "is the disk full?)")
        return [(self.temp, self.target)]

    def abort(self) -> None:
        self.encoder.abort()

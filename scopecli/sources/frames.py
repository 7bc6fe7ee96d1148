"""Frame sources: video files and image-sequence folders, read one frame at a time.

Frames stream: nothing holds more than the current frame, so memory does not grow with the
length of a video. Failures name the input and the cause (`ScopeError`); a decode failure
after some frames is raised when it happens, so the caller keeps the frames already done.
"""

from __future__ import annotations

import glob
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import TextIO

import cv2
import numpy as np

from scopecli.core.errors import DecodeError, ScopeError

VIDEO_SUFFIXES = {".mp4", ".avi", ".mov", ".mkv", ".m4v", ".mpg", ".mpeg", ".webm", ".ts"}
IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}
DEFAULT_FPS = 30.0


def as_bgr(frame: np.ndarray) -> np.ndarray:
    """Every stage works on 8-bit BGR: grey and BGRA inputs are converted here, once."""
    if frame.ndim == 2:
        return cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
    if frame.shape[2] == 4:
        return cv2.cvtColor(frame, cv2.COLOR_BGRA2BGR)
    return frame


class FrameSource:
    """Common shape of a source: name, frame size, fps, expected count, and iteration."""

    path: Path
    width: int
    height: int
    fps: float
    count: int | None

    first: int = 0  # the index of the first frame iterated: a part of the source starts later
    stop: int | None = None  # the index iteration stops before (None: the end)

    def part(self, start: int, stop: int | None) -> FrameSource:
        """Iterate frames `start` to `stop` (exclusive, None: the end) only; frame indices stay
        the source's."""
        total = self.count
        if total is not None and start >= total:
            raise ScopeError(f"{self.path}: starts at frame {start}, but it has {total} frames")
        self.first, self.stop = start, stop
        if total is not None:
            self.count = min(total, stop if stop is not None else total) - start
        elif stop is not None:
            self.count = stop - start
        return self

    @property
    def name(self) -> str:
        """What the outputs are named after: the file's stem, or the folder's own name (the
        real one for `.` or `..`)."""
        return source_name(self.path)

    def __iter__(self) -> Iterator[np.ndarray]:
        raise NotImplementedError


class VideoSource(FrameSource):
    def __init__(self, path: Path) -> None:
        self.path = path
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise ScopeError(f"{path}: not a readable video (no decoder could open it)")
        self.width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        self.height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        fps = cap.get(cv2.CAP_PROP_FPS)
        self.fps = fps if 0 < fps < 1000 else DEFAULT_FPS
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        self.count = count if count > 0 else None
        cap.release()
        if self.width <= 0 or self.height <= 0:
            raise ScopeError(f"{path}: not a readable video (no video stream)")

    def __iter__(self) -> Iterator[np.ndarray]:
        cap = cv2.VideoCapture(str(self.path))
        done = 0
        try:
            # a part: decode up to its first frame (grab, without converting) rather than seek,
            # which is not frame-exact on every codec
            reached = all(cap.grab() for _ in range(self.first))  # stops at the first frame that fails
            while reached and (self.stop is None or self.first + done < self.stop):
                ok, frame = cap.read()
                if not ok:
                    break
                done += 1
                yield as_bgr(frame)
        finally:
            cap.release()
        if done == 0:
            raise ScopeError(f"{self.path}: no frames could be decoded" + (f" from frame {self.first}" if self.first else ""))
        if self.count is not None and done < self.count:
            raise DecodeError(f"{self.path}: decoding stopped at frame {self.first + done} of "
                              f"{self.first + self.count} (truncated or corrupt)")


class ImageFolderSource(FrameSource):
    """A folder of frames (VisDrone `sequences/<seq>/0000001.jpg`), in file-name order."""

    def __init__(self, path: Path, fps: float = DEFAULT_FPS) -> None:
        self.path, self.fps = path, fps
        self.files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self.files:
            raise ScopeError(f"{path}: folder holds no images ({', '.join(sorted(IMAGE_SUFFIXES))})")
        first = self._read(self.files[0])
        self.height, self.width = first.shape[:2]
        self.count = len(self.files)

    def _read(self, file: Path) -> np.ndarray:
        image = cv2.imread(str(file), cv2.IMREAD_COLOR)
        if image is None:
            raise ScopeError(f"{file}: not a readable image")
        return image

    def __iter__(self) -> Iterator[np.ndarray]:
        for file in self.files[self.first:self.stop]:
            try:
                image = self._read(file)
            except ScopeError as exc:
                raise DecodeError(str(exc)) from None
            if image.shape[:2] != (self.height, self.width):
                h, w = image.shape[:2]
                raise DecodeError(
                    f"{file}: frame is {w}x{h} but the sequence started at {self.width}x{self.height}"
                )
            yield image


def frame_span(fps: float, start: float = 0.0, end: float | None = None,
               max_frames: int | None = None) -> tuple[int, int | None]:
    """`--start`/`--end` seconds and `--max-frames` as the first frame and the frame to stop
    before (None: the end)."""
    first = round(start * fps)
    stop = round(end * fps) if end is not None else None
    if max_frames is not None:
        stop = first + max_frames if stop is None else min(stop, first + max_frames)
    if stop is not None and stop <= first:
        raise ScopeError(f"--start {start:g} s to --end {end:g} s holds no frame at {fps:g} fps")
    return first, stop


def source_name(path: Path) -> str:
    if path.is_dir():
        return path.resolve().name or "frames"  # the root folder has no name
    return path.stem


def open_source(path: str | Path, fps: float | None = None) -> FrameSource:
    path = Path(path)
    if not path.exists():
        raise ScopeError(f"{path}: no such file or folder")
    if path.is_dir():
        return ImageFolderSource(path, fps or DEFAULT_FPS)
    source = VideoSource(path)
    if fps:
        source.fps = fps
    return source


def expand_inputs(args: list[str], stdin: TextIO | None = None) -> list[str]:
    """Command-line inputs to paths: `-` reads one path per line from stdin, globs expand
    (sorted); anything else passes through, so a missing file fails as its own input."""
    stdin = stdin or sys.stdin
    paths: list[str] = []
    for arg in args:
        if arg == "-":
            paths.extend(line.strip() for line in stdin if line.strip())
        elif glob.has_magic(arg):
            matches = sorted(glob.glob(arg, recursive=True))
            paths.extend(matches or [arg])
        else:
            paths.append(arg)
    return paths

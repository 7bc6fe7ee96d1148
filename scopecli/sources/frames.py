"""Frame sources: video files, image-sequence folders, network streams and cameras, read one
frame at a time.

Frames stream: nothing holds more than the current frame, so memory does not grow with the
length of a video. Failures name the input and the cause (`ScopeError`); a decode failure
after some frames is raised when it happens, so the caller keeps the frames already done.
A live source (a stream or camera with no frame count) runs until it ends, the caller calls
`end()` (Ctrl-C), or its connection is lost for good (`reconnect` tries, then `DecodeError`).
"""

from __future__ import annotations

import contextlib
import glob
import itertools
import logging
import re
import sys
import time
from collections.abc import Iterable, Iterator, Sized
from pathlib import Path
from typing import TextIO

import av
import cv2
import numpy as np

from scopecli.core.errors import DecodeError, ScopeError
from scopecli.sources.palettes import AUTO, NONE, check, guess, reader

VIDEO_SUFFIXES = {".mp4", ".avi", ".mov", ".mkv", ".m4v", ".mpg", ".mpeg", ".webm", ".ts"}
IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}
DEFAULT_FPS = 30.0
# a grey frame of more than 8 bits: these percentiles become these 8-bit levels (`to_8bit`),
# those of the HIT-UAV thermal frames the shipped detector was trained on (medians per frame)
STRETCH, LEVELS = (1.0, 99.0), (43.0, 196.5)
# what FFmpeg opens as a network input; "camera:N" is an OpenCV camera
STREAM_SCHEMES = ("rtsp", "rtsps", "rtmp", "rtmps", "http", "https", "udp", "tcp", "srt", "rtp")
STREAM_TIMEOUT = 10.0  # seconds to connect, and to wait for data, before a stream counts as lost
# a display rotation, degrees counter-clockwise, as OpenCV turns a frame by it
TURNS = {90: cv2.ROTATE_90_COUNTERCLOCKWISE, 180: cv2.ROTATE_180, 270: cv2.ROTATE_90_CLOCKWISE}
RECONNECT_WAIT = 1.0  # seconds before the first reconnect; doubles with each try, up to 8 s

log = logging.getLogger("scope")


def as_bgr(frame: np.ndarray) -> np.ndarray:
    """Every stage works on 8-bit BGR: grey and BGRA inputs are converted here, once."""
    if frame.ndim == 2:
        return cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
    if frame.shape[2] == 4:
        return cv2.cvtColor(frame, cv2.COLOR_BGRA2BGR)
    return frame


def to_8bit(image: np.ndarray, stretch: tuple[float, float] = STRETCH,
            levels: tuple[float, float] = LEVELS) -> np.ndarray:
    """A grey frame of more than 8 bits (a radiometric thermal camera's 16-bit counts, or its
    temperatures as float) to 8 bits, the way the camera's gain makes its own 8-bit video: the
    frame's `stretch` percentiles become `levels`, linearly, frame by frame. Cut to its top
    byte instead (OpenCV's 16 to 8 bit read), a scene spanning a few hundred counts of the
    16-bit range is one flat grey, and the detector finds nothing in it."""
    values = image[::4, ::4].astype(np.float32)  # a sample is enough for percentiles
    values = values[np.isfinite(values)]
    lo, hi = np.percentile(values, stretch) if values.size else (0.0, 1.0)
    scale = (levels[1] - levels[0]) / max(float(hi - lo), 1e-6)
    out = (image.astype(np.float32) - lo) * scale + levels[0] + 0.5
    return np.clip(np.nan_to_num(out), 0, 255).astype(np.uint8)


def read_image(file: Path) -> np.ndarray:
    """An image file as 8-bit BGR, the way every stage reads frames. Grey frames of more than
    8 bits go through `to_8bit`; 16-bit colour (full-range linear) keeps its top byte."""
    image = cv2.imread(str(file), cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR)
    if image is None or image.size == 0:
        raise ScopeError(f"{file}: not a readable image")
    if image.dtype != np.uint8:
        image = (image >> 8).astype(np.uint8) if image.ndim == 3 and image.dtype == np.uint16 else to_8bit(image)
    return as_bgr(image)


def display_rotation(container: av.container.InputContainer) -> int:
    """Degrees counter-clockwise that players turn a video's frames by (its display matrix: a
    phone or a gimbal camera held on its side), 0, 90, 180 or 270, read off its first frame.
    `VideoSource` reads the frames turned so, as players and FFmpeg show them, and so are the
    boxes written; mirrors are not applied."""
    try:
        first = next(container.decode(container.streams.video[0]), None)
    except av.error.FFmpegError:
        first = None  # a first frame that fails to decode fails the first pass, with its own message
    return round(getattr(first, "rotation", 0) / 90) % 4 * 90  # no first frame, or a PyAV without it: 0


def is_stream(text: str) -> bool:
    """A network URL (`rtsp://...`) or a camera (`camera:0`), as opposed to a path."""
    scheme = re.match(r"^([a-z][a-z0-9+.-]*):", text.lower())
    return bool(scheme) and (scheme.group(1) in STREAM_SCHEMES and "://" in text or camera_index(text) is not None)


def camera_index(text: str) -> int | None:
    found = re.fullmatch(r"camera:(\d+)", text)
    return int(found.group(1)) if found else None


_TOLD: set[str] = set()  # inputs whose palette a log line has named (`scope eval` reads each once a policy)


class FrameSource:
    """Common shape of a source: name, frame size, fps, expected count, and iteration."""

    path: Path | str  # a path, or a stream's URL or camera:N
    width: int
    height: int
    fps: float
    count: int | None
    live: bool = False  # no end of its own: Ctrl-C ends it with its outputs kept
    ended: bool = False

    first: int = 0  # the index of the first frame iterated: a part of the source starts later
    stop: int | None = None  # the index iteration stops before (None: the end)
    palette: str = NONE  # the thermal palette the frames were recorded in (`palettes.NAMES`), or auto
    read_as: str = NONE  # the palette they are read as: auto's guess once the first frame is read
    rotation: int = 0  # degrees counter-clockwise the frames are turned by as read (a video's display matrix)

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

    def end(self) -> None:
        """Stop after the frame being read (a live source's normal end: Ctrl-C, SIGTERM)."""
        self.ended = True

    def close(self) -> None:
        """Let go of what opening it holds, for a source read for its size and count only."""

    def __iter__(self) -> Iterator[np.ndarray]:
        """The frames, as 8-bit BGR; those of a thermal palette other than white-hot are read
        back as white-hot grey (`palettes`)."""
        return self._read(self._frames())

    def _read(self, frames: Iterator[np.ndarray]) -> Iterator[np.ndarray]:
        """`frames` through the palette's reading. The first frame's look decides it under
        auto; without a palette, a first frame that looks like one is named in a warning."""
        read, self.read_as = reader(self.palette), self.palette if self.palette != AUTO else NONE
        with contextlib.closing(frames):  # closed with this one: a decoder is let go at once
            for i, frame in enumerate(frames):
                if i == 0 and read is None and (looks := guess(frame)) is not None:
                    if self.palette == AUTO:
                        read, self.read_as = reader(looks), looks
                    if str(self.path) not in _TOLD:
                        _TOLD.add(str(self.path))
                        if self.palette == AUTO:
                            log.info(f"{self.path}: read as {looks} (--palette auto)")
                        else:
                            log.warning(f"{self.path}: its frames look like a thermal camera's {looks} palette; "
                                        f"--palette {looks} reads them as the white-hot grey the detector knows")
                yield frame if read is None else as_bgr(read(frame))

    def _frames(self) -> Iterator[np.ndarray]:
        raise NotImplementedError


class VideoSource(FrameSource):
    """A video file or network stream through PyAV's FFmpeg, which decodes as fast as OpenCV's
    or faster (`benchmarks/bench_video.py`), frame for frame the same frames, and opens every
    URL FFmpeg does.

    A stream that fails or ends early is opened again, up to `reconnect` times in a row (a
    connection that gives frames again starts the count afresh, so a long live stream that
    drops now and then goes on): a file served over the network resumes at the frame it
    stopped at; a live stream (no frame count) at what it sends now, its frame numbers going
    on from the last one. A frame of another size than the first ends the input there
    (`DecodeError`: the frames before it are kept), as an image folder's does."""

    def __init__(self, path: Path | str, reconnect: int = 0) -> None:
        self.path, self.reconnect = path, reconnect
        self.network = isinstance(path, str) and is_stream(path)
        try:
            container = self._open()
        except (av.error.FFmpegError, UnicodeDecodeError) as exc:
            why = f"cannot connect: {exc}" if self.network else "no decoder could open it"
            raise ScopeError(f"{path}: not a readable {'stream' if self.network else 'video'} ({why})") from None
        if not container.streams.video:
            container.close()
            raise ScopeError(f"{path}: not a readable video (no video stream)")
        stream = container.streams.video[0]
        self.width, self.height = stream.codec_context.width, stream.codec_context.height
        rate = stream.average_rate or stream.guessed_rate
        self.fps = float(rate) if rate and 0 < rate < 1000 else DEFAULT_FPS
        self.count = stream.frames or None
        if self.width <= 0 or self.height <= 0:  # a stream FFmpeg found but could not decode a frame of
            container.close()
            served = " (served over HTTP, an mp4 needs its index first, +faststart, or range requests)" if self.network else ""
            raise ScopeError(f"{path}: not a readable video (no decodable video stream{served})")
        self.live = self.network and self.count is None
        self.opened: av.container.InputContainer | None = None
        if self.network:
            self.opened = container  # the first pass reads it: one connection, not two
        else:
            self.rotation = display_rotation(container)
            container.close()  # the first pass opens the file again, at its first frame
        if self.rotation in (90, 270):
            self.width, self.height = self.height, self.width

    def close(self) -> None:
        if self.opened is not None:
            self.opened.close()
            self.opened = None

    def _open(self) -> av.container.InputContainer:
        if not self.network:
            return av.open(str(self.path))
        return av.open(str(self.path), timeout=(STREAM_TIMEOUT, STREAM_TIMEOUT))  # RTSP: UDP, else TCP

    def _decode(self, skip: int) -> Iterator[np.ndarray]:
        """Frames from a fresh connection, the first `skip` decoded but not converted: a part
        starts by decoding up to its first frame rather than seeking, which is not frame-exact
        on every codec."""
        container, self.opened = self.opened or self._open(), None
        with container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"  # decode on every core, frames still in order
            # grey of more than 8 bits (FFV1 or raw gray16 from a thermal camera): its top byte
            # is one flat grey, so it is stretched as a deep image file is (`to_8bit`)
            pixels = stream.codec_context.pix_fmt or ""
            deep = pixels.startswith("gray") and pixels != "gray"
            turn = TURNS.get(self.rotation)
            for i, frame in enumerate(container.decode(stream)):
                if i >= skip:
                    image = as_bgr(to_8bit(frame.to_ndarray(format="gray16le"))) if deep else frame.to_ndarray(format="bgr24")
                    yield image if turn is None else cv2.rotate(image, turn)

    def _frames(self) -> Iterator[np.ndarray]:
        done, dropped, tries = 0, 0, 0  # frames given, frames a live part dropped, reconnects in a row
        while True:
            error = ""
            try:
                for frame in self._decode(0 if self.live else self.first + done):
                    if self.live and dropped < self.first:  # a live part drops its first seconds as they come
                        dropped += 1
                        continue
                    if self.ended or (self.stop is not None and self.first + done >= self.stop):
                        return
                    if frame.shape[:2] != (self.height, self.width):  # joined parts, a stream that rescaled
                        h, w = frame.shape[:2]
                        raise DecodeError(f"{self.path}: the frame size changes at frame {self.first + done + 1} "
                                          f"({w}x{h}, before it {self.width}x{self.height})")
                    done, tries = done + 1, 0  # a frame came: the connection works again
                    yield frame
                if self.count is None or done >= self.count:
                    break  # the end of the video or stream
                error = "the stream ended early"
            except av.error.FFmpegError as exc:
                error = str(exc)  # a corrupt packet or a lost connection: the frames before it stand
            if not self.network or tries >= self.reconnect or self.ended:
                break
            tries += 1
            wait = min(RECONNECT_WAIT * 2 ** (tries - 1), 8.0)
            log.warning(f"{self.path}: lost at frame {self.first + done} ({error}); reconnecting in {wait:g} s "
                        f"({tries} of {self.reconnect})")
            time.sleep(wait)
        if done == 0:
            raise ScopeError(f"{self.path}: no frames could be decoded" + (f" from frame {self.first}" if self.first else ""))
        if error and not self.ended:
            of = f" of {self.first + self.count}" if self.count is not None else ""
            why = f"connection lost: {error}" if self.network else "truncated or corrupt"
            tried = f"; {self.reconnect} reconnects failed" if self.network and self.reconnect else ""
            raise DecodeError(f"{self.path}: decoding stopped at frame {self.first + done}{of} ({why}{tried})")


class CameraSource(FrameSource):
    """A camera by index (`camera:0`), through OpenCV's capture backends (V4L2, AVFoundation,
    Media Foundation): live, until Ctrl-C."""

    live = True

    def __init__(self, index: int, fps: float | None = None) -> None:
        self.path, self.index = f"camera:{index}", index
        cap = cv2.VideoCapture(index)
        try:
            if not cap.isOpened():
                raise ScopeError(f"{self.path}: cannot open camera {index} (no such device, or it is in use)")
            self.width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
            self.height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
            rate = cap.get(cv2.CAP_PROP_FPS)
            self.fps = fps or (rate if 0 < rate < 1000 else DEFAULT_FPS)
            self.count = None
        finally:
            cap.release()

    def _frames(self) -> Iterator[np.ndarray]:
        cap = cv2.VideoCapture(self.index)
        done = 0
        try:
            while not self.ended and (self.stop is None or done < self.stop):
                ok, frame = cap.read()
                if not ok:
                    break
                done += 1
                if done > self.first:
                    yield as_bgr(frame)
        finally:
            cap.release()
        if done <= self.first:
            raise ScopeError(f"{self.path}: the camera gave no frames")
        if not self.ended and (self.stop is None or done < self.stop):
            raise DecodeError(f"{self.path}: the camera stopped at frame {done}")


class ImageFolderSource(FrameSource):
    """A folder of frames (VisDrone `sequences/<seq>/0000001.jpg`), in file-name order, or one
    image file: a still is a sequence of one frame."""

    def __init__(self, path: Path, fps: float = DEFAULT_FPS) -> None:
        self.path, self.fps = path, fps
        self.files = [path] if path.is_file() else sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self.files:
            raise ScopeError(f"{path}: folder holds no images ({', '.join(sorted(IMAGE_SUFFIXES))})")
        first = read_image(self.files[0])
        self.height, self.width = first.shape[:2]
        self.count = len(self.files)

    def _frames(self) -> Iterator[np.ndarray]:
        for file in self.files[self.first:self.stop]:
            try:
                image = read_image(file)
            except ScopeError as exc:
                raise DecodeError(str(exc)) from None
            if image.shape[:2] != (self.height, self.width):
                h, w = image.shape[:2]
                raise DecodeError(
                    f"{file}: frame is {w}x{h} but the sequence started at {self.width}x{self.height}"
                )
            yield image


class ArraySource(FrameSource):
    """Frames a caller already has (its own capture, a simulator): an iterable of 8-bit BGR
    arrays, H x W x 3, all of the first one's size. Anything else is refused at that frame
    with what it is, rather than converted by a guess (a grey or float frame could be meant
    many ways)."""

    path = "frames"

    def __init__(self, frames: Iterable[np.ndarray], fps: float | None = None) -> None:
        self.frames = iter(frames)
        self.fps = float(fps) if fps else DEFAULT_FPS
        self.count = len(frames) if isinstance(frames, Sized) else None
        try:
            self.head = self._check(next(self.frames), 0)
        except StopIteration:
            raise ScopeError("frames: the iterable gave no frames") from None
        self.height, self.width = self.head.shape[:2]

    def _check(self, frame: object, index: int) -> np.ndarray:
        if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
            what = (f"a {frame.dtype} array of shape {frame.shape}" if isinstance(frame, np.ndarray)
                    else f"a {type(frame).__name__}")
            raise ScopeError(f"frames: frame {index + 1} is {what}; each frame must be a uint8 BGR array, H x W x 3")
        if index and frame.shape[:2] != (self.height, self.width):
            h, w = frame.shape[:2]
            raise ScopeError(f"frames: frame {index + 1} is {w}x{h}, the first was {self.width}x{self.height}")
        return frame

    def _frames(self) -> Iterator[np.ndarray]:
        frames = itertools.chain([self.head], self.frames)
        for index, frame in enumerate(frames):
            if self.stop is not None and index >= self.stop:
                return
            frame = self._check(frame, index) if index else frame  # the first was checked on opening
            if index >= self.first:
                yield frame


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


def source_name(path: Path | str) -> str:
    """What an input's outputs are named after: a file's stem, a folder's own name (the real
    one for `.` or `..`), a stream URL's last path part (else its host), `camera0`."""
    if isinstance(path, str) and is_stream(path):
        if (index := camera_index(path)) is not None:
            return f"camera{index}"
        rest = path.split("://", 1)[1].split("?", 1)[0].rstrip("/")
        host, _, where = rest.partition("/")
        name = Path(where.rsplit("/", 1)[-1]).stem if where else host.rsplit("@", 1)[-1]
        return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "stream"
    path = Path(path)
    if path.is_dir():
        return path.resolve().name or "frames"  # the root folder has no name
    return path.stem


def open_source(path: str | Path, fps: float | None = None, reconnect: int = 0, palette: str = NONE) -> FrameSource:
    """The source for an input: `camera:N`, a stream URL, a folder of frames, an image, or a
    video; its frames read as recorded in `palette`."""
    check(palette)  # an unknown palette fails before the input is opened
    source = _open(path, fps, reconnect)
    source.palette = palette
    return source


def _open(path: str | Path, fps: float | None, reconnect: int) -> FrameSource:
    if isinstance(path, str) and (index := camera_index(path)) is not None:
        return CameraSource(index, fps)
    if isinstance(path, str) and is_stream(path):
        source: FrameSource = VideoSource(path, reconnect)
        if fps:
            source.fps = fps
        return source
    path = Path(path)
    if not path.exists():
        raise ScopeError(f"{path}: no such file or folder")
    if path.is_dir() or path.suffix.lower() in IMAGE_SUFFIXES:
        return ImageFolderSource(path, fps or DEFAULT_FPS)
    source = VideoSource(path)
    if fps:
        source.fps = fps
    return source


def expand_inputs(args: list[str], stdin: TextIO | None = None) -> list[str]:
    """Command-line inputs to paths: `-` reads one path per line from stdin (blank lines and
    lines starting with `#` skipped, as in a list file with comments; `./#name` reads a file
    whose name starts with `#`), globs expand (sorted); anything else (a URL, camera:N)
    passes through, so a missing file fails as its own input."""
    stdin = stdin or sys.stdin
    paths: list[str] = []
    for arg in args:
        if arg == "-":
            paths.extend(line.strip() for line in stdin if line.strip() and not line.strip().startswith("#"))
        elif glob.has_magic(arg) and not is_stream(arg):  # a URL's "?" starts its query
            matches = sorted(glob.glob(arg, recursive=True))
            paths.extend(matches or [arg])
        else:
            paths.append(arg)
    return paths

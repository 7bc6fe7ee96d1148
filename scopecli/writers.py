"""Writers: each turns the stream of per-frame tracks into one output file.

Every writer appends as frames arrive (memory stays flat however long the video) into a
hidden temporary file beside its target. Committing is two steps, so that one input's files
appear together or not at all: `finish()` completes every temporary file (this is where a
full disk shows), then `publish()` renames them all into place. `abort()` removes them.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import queue
import threading
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Iterator
from typing import IO, Protocol

import cv2
import numpy as np

from scopecli.detections import Detections
from scopecli.errors import ScopeError
from scopecli.tiles import Rect

log = logging.getLogger("scope")

# VisDrone-VID object categories, for writing results under the toolkit's ids.
VISDRONE_CATEGORIES = {
    "pedestrian": 1, "person": 1, "people": 2, "bicycle": 3, "car": 4, "van": 5, "minibus": 5,
    "truck": 6, "tricycle": 7, "awning-tricycle": 8, "bus": 9, "motor": 10, "motorbike": 10,
    "motorcycle": 10,
}
VISDRONE_OTHERS = 11


@dataclass
class FrameResult:
    """What the pipeline knows after one frame: the tracks and where the detector looked."""

    index: int  # 0-based source frame
    image: np.ndarray
    tracks: Detections
    regions: list[Rect] = field(default_factory=list)

    @property
    def keyframe(self) -> bool:
        return bool(self.regions)


class Writer(Protocol):
    target: Path

    def write(self, result: FrameResult) -> None: ...

    def finish(self) -> list[tuple[Path, Path]]:
        """Complete the temporary file(s); (temporary, target) pairs ready to rename."""

    def abort(self) -> None: ...


PARTIAL = ".partial-"  # marks a temporary file; the pid after it says whose


def temporary_name(target: Path) -> Path:
    """Hidden, beside the target (so the final rename is atomic), same suffix (encoders pick
    the container by it), with the writing process's id (so stale ones can be swept)."""
    return target.with_name(f".{target.stem}{PARTIAL}{os.getpid()}{target.suffix}")


def publish(pairs: list[tuple[Path, Path]]) -> None:
    for temp, target in pairs:
        os.replace(temp, target)


def cannot_write(target: Path, exc: BaseException) -> ScopeError:
    """A writer's OS error as the one line the user sees (the disk-full case among them)."""
    cause = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
    return ScopeError(f"{target}: cannot write ({cause})")


@contextlib.contextmanager
def _naming(target: Path) -> Iterator[None]:
    try:
        yield
    except OSError as exc:
        raise cannot_write(target, exc) from None


class AtomicFile:
    """A file written under a temporary name in the target's folder, renamed on commit."""

    def __init__(self, target: Path, mode: str = "w") -> None:
        self.target = target
        self.temp = temporary_name(target)
        self.handle: IO = open(self.temp, mode)

    def finish(self) -> list[tuple[Path, Path]]:
        self.handle.close()  # flushes: a full disk raises here at the latest
        return [(self.temp, self.target)]

    def commit(self) -> None:
        publish(self.finish())

    def abort(self) -> None:
        try:
            self.handle.close()
        except OSError:
            pass  # the flush of a file being thrown away may fail on a full disk
        self.temp.unlink(missing_ok=True)


def write_atomic(target: Path, text: str) -> None:
    f = AtomicFile(target)
    try:
        f.handle.write(text)
        f.commit()
    except BaseException:
        f.abort()
        raise


class _LineWriter:
    """Shared base of the text formats: one line per track per frame."""

    def __init__(self, target: Path) -> None:
        self.file = AtomicFile(target)

    @property
    def target(self) -> Path:
        return self.file.target

    def finish(self) -> list[tuple[Path, Path]]:
        return self.file.finish()

    def abort(self) -> None:
        self.file.abort()


def _xywh(xyxy: np.ndarray) -> np.ndarray:
    return np.concatenate([xyxy[:, :2], xyxy[:, 2:] - xyxy[:, :2]], 1)


class MotWriter(_LineWriter):
    """MOTChallenge: frame,id,left,top,width,height,conf,-1,-1,-1 (frames 1-based)."""

    def write(self, result: FrameResult) -> None:
        t = result.tracks
        for tid, (x, y, w, h), conf in zip(t.tracker_id, _xywh(t.xyxy), t.confidence):
            self.file.handle.write(f"{result.index + 1},{tid},{x:.2f},{y:.2f},{w:.2f},{h:.2f},{conf:.4f},-1,-1,-1\n")


class VisDroneWriter(_LineWriter):
    """VisDrone-VID results: frame,id,left,top,width,height,score,category,-1,-1; each
    frame's rows sorted by score, as the toolkit's evaluation expects."""

    def __init__(self, target: Path, names: list[str]) -> None:
        super().__init__(target)
        self.category = np.array([VISDRONE_CATEGORIES.get(n.lower(), VISDRONE_OTHERS) for n in names] or [0])

    def write(self, result: FrameResult) -> None:
        t = result.tracks
        order = np.argsort(-t.confidence, kind="stable")
        xywh = _xywh(t.xyxy)
        for i in order:
            x, y, w, h = xywh[i]
            self.file.handle.write(
                f"{result.index + 1},{t.tracker_id[i]},{x:.2f},{y:.2f},{w:.2f},{h:.2f},"
                f"{t.confidence[i]:.4f},{self.category[t.class_id[i]]},-1,-1\n"
            )


class CocoWriter:
    """A COCO dataset: one image per frame, the tracks as annotations in results form
    (`score`, `track_id`), so `COCO(path)` loads it and `loadRes(d["annotations"])` scores it.

    Images and annotations stream into two temporary parts, joined by `finish`.
    """

    def __init__(self, target: Path, names: list[str], width: int, height: int, video: str) -> None:
        self.target, self.names, self.size, self.video = target, names, (width, height), video
        self.images = AtomicFile(target.with_name(target.name + ".images"))
        self.annotations = AtomicFile(target.with_name(target.name + ".annotations"))
        self.joined: AtomicFile | None = None
        self.next_id = 1

    def write(self, result: FrameResult) -> None:
        image_id = result.index + 1
        sep = "," if image_id > 1 else ""
        self.images.handle.write(sep + json.dumps({
            "id": image_id, "file_name": f"{self.video}/{image_id:07d}.jpg",
            "width": self.size[0], "height": self.size[1], "frame_index": result.index,
        }))
        t = result.tracks
        for tid, (x, y, w, h), conf, cls in zip(t.tracker_id, _xywh(t.xyxy), t.confidence, t.class_id):
            self.annotations.handle.write(("," if self.next_id > 1 else "") + json.dumps({
                "id": self.next_id, "image_id": image_id, "category_id": int(cls) + 1,
                "bbox": [round(float(v), 2) for v in (x, y, w, h)], "area": round(float(w * h), 2),
                "iscrowd": 0, "score": round(float(conf), 4), "track_id": int(tid),
            }))
            self.next_id += 1

    def finish(self) -> list[tuple[Path, Path]]:
        self.joined = out = AtomicFile(self.target)
        try:
            for part in (self.images, self.annotations):
                part.handle.close()
            categories = [{"id": i + 1, "name": n} for i, n in enumerate(self.names)]
            out.handle.write('{"info": {"description": "scope detect results", "video": %s}, "images": ['
                             % json.dumps(self.video))
            _append(out.handle, self.images.temp)
            out.handle.write('], "annotations": [')
            _append(out.handle, self.annotations.temp)
            out.handle.write('], "categories": %s}\n' % json.dumps(categories))
            pairs = out.finish()
        finally:
            self.images.abort()
            self.annotations.abort()
        return pairs

    def abort(self) -> None:
        for part in (self.images, self.annotations, self.joined):
            if part is not None:
                part.abort()


def _append(dst: IO, src: Path) -> None:
    with open(src) as f:
        while chunk := f.read(1 << 20):
            dst.write(chunk)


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


class BackgroundWriters:
    """Runs writers on one thread, so encoding and formatting overlap with detection and
    tracking (OpenCV and numpy release the GIL). The queue is short: a slow writer holds the
    pipeline back rather than filling memory. A writer's error surfaces on the next `write`
    or on `commit`, as one line naming its file.

    `commit` is all or nothing: every writer finishes, then `extra` text files (the summary)
    are written, then all are renamed into place, the files in `extra` last. A failure before
    the renames removes every temporary file and leaves the folder as it was."""

    def __init__(self, writers: list[Writer], depth: int = 4) -> None:
        self.writers = writers
        self.queue: queue.Queue[FrameResult | None] = queue.Queue(maxsize=depth)
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True, name="scope-writers")
        self.thread.start()

    def _run(self) -> None:
        while (item := self.queue.get()) is not None:
            if self.error is None:
                for writer in self.writers:
                    try:
                        writer.write(item)
                    except OSError as exc:
                        self.error = cannot_write(writer.target, exc)
                        break
                    except BaseException as exc:
                        self.error = exc
                        break

    def write(self, result: FrameResult) -> None:
        if self.error is not None:
            raise self.error
        self.queue.put(result)

    def _drain(self) -> None:
        if self.thread.is_alive():
            self.queue.put(None)
            self.thread.join()

    def commit(self, extra: dict[Path, str] | None = None) -> None:
        self._drain()
        files: list = list(self.writers)
        pairs: list[tuple[Path, Path]] = []
        try:
            if self.error is not None:
                raise self.error
            for writer in self.writers:
                with _naming(writer.target):
                    pairs += writer.finish()
            for target, text in (extra or {}).items():
                with _naming(target):
                    files.append(AtomicFile(target))
                    files[-1].handle.write(text)
                    pairs += files[-1].finish()
        except BaseException:
            for file in files:  # abort also removes what finish completed
                file.abort()
            raise
        publish(pairs)

    def abort(self) -> None:
        self._drain()
        for writer in self.writers:
            writer.abort()


OUTPUT_SUFFIXES = {"mot": ".mot.txt", "visdrone": ".visdrone.txt", "coco": ".coco.json", "video": ".mp4",
                   "summary": ".summary.json"}


def open_writers(targets: dict[str, Path], names: list[str], name: str, width: int, height: int,
                 fps: float, video_width: int | None = None) -> BackgroundWriters:
    """The per-frame writers for these targets, on a background thread (the summary is
    written once, at the end, by the caller); the video at most `video_width` wide. Where the video encoder cannot take these
    frames (MPEG-4 part 2 stops below 8192 px a side), the video is left out with a warning
    and the box files are still written; `targets` loses its "video" entry then."""
    makers = {
        "mot": lambda p: MotWriter(p),
        "visdrone": lambda p: VisDroneWriter(p, names),
        "coco": lambda p: CocoWriter(p, names, width, height, name),
        "video": lambda p: VideoWriter(p, names, width, height, fps, video_width),
    }
    writers: list[Writer] = []
    try:
        for key, path in list(targets.items()):
            if key not in makers:
                continue
            try:
                writers.append(makers[key](path))
            except VideoEncoderError as exc:
                log.warning(f"{name}: {exc}; writing no video, the box files still")
                del targets[key]
    except BaseException:
        for writer in writers:
            writer.abort()
        raise
    return BackgroundWriters(writers)

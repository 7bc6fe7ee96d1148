"""The per-frame loop: frame -> observation -> policy -> crops -> detector -> tracker -> writers.

`run` knows nothing about files or the command line; it takes the stages as objects and
returns what happened (frames, detector calls, time per stage).
"""

from __future__ import annotations

import contextlib
import os
import queue
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import TypeVar

import numpy as np

from scopecli.core import boxes
from scopecli.core.defaults import DETECTOR_INPUT, OBS_SIZE
from scopecli.core.detections import Detections
from scopecli.core.errors import ScopeError
from scopecli.core.grid import FULL_FRAME, Rect, TileGrid, grid_for, region
from scopecli.core.result import FrameResult
from scopecli.policies import observation
from scopecli.policies.base import Policy
from scopecli.tracking.tracker import Tracker
from scopecli.writers.base import Writer

STAGES = ("decode", "observe", "policy", "detect", "track", "write")
# The flow thread takes the next frame's optical flow off the main thread, which pays where it
# has a core of its own. On two cores the decode and writer threads already hold the second:
# the flow thread then only takes turns with them, and the hand-offs cost. Measured there
# (benchmarks/bench_detect.py; README, Speed), without it `scope detect` ran 1.03-1.10 times as
# fast at 1080p with the video and 0.92-1.07 at 4K, three runs beside the version with it; the
# pipeline in-process 1.10-1.18 and 1.01-1.08. Four threads: four cores.
FLOW_THREAD_CORES = 4
Detector = Callable[[list[np.ndarray]], list[Detections]]
T = TypeVar("T")


@dataclass
class GridSpec:
    """The zoom grid of a run. rows = cols = 0 (`--grid auto`): sized per input from its frame
    and the detector's input (`core.grid.grid_for`)."""

    rows: int = 0
    cols: int = 0
    overlap: float = 0.0
    tile: tuple[int, int] = DETECTOR_INPUT  # the detector's tile, width x height (`OnnxDetector.tile`)
    min_tile: int = 32  # tiles smaller than this (px) are refused: nothing to zoom into

    @property
    def label(self) -> str:
        return f"{self.rows}x{self.cols}" if self.rows else "auto"

    def build(self, width: int, height: int, name: str, check: bool = True) -> TileGrid:
        """The grid for this frame size; with `check`, refuse tiles too small to zoom into."""
        rows, cols = (self.rows, self.cols) if self.rows else grid_for(width, height, self.tile)
        grid = TileGrid(width, height, rows, cols, self.overlap)
        tw, th = grid.tile_size
        if check and min(tw, th) < self.min_tile:
            coarser = "a coarser --grid or " if rows * cols > 1 else ""  # one tile is as coarse as a grid gets
            raise ScopeError(
                f"{name}: frames of {width}x{height} give {tw}x{th} tiles on a {rows}x{cols} grid, "
                f"smaller than {self.min_tile} px; use {coarser}--policy full-frame"
            )
        return grid


@dataclass
class RunStats:
    frames: int = 0
    keyframes: int = 0
    detector_calls: int = 0  # images (tiles or whole frames) sent to the detector
    detector_pixels: int = 0  # full-resolution pixels those images covered
    cuts: int = 0  # frames that did not follow the one before (`Tracker.cut`): each seen whole, outside a budget
    seconds: dict[str, float] = field(default_factory=lambda: dict.fromkeys(STAGES, 0.0))
    wall: float = 0.0
    grid: str = ""  # rows x cols the run zoomed on
    fallback: str = ""  # the fixed schedule that ran instead of a learned policy, if one did

    def add(self, other: RunStats) -> None:
        """Accumulate another run's counts (several sequences scored as one)."""
        for key in ("frames", "keyframes", "detector_calls", "detector_pixels", "cuts", "wall"):
            setattr(self, key, getattr(self, key) + getattr(other, key))
        for stage, seconds in other.seconds.items():
            self.seconds[stage] += seconds
        self.fallback = self.fallback or other.fallback  # it ran in the policy's place on some of them

    def summary(self) -> dict[str, object]:
        n = max(self.frames, 1)
        return {
            "frames": self.frames,
            **({"grid": self.grid} if self.grid else {}),
            **({"fallback": self.fallback} if self.fallback else {}),
            "keyframe_ratio": round(self.keyframes / n, 4),
            "detector_calls": self.detector_calls,
            "detector_calls_per_frame": round(self.detector_calls / n, 4),
            "megapixels_per_frame": round(self.detector_pixels / n / 1e6, 4),
            "cuts": self.cuts,
            "ms_per_frame": {k: round(v / n * 1000, 3) for k, v in self.seconds.items()},
            "fps": round(self.frames / self.wall, 2) if self.wall else 0.0,
        }


def detect_regions(frame: np.ndarray, rects: Sequence[Rect], detector: Detector, merge_ios: float = 0.5,
                   nms_iou: float = 0.5) -> Detections:
    """Run the detector on full-resolution crops and return boxes in frame pixels.

    With several crops, an object seen whole by two overlapping tiles is kept once (NMS),
    and objects cut by tile borders are rejoined (SAHI-style greedy merging on intersection
    over the smaller box). Only boxes scoring at least the detector's calibrated threshold
    (`calibrated_conf`, where it has one) merge; fainter ones, kept under a lower `--conf`
    or for a precision-recall curve, stay as they are: merged, the many faint boxes along a
    tile border would each stretch the vehicle box they touch to their union (AP@0.5 of
    held-out frames turned by 30 degrees: 0.52 merging all, 0.94 merging the calibrated).
    """
    crops = [frame[y0:y1, x0:x1] for x0, y0, x1, y1 in rects]
    found = [d.shifted(r[0], r[1]) for d, r in zip(detector(crops), rects)]
    if len(rects) == 1:
        return found[0]
    h, w = frame.shape[:2]
    cut = np.concatenate([boxes.touches_border(d.xyxy, r, (w, h)) for d, r in zip(found, rects)])
    merged = Detections.merge(found)
    kept = boxes.nms_indices(merged, nms_iou)
    merged, cut = merged[kept], cut[kept]
    sure = merged.confidence >= getattr(detector, "calibrated_conf", 0.0)
    return Detections.merge([boxes.greedy_merge(merged[sure], merge_ios, cut[sure]), merged[~sure]])


class _Clock:
    def __init__(self, stats: RunStats) -> None:
        self.stats, self.t = stats, time.perf_counter()

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.stats.seconds[stage] += now - self.t
        self.t = now


def _close(source: Iterator) -> None:
    close = getattr(source, "close", None)
    if close is not None:
        with contextlib.suppress(Exception):  # the consumer has what it needs; the source goes
            close()


def prefetch(frames: Iterable[np.ndarray], depth: int = 3,
             prepare: Callable[[np.ndarray], T] = lambda frame: frame) -> Iterator[T]:
    """Decode on a thread, a few frames ahead, and `prepare` each frame there too (the work
    that needs only the frame: video decoders and OpenCV release the GIL, so it runs on the
    other core while the main thread tracks and plans). `depth` 0: all of it inline, on the
    consumer's thread, frame by frame (the same items, in the same order).

    An error raised by the source is re-raised here after the frames before it, so a decode
    failure midway still ends the run where it happened. However the consumer stops (done,
    an error, Ctrl-C), the thread closes the source itself and is joined before this returns:
    a decoder still alive at interpreter exit aborts the process (SIGABRT, "terminate called
    without an active exception").
    """
    if depth == 0:
        source = iter(frames)
        try:
            yield from map(prepare, source)
        finally:
            _close(source)
        return
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    done = object()

    def put(item: object) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def read() -> None:
        source = iter(frames)
        try:
            for frame in source:
                if not put(prepare(frame)):
                    return
            put(done)
        except BaseException as exc:  # handed to the consumer
            put(exc)
        finally:
            _close(source)

    thread = threading.Thread(target=read, daemon=True, name="scope-decode")
    thread.start()
    try:
        while (item := q.get()) is not done:
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        thread.join()


def cores() -> int:
    """The cores this process may run on (its CPU affinity, where the system has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def with_next(items: Iterable[T]) -> Iterator[tuple[T, T | None]]:
    """Each item with the one after it (None with the last), so that work on the next frame
    can start while this one is handled. An error from the source comes after the item before
    it, as it would without the look ahead."""
    items = iter(items)
    try:
        current = next(items)
    except StopIteration:
        return
    while True:
        try:
            following = next(items)
        except StopIteration:
            yield current, None
            return
        except Exception:
            yield current, None
            raise
        yield current, following
        current = following


def results(
    frames: Iterable[np.ndarray],
    name: str,
    policy: Policy,
    detector: Detector,
    tracker: Tracker,
    grid_spec: GridSpec,
    obs_size: tuple[int, int] = OBS_SIZE,
    stats: RunStats | None = None,
    ahead: int = 3,
    first: int = 0,
    flow: bool | None = None,
) -> Iterator[FrameResult]:
    """The frame loop: one `FrameResult` per frame, as the frames come. `stats` (pass your own
    to keep it when a decode error ends the run midway) counts what was done.

    Three threads' worth of work: the decode thread, `ahead` frames in front (0: none, all
    on this thread), also does what needs only the frame (the tracker's grey work image, the
    policy's downsampled view or grey cells); this thread does what depends on the last
    frame's tracks (track, observe, plan, detect); and with `flow` (default: where the
    process has `FLOW_THREAD_CORES` cores), while it plans, detects and updates frame t, a
    flow thread moves the tracks as they stand to frame t+1 (`Tracker.forecast`), which on a
    frame without detections is all of t+1's flow. The results depend on neither `ahead` nor
    `flow` (with `ahead` 0, no flow thread either). Times per stage are this thread's, so "decode"
    counts only the waits for the decode thread, and "write" the time the consumer held each
    result. `first` is the source index of the first frame (a part of a video): results
    carry source indices, the policy counts frames from the part's start."""
    stats = stats if stats is not None else RunStats()
    start = time.perf_counter()
    grid: TileGrid | None = None
    clock = _Clock(stats)
    flow = bool(ahead) and (cores() >= FLOW_THREAD_CORES if flow is None else flow)

    def prepare(frame: np.ndarray) -> tuple[np.ndarray, object, object]:
        # what the policy sees may still change at the first frame's reset (a fallback): a
        # view made for nothing is dropped, a missing one is made below
        work = tracker.motion.prepare(frame)
        if policy.needs_observation:
            return frame, work, observation.downsample(frame, obs_size)
        return frame, work, observation.grey(frame, work) if policy.reads_tracker else None

    forecast = None
    with contextlib.closing(prefetch(frames, ahead, prepare)) as stream, \
            ThreadPoolExecutor(1, thread_name_prefix="scope-flow") as pool:
        pairs = with_next(stream) if flow else ((item, None) for item in stream)
        for index, ((frame, motion_input, view), following) in enumerate(pairs):
            clock.lap("decode")
            if grid is None:
                grid = policy.fit(grid_spec.build(frame.shape[1], frame.shape[0], name, check=policy.uses_tiles))
                stats.grid = f"{grid.rows}x{grid.cols}"
                stats.fallback = policy.fallback.name if policy.fallback is not None else ""
                policy.reset(grid)
            tracks = tracker.advance(frame, motion_input, forecast.result() if forecast else None)
            if tracker.cut:
                stats.cuts += 1
                policy.new_scene()
            # the tracks' flow to the next frame starts now, beside the policy: on a frame
            # without detections it is the next frame's flow, whole (`Tracker.forecast`)
            job = tracker.forecast(following[0], following[1]) if following else None
            forecast = pool.submit(job) if job else None
            clock.lap("track")
            obs = None
            if policy.needs_observation:
                small, box = view or observation.downsample(frame, obs_size)
                obs = observation.draw_marks(small, tracks.xyxy, box)
            elif policy.reads_tracker:
                obs = observation.Glance(tracker, observation.grey(frame, motion_input) if view is None else view)
            clock.lap("observe")
            plan = policy(index, obs)
            clock.lap("policy")
            rects = [region(grid, k) for k in plan]
            dets = detect_regions(frame, rects, detector) if rects else None
            clock.lap("detect")
            tracks = tracker.update(dets, rects, [r for k, r in zip(plan, rects) if k != FULL_FRAME])
            clock.lap("track")
            stats.frames += 1
            stats.keyframes += bool(rects)
            stats.detector_calls += len(rects)
            stats.detector_pixels += sum((x1 - x0) * (y1 - y0) for x0, y0, x1, y1 in rects)
            stats.wall = time.perf_counter() - start
            yield FrameResult(first + index, frame, tracks, rects)
            clock.lap("write")
            stats.wall = time.perf_counter() - start
    stats.wall = time.perf_counter() - start


def run(
    frames: Iterable[np.ndarray],
    name: str,
    policy: Policy,
    detector: Detector,
    tracker: Tracker,
    writers: Writer,
    grid_spec: GridSpec,
    obs_size: tuple[int, int] = OBS_SIZE,
    on_frame: Callable[[RunStats], None] | None = None,
    stats: RunStats | None = None,
    ahead: int = 3,
    first: int = 0,
    flow: bool | None = None,
) -> RunStats:
    """Every frame's result to `writers` (the caller commits or aborts them), with `on_frame`
    called after each; writer threads annotate and encode beside the loop (`results`)."""
    stats = stats if stats is not None else RunStats()
    loop = results(frames, name, policy, detector, tracker, grid_spec, obs_size, stats, ahead, first, flow)
    with contextlib.closing(loop):  # an error here stops the decode thread too
        for result in loop:
            writers.write(result)
            if on_frame:
                on_frame(stats)
    return stats

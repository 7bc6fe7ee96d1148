"""The per-frame loop: frame -> observation -> policy -> crops -> detector -> tracker -> writers.

`run` knows nothing about files or the command line; it takes the stages as objects and
returns what happened (frames, detector calls, time per stage).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from scopecli import boxes, observation
from scopecli.detections import Detections
from scopecli.errors import ScopeError
from scopecli.policies import Policy
from scopecli.tiles import Rect, TileGrid, region
from scopecli.tracker import Tracker
from scopecli.writers import FrameResult, Writer

STAGES = ("decode", "observe", "policy", "detect", "track", "write")
Detector = Callable[[list[np.ndarray]], list[Detections]]


@dataclass
class GridSpec:
    rows: int = 2
    cols: int = 3
    overlap: float = 0.0
    min_tile: int = 32  # tiles smaller than this (px) are refused: nothing to zoom into

    def build(self, width: int, height: int, name: str) -> TileGrid:
        grid = TileGrid(width, height, self.rows, self.cols, self.overlap)
        tw, th = grid.tile_size
        if min(tw, th) < self.min_tile:
            raise ScopeError(
                f"{name}: frames of {width}x{height} give {tw}x{th} tiles on a {self.rows}x{self.cols} grid, "
                f"smaller than {self.min_tile} px; use a coarser --grid or --policy full-frame"
            )
        return grid


@dataclass
class RunStats:
    frames: int = 0
    keyframes: int = 0
    detector_calls: int = 0  # images (tiles or whole frames) sent to the detector
    detector_pixels: int = 0  # full-resolution pixels those images covered
    seconds: dict[str, float] = field(default_factory=lambda: dict.fromkeys(STAGES, 0.0))
    wall: float = 0.0

    def summary(self) -> dict[str, object]:
        n = max(self.frames, 1)
        return {
            "frames": self.frames,
            "keyframe_ratio": round(self.keyframes / n, 4),
            "detector_calls": self.detector_calls,
            "detector_calls_per_frame": round(self.detector_calls / n, 4),
            "megapixels_per_frame": round(self.detector_pixels / n / 1e6, 4),
            "ms_per_frame": {k: round(v / n * 1000, 3) for k, v in self.seconds.items()},
            "fps": round(self.frames / self.wall, 2) if self.wall else 0.0,
        }


def detect_regions(frame: np.ndarray, rects: Sequence[Rect], detector: Detector, merge_ios: float = 0.5) -> Detections:
    """Run the detector on full-resolution crops and return boxes in frame pixels.

    With several crops, duplicates from overlapping tiles are merged and objects cut by tile
    borders rejoined (SAHI-style greedy merging on intersection over the smaller box).
    """
    crops = [frame[y0:y1, x0:x1] for x0, y0, x1, y1 in rects]
    found = [d.shifted(r[0], r[1]) for d, r in zip(detector(crops), rects)]
    if len(rects) == 1:
        return found[0]
    h, w = frame.shape[:2]
    cut = np.concatenate([boxes.touches_border(d.xyxy, r, (w, h)) for d, r in zip(found, rects)])
    return boxes.greedy_merge(Detections.merge(found), merge_ios, cut)


class _Clock:
    def __init__(self, stats: RunStats) -> None:
        self.stats, self.t = stats, time.perf_counter()

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.stats.seconds[stage] += now - self.t
        self.t = now


def run(
    frames: Iterable[np.ndarray],
    name: str,
    policy: Policy,
    detector: Detector,
    tracker: Tracker,
    writers: Sequence[Writer],
    grid_spec: GridSpec,
    obs_size: tuple[int, int] = (640, 360),
    on_frame: Callable[[RunStats], None] | None = None,
    stats: RunStats | None = None,
) -> RunStats:
    """Process every frame; `stats` (pass your own to keep it when a decode error ends the
    run midway) counts what was done."""
    stats = stats or RunStats()
    start = time.perf_counter()
    grid: TileGrid | None = None
    clock = _Clock(stats)
    for index, frame in enumerate(frames):
        clock.lap("decode")
        if grid is None:
            grid = grid_spec.build(frame.shape[1], frame.shape[0], name) if policy.uses_tiles else TileGrid(
                frame.shape[1], frame.shape[0], grid_spec.rows, grid_spec.cols, grid_spec.overlap)
            policy.reset(grid)
        tracks = tracker.advance(frame)
        clock.lap("track")
        obs = observation.render(frame, tracks.xyxy, obs_size) if policy.needs_observation else None
        clock.lap("observe")
        plan = policy(index, obs)
        clock.lap("policy")
        rects = [region(grid, k) for k in plan]
        dets = detect_regions(frame, rects, detector) if rects else None
        clock.lap("detect")
        tracks = tracker.update(dets, rects)
        clock.lap("track")
        result = FrameResult(index, frame, tracks, rects)
        for writer in writers:
            writer.write(result)
        clock.lap("write")
        stats.frames += 1
        stats.keyframes += bool(rects)
        stats.detector_calls += len(rects)
        stats.detector_pixels += sum((x1 - x0) * (y1 - y0) for x0, y0, x1, y1 in rects)
        stats.wall = time.perf_counter() - start
        if on_frame:
            on_frame(stats)
    stats.wall = time.perf_counter() - start
    return stats

"""The Python entry point: `scopecli.track` runs `scope detect`'s pipeline and yields each
frame's result, with the command line's defaults. The command line builds its stages here too.

    import scopecli

    for result in scopecli.track("flight.mp4"):      # the shipped detector and policy
        for box, track_id in zip(result.tracks.xyxy, result.tracks.tracker_id):
            ...                                      # result.index, result.image, result.regions
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from scopecli import pipeline
from scopecli.core.defaults import DETECTOR_INPUT, OBS_SIZE
from scopecli.core.errors import ScopeError
from scopecli.core.grid import AUTO
from scopecli.core.result import FrameResult
from scopecli.core.shipped import shipped_model
from scopecli.detectors.onnx import OnnxDetector
from scopecli.detectors.session import device_providers
from scopecli.policies.base import Policy
from scopecli.policies.registry import make_policy
from scopecli.policies.scopenet import shipped_policy
from scopecli.sources.frames import ArraySource, frame_span, open_source
from scopecli.tracking.motion import make_motion
from scopecli.tracking.tracker import Tracker

# The shipped learned policy where this installation has it (it ships with the package); the
# fixed schedule it beats at the same compute otherwise.
DEFAULT_POLICY = "scopenet" if shipped_policy() else "round-robin:4"
NMS_IOU = 0.45  # class-aware NMS of the detector's boxes


def providers(device: str | None = None, names: list[str] | None = None) -> list | None:
    """onnxruntime providers from a device (`cuda:1`) or a list of provider names (None: CUDA
    where onnxruntime has it, else the CPU)."""
    if device and names:
        raise ScopeError("--device and --providers both choose where models run; give one")
    return device_providers(device) if device else names


def build_detector(path: str | Path | None = None, *, fmt: str = "auto", conf: float | None = None,
                   nms_iou: float = NMS_IOU, classes: list[str] | None = None, class_map: dict[str, str] | None = None,
                   labels: str | Path | None = None, device: str | None = None, provider_names: list[str] | None = None,
                   threads: int = 0) -> OnnxDetector:
    """An ONNX detector; the shipped aerial-vehicle one when `path` is None."""
    return OnnxDetector(Path(path) if path else shipped_model(), fmt=fmt, conf=conf, nms_iou=nms_iou, classes=classes,
                        class_map=class_map or {}, labels=labels, providers=providers(device, provider_names),
                        threads=threads)


def build_tracker(name: str = "flow", match_iou: float = Tracker.MATCH_IOU, max_misses: int = Tracker.MAX_MISSES,
                  max_lost: int = Tracker.MAX_LOST) -> Tracker:
    """A fresh tracker (it holds one video's tracks)."""
    return Tracker(make_motion(name), match_iou, max_misses, max_lost)


def view(policy: Policy, grid: tuple[int, int] = AUTO, overlap: float = 0.0, tile: tuple[int, int] = DETECTOR_INPUT,
         obs_size: tuple[int, int] = OBS_SIZE, given: frozenset[str] = frozenset(),
         strict_grid: bool = True) -> tuple[pipeline.GridSpec, tuple[int, int]]:
    """Grid and observation size. A ScopeNet model takes its own observation size, and its own
    grid unless it pools its cell map over any grid; a `given` one ("grid", "obs_size": set by
    the user) must be what it was trained for (its tiles are fixed regions of its fixed-size
    input; with `strict_grid` off, a given grid is for the other policies of an eval). Other
    policies get `grid`, by default sized per input to the detector's input (`tile`)."""
    (rows, cols), obs = grid, obs_size
    spec = pipeline.GridSpec(rows, cols, overlap, tile)
    if hasattr(policy, "obs_size"):
        if "obs_size" in given and tuple(obs) != tuple(policy.obs_size):
            raise ScopeError(f"--obs-size {obs[0]}x{obs[1]}: the policy {policy.path} takes "
                             f"{policy.obs_size[0]}x{policy.obs_size[1]} observations")
        obs = policy.obs_size
        if not policy.any_grid:  # one that pools its cell map over any grid gets --grid like the others
            if strict_grid and "grid" in given and (rows, cols) != (policy.rows, policy.cols):
                raise ScopeError(f"--grid {spec.label}: the policy {policy.path} was trained for a "
                                 f"{policy.rows}x{policy.cols} grid")
            spec = pipeline.GridSpec(policy.rows, policy.cols, overlap if "grid" in given and strict_grid
                                     else policy.overlap, tile)
    return spec, tuple(obs)


def track(source: str | Path | Iterable[np.ndarray], *, detector: str | Path | OnnxDetector | None = None, policy: str | Policy | None = None,
          tracker: str | Tracker = "flow", conf: float | None = None, classes: list[str] | None = None,
          device: str | None = None, grid: tuple[int, int] | None = None, overlap: float = 0.0,
          max_look_gap: int | None = None, policy_model: str | Path | None = None, fps: float | None = None,
          start: float = 0.0, end: float | None = None, max_frames: int | None = None,
          reconnect: int = 3) -> Iterator[FrameResult]:
    """Track the objects of a video, image folder, stream URL or camera (`camera:0`), or of
    frames the caller has (an iterable of uint8 BGR arrays, H x W x 3, at `fps`), one
    `FrameResult` per frame as it is done:
    `index` (the source's frame), `image` (BGR), `tracks` (`Detections` with `tracker_id` and
    `class_id`; class names in `detector.names`) and `regions` (the rectangles the detector looked
    at; none on a skipped frame). Defaults are `scope detect`'s: the shipped detector and
    policy, the optical-flow tracker, the auto grid. Stop iterating to stop the run."""
    det = detector if isinstance(detector, OnnxDetector) else build_detector(detector, conf=conf, classes=classes,
                                                                             device=device)
    if isinstance(policy, Policy):
        chosen = policy
    else:
        chosen = make_policy(policy or DEFAULT_POLICY, policy_model, providers(device), max_look_gap, det.size)
    spec, obs_size = view(chosen, grid or AUTO, overlap, det.size, given=frozenset({"grid"} if grid else ()))
    frames = open_source(source, fps, reconnect) if isinstance(source, (str, Path)) else ArraySource(source, fps)
    frames.part(*frame_span(frames.fps, start, end, max_frames))
    tracking = tracker if isinstance(tracker, Tracker) else build_tracker(tracker)
    yield from pipeline.results(frames, frames.name, chosen, det, tracking, spec, obs_size, first=frames.first)

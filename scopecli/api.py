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
from scopecli.options import (
    DEFAULT_POLICY,
    NMS_IOU,
    DetectOptions,
    DetectorOptions,
    TrackerOptions,
    ViewOptions,
    parse_class_map,
    split_list,
)
from scopecli.policies.base import Policy
from scopecli.policies.registry import make_policy
from scopecli.policies.scopenet import policy_threads
from scopecli.sources.frames import ArraySource, frame_span, open_source
from scopecli.sources.palettes import NONE
from scopecli.tracking.motion import make_motion
from scopecli.tracking.tracker import Tracker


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


def detector_of(o: DetectorOptions) -> OnnxDetector:
    """The detector these options name: the shipped one where they name none."""
    return build_detector(o.detector, fmt=o.detector_format, conf=o.conf, nms_iou=o.nms_iou, classes=split_list(o.classes),
                          class_map=parse_class_map(o.class_map), labels=o.labels, device=o.device,
                          provider_names=split_list(o.providers), threads=o.threads)


def policy_options(d: DetectorOptions, v: ViewOptions, tile: tuple[int, int], video: bool) -> dict[str, object]:
    """The keyword arguments of `make_policy` that come from options and the detector; the
    policy's threads follow whether a video is encoded beside it."""
    return {"model": v.policy_model, "providers": providers(d.device, split_list(d.providers)), "max_look_gap": v.max_look_gap,
            "tile": tile, "threads": d.threads or policy_threads(video), "budget": v.budget}


def tracker_of(o: TrackerOptions) -> Tracker:
    """A fresh tracker of these options (it holds one video's tracks)."""
    return Tracker(make_motion(o.tracker), o.match_iou, o.max_misses, o.max_lost, o.score_half_life)


def view(policy: Policy, grid: tuple[int, int] = AUTO, overlap: float = 0.0, tile: tuple[int, int] = DETECTOR_INPUT,
         obs_size: tuple[int, int] = OBS_SIZE, given: frozenset[str] = frozenset(),
         strict_grid: bool = True) -> tuple[pipeline.GridSpec, tuple[int, int]]:
    """Grid and observation size. A ScopeNet model takes its own observation size, and its own
    grid unless it pools its cell map over any grid; a `given` one ("grid", "obs_size": set by
    the user) must be what it was trained for (its tiles are fixed regions of its fixed-size
    input; with `strict_grid` off, a given grid is for the other policies of an eval). Other
    policies get `grid`, by default sized per input to the detector's tile (`tile`)."""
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


def track(source: str | Path | Iterable[np.ndarray], *, detector: str | Path | OnnxDetector | None = None,
          policy: str | Policy | None = None, tracker: str | Tracker = "flow", conf: float | None = None,
          classes: list[str] | None = None, device: str | None = None, grid: tuple[int, int] | None = None,
          overlap: float = 0.0, max_look_gap: int | None = None, budget: float | None = None,
          policy_model: str | Path | None = None,
          fps: float | None = None, start: float = 0.0, end: float | None = None, max_frames: int | None = None,
          reconnect: int = 3, palette: str = NONE, options: DetectOptions | None = None) -> Iterator[FrameResult]:
    """Track the objects of a video, image folder, stream URL or camera (`camera:0`), or of
    frames the caller has (an iterable of uint8 BGR arrays, H x W x 3, at `fps`), one
    `FrameResult` per frame as it is done:
    `index` (the source's frame), `image` (BGR), `tracks` (`Detections` with `tracker_id` and
    `class_id`; class names in `detector.names`) and `regions` (the rectangles the detector looked
    at; none on a skipped frame). Defaults are `scope detect`'s: the shipped detector and
    policy, the optical-flow tracker, the auto grid. `budget` holds the policy to that many
    detector calls a frame. `palette` names the thermal palette the frames were recorded in
    (black-hot, ironbow, rainbow): they are read back as white-hot grey. Stop iterating to stop the run.

    `options` (a `DetectOptions`, as `scope detect` builds from its command line) sets every
    option at once, in place of the keywords; a detector, policy or tracker object passed
    as a keyword is used as it is."""
    if options is None:
        options = DetectOptions.from_flat({
            "detector": Path(detector) if isinstance(detector, (str, Path)) else None, "conf": conf,
            "classes": ",".join(classes) if classes else None, "device": device,
            "policy": policy if isinstance(policy, str) else DEFAULT_POLICY,
            "policy_model": Path(policy_model) if policy_model else None, "max_look_gap": max_look_gap, "budget": budget,
            "grid": tuple(grid) if grid else AUTO, "overlap": overlap,
            "tracker": tracker if isinstance(tracker, str) else "flow",
            "fps": fps, "start": start, "end": end, "max_frames": max_frames, "reconnect": reconnect, "palette": palette,
            "outputs": ()})
    d, v, src = options.detection, options.view, options.source
    det = detector if isinstance(detector, OnnxDetector) else detector_of(d)
    chosen = policy if isinstance(policy, Policy) else make_policy(v.policy, **policy_options(d, v, det.tile, False))
    given = frozenset({"grid"} if v.grid != AUTO else ())
    spec, obs_size = view(chosen, v.grid, v.overlap, det.tile, v.obs_size, given)
    if isinstance(source, (str, Path)):
        frames = open_source(source, src.fps, src.reconnect, src.palette)
    else:
        frames = ArraySource(source, src.fps)
        frames.palette = src.palette
    frames.part(*frame_span(frames.fps, src.start, src.end, src.max_frames))
    tracking = tracker if isinstance(tracker, Tracker) else tracker_of(options.tracking)
    yield from pipeline.results(frames, frames.name, chosen, det, tracking, spec, obs_size, first=frames.first)

"""Motion models: move every tracked box from the previous frame to the current one.

The tracker (`tracker.py`) owns track identity and lifecycle; a motion model only answers
"where is each box now, and can you still see it?". One interface, three models:

- `FlowMotion` (default): pyramidal Lucas-Kanade on a 3x3 grid of points inside each box,
  searched for first where the box's own last motion takes it (`Velocities`), with a
  forward-backward check, plus global camera motion from a sparse grid over the whole
  frame. All points of all boxes go through one LK call forwards and one backwards, so cost is
  two pyramid builds plus a few microseconds per object; a new track the flow loses is looked
  for once by its image. `forecast` hands that work to another thread a frame early.
- `OpenCVMotion("csrt" | "kcf")`: one OpenCV single-object tracker per box, as in the thesis.
  CSRT is accurate but costs tens of milliseconds per object per 1080p frame.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from scopecli.core.errors import ScopeError


class MotionModel(Protocol):
    cut: bool  # the frame `advance` last saw does not follow the one before (another scene, or too far on)
    lapse: bool  # of those cuts, one where the ground followed but the tracks did not (too far on)
    found: np.ndarray  # of the boxes `advance` last moved, those found only by a search: not followed

    def prepare(self, frame: np.ndarray) -> object:
        """The part of the work on `frame` that needs nothing but the frame (no state): the
        pipeline runs it on the decode thread, frames ahead, and hands it to `advance`."""

    def advance(self, frame: np.ndarray, ids: np.ndarray, xyxy: np.ndarray,
                prepared: object = None, forecast: object = None) -> tuple[np.ndarray, np.ndarray]:
        """Boxes (as of the previous frame) moved to `frame`, and a mask of boxes still seen;
        `prepared` is `prepare(frame)`, or None to do that here; `forecast` what a job from
        `forecast` returned, or None."""

    def forecast(self, frame: np.ndarray, ids: np.ndarray, xyxy: np.ndarray,
                 prepared: object = None) -> Callable[[], object] | None:
        """Part of `advance(frame)` as a job for another thread, started before the previous
        frame's update is known (None: nothing this model can do ahead). `advance` gives the
        same result with or without it."""

    def anchor(self, frame: np.ndarray, ids: np.ndarray, xyxy: np.ndarray) -> None:
        """These boxes were just (re)set from detections on `frame`."""

    def forget(self, ids: np.ndarray) -> None:
        """These tracks ended."""


@dataclass
class Forecast:
    """`FlowMotion`'s flow of some boxes from `prev` to `gray`, computed ahead."""

    prev: np.ndarray
    gray: np.ndarray
    ids: np.ndarray
    work: np.ndarray  # the boxes it moved, work pixels
    moved: np.ndarray
    ok: np.ndarray
    found: np.ndarray  # of those, the ones found only by the search (`FlowMotion._search`)
    camera: np.ndarray
    background: float

    def rows(self, ids: np.ndarray, work: np.ndarray) -> np.ndarray:
        """For each of these boxes, its row here if it is here unchanged (same id, same box),
        else -1."""
        if not len(self.ids):
            return np.full(len(ids), -1)
        order = np.argsort(self.ids)
        at = order[np.minimum(np.searchsorted(self.ids, ids, sorter=order), len(order) - 1)]
        same = (self.ids[at] == ids) & (self.work[at] == work).all(1)
        return np.where(same, at, -1)


class Velocities:
    """Each track's own motion over the ground (camera motion taken out), work pixels a frame,
    as the flow last measured it: the next frame's search starts where it says.

    LK follows a point by refining a guess, coarse pyramid level to fine; a small vehicle is a
    few pixels at the coarse levels, where the ground around it decides the guess. From a
    guess of "no motion of its own" it loses vehicles that move by more than a fifth of their
    length a frame: of KIT MOS's cars moving 8-35 px a frame (about 40 px long, at 684 px
    across), 0.48 kept an IoU of 0.5 over one frame. Started from the last frame's own
    motion, LK has only the change in speed to find. A box the flow loses coasts at it.

    A track whose motion is not known yet (`unknown`: new, and never followed) and that the
    flow loses from "no motion" is searched for once more, by its image (`FlowMotion._search`)."""

    def __init__(self) -> None:
        self.of: dict[int, np.ndarray] = {}
        self.searched: set[int] = set()  # ids searched for already: once a track

    def __call__(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The tracks' motions (zero where unknown) and which are unknown and not searched for yet."""
        zero = np.zeros(2, np.float32)
        known = np.array([self.of.get(int(i), zero) for i in ids], np.float32).reshape(-1, 2)
        unknown = np.array([int(i) not in self.of and int(i) not in self.searched for i in ids], bool)
        return known, unknown

    def learn(self, ids: np.ndarray, own: np.ndarray, ok: np.ndarray, unknown: np.ndarray) -> None:
        for i, v in zip(ids[ok], own[ok]):
            self.of[int(i)] = v
        self.searched.update(int(i) for i in ids[unknown])

    def forget(self, ids: np.ndarray) -> None:
        for i in ids:
            self.of.pop(int(i), None)
            self.searched.discard(int(i))


# Where a vehicle lost from "no motion" is looked for next (`Velocities`, `FlowMotion._search`):
# by its image, up to SEARCH_REACH of its box's longest side a frame away, where the
# normalised cross-correlation of its box reaches SEARCH_MATCH. LK fails a fast vehicle even
# from the right guess: on KIT MOS, of its cars moving 8 px a frame or more, LK started at
# each car's true motion followed 0.70 over one frame, the image match 0.94 (to 5 px). Any
# match scoring 0.6 or more follows as many as any match at all; 0.8 loses some (0.89).
SEARCH_REACH, SEARCH_MATCH = 1.5, 0.6


# A frame is a cut when, of the background points with texture enough for LK to follow (at
# least CUT_TEXTURE of them; fewer, and a flat frame could not be told from a new one),
# fewer than CUT_SHARE pass the forward-backward check, and fewer than CUT_SHARE of the boxes
# follow (3 of their 9 points). Between consecutive frames of the real sequences at least
# 0.23 of the textured background passes (KIT MOS; 0.35 on MunichStreet02, 0.40 on DJI-00760's
# sparse frames, 0.87 on the example clip); between HIT-UAV's validation stills, 0.00 (median).
CUT_SHARE, CUT_TEXTURE = 0.1, 8
# A frame is also a cut when the ground follows but, of at least FOLLOW_TRACKS tracked boxes,
# fewer than FOLLOW_SHARE do: frames too far apart in time for the tracker (a time-lapse, a
# video sampled seconds apart), where a box of the last frame says nothing of where its
# vehicle is now. In the default pipeline, between consecutive frames of real video at least
# 0.77 of the tracks follow (KIT MOS, median 0.92; MunichStreet02 0.82, median 0.97;
# procedural scenes 0.95); between drone frames sampled seconds apart, a median of 0.68
# (DJI_0005) and 0.55 (DJI-00760) when the share was chosen, on DJI_0005, where the default
# then scored AP@0.5 0.053 without this rule, 0.353 at a share of 0.5 and 0.583 at 0.6
# (full-frame: 0.630). Fewer than FOLLOW_TRACKS tracks tell nothing either way; looks do
# (the tracker's stale tracks, `tracker.py`).
FOLLOW_SHARE, FOLLOW_TRACKS = 0.6, 8


class FlowMotion:
    """Sparse optical flow, vectorised over all objects."""

    def __init__(
        self,
        work_width: int = 960,
        points_per_side: int = 3,
        fb_threshold: float = 1.0,
        min_good: int = 3,
        window: int = 9,
        levels: int = 3,
    ) -> None:
        self.work_width, self.k, self.fb, self.min_good = work_width, points_per_side, fb_threshold, min_good
        self.lk = dict(winSize=(window, window), maxLevel=levels,
                       criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.03))
        self.prev: np.ndarray | None = None
        self.camera = np.eye(2, 3, dtype=np.float32)  # last frame-to-frame motion, work pixels
        self.cut = self.lapse = False
        self.found = np.zeros(0, dtype=bool)
        self.velocity = Velocities()

    def _scale(self, width: int) -> float:
        return min(1.0, self.work_width / width)

    def prepare(self, frame: np.ndarray) -> np.ndarray:
        """The grey image the flow runs on, at most `work_width` wide."""
        gray = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if frame.ndim == 3 else frame
        scale = self._scale(gray.shape[1])
        if scale == 1.0:
            return gray
        size = (round(gray.shape[1] * scale), round(gray.shape[0] * scale))
        return cv2.resize(gray, size, interpolation=cv2.INTER_AREA)

    def _box_points(self, xyxy: np.ndarray) -> np.ndarray:
        """(T*k*k, 2) points on a k x k grid over the inner 60% of each box."""
        t = (np.arange(self.k) + 0.5) / self.k * 0.6 + 0.2
        fx, fy = np.meshgrid(t, t)
        wh = xyxy[:, 2:] - xyxy[:, :2]
        pts = xyxy[:, None, :2] + np.stack([fx.ravel(), fy.ravel()], 1)[None] * wh[:, None]
        return pts.reshape(-1, 2)

    @staticmethod
    @functools.lru_cache(maxsize=4)
    def _background_points(shape: tuple[int, int]) -> np.ndarray:
        h, w = shape
        ys, xs = np.mgrid[0:9, 0:16]
        return np.stack([(xs.ravel() + 0.5) * w / 16, (ys.ravel() + 0.5) * h / 9], 1)

    def advance(self, frame: np.ndarray, ids: np.ndarray, xyxy: np.ndarray, prepared: np.ndarray | None = None,
                forecast: Forecast | None = None) -> tuple[np.ndarray, np.ndarray]:
        gray = self.prepare(frame) if prepared is None else prepared
        scale = self._scale(frame.shape[1])
        prev, self.prev = self.prev, gray
        self.found = np.zeros(len(xyxy), dtype=bool)
        if prev is None:
            return xyxy, np.ones(len(xyxy), dtype=bool)
        if prev.shape != gray.shape:  # an image of another size: another scene
            self.cut, self.lapse = True, False
            return xyxy, np.zeros(len(xyxy), dtype=bool)
        work, (prior, unknown) = xyxy * scale, self.velocity(ids)
        if forecast is None or forecast.prev is not prev or forecast.gray is not gray:
            moved, ok, found, self.camera, background = self._flow(prev, gray, work, prior, unknown)
        else:
            moved, ok, found = np.empty_like(work), np.zeros(len(work), dtype=bool), np.zeros(len(work), dtype=bool)
            self.camera, background = forecast.camera, forecast.background
            held = forecast.rows(ids, work)  # boxes this frame's update left as they were
            kept, at = held >= 0, held[held >= 0]
            moved[kept], ok[kept], found[kept] = forecast.moved[at], forecast.ok[at], forecast.found[at]
            if (~kept).any():  # new or re-detected boxes: their own flow, the same camera
                moved[~kept], ok[~kept], found[~kept], *_ = self._flow(
                    prev, gray, work[~kept], prior[~kept], unknown[~kept], self.camera)
        own = self._centres(moved) - self._carried(self._centres(work), self.camera)
        self.velocity.learn(ids, own, ok, unknown)
        # a box found only by the search says nothing of whether this frame follows the last:
        # on a frame of another scene some spot near a box often looks like it
        self.found, followed = found, ok & ~found
        lost_ground = background < CUT_SHARE and (not len(ok) or followed.mean() < CUT_SHARE)
        self.lapse = not lost_ground and len(ok) >= FOLLOW_TRACKS and followed.mean() < FOLLOW_SHARE
        self.cut = lost_ground or self.lapse
        if not len(xyxy):
            return xyxy, ok
        return (moved / scale).astype(np.float32), ok

    def forecast(self, frame: np.ndarray, ids: np.ndarray, xyxy: np.ndarray,
                 prepared: np.ndarray | None = None) -> Callable[[], Forecast] | None:
        """`advance(frame)`'s flow for these boxes (the tracks as they stand, before this
        frame's update), as a job to run on another thread while the policy plans; None
        before the first frame. It reads only what it is handed here."""
        gray = self.prepare(frame) if prepared is None else prepared
        prev = self.prev
        if prev is None or prev.shape != gray.shape:
            return None
        work, ids = xyxy * self._scale(frame.shape[1]), ids.copy()
        prior, unknown = self.velocity(ids)  # what advance(frame) reads for them too: only advance changes it
        return lambda: Forecast(prev, gray, ids, work, *self._flow(prev, gray, work, prior, unknown))

    @staticmethod
    def _centres(work: np.ndarray) -> np.ndarray:
        return (work[:, :2] + work[:, 2:]) / 2

    @staticmethod
    def _carried(centres: np.ndarray, camera: np.ndarray) -> np.ndarray:
        """Where the camera's motion alone takes these points."""
        return centres @ camera[:, :2].T + camera[:, 2]

    def _flow(self, prev: np.ndarray, gray: np.ndarray, work: np.ndarray, prior: np.ndarray, unknown: np.ndarray,
              camera: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
        """Boxes (work pixels) moved from `prev` to `gray`, each searched for first at its
        own motion `prior` and, where `unknown` and lost there, by their image (`_search`), a
        mask of those still seen, a mask of those found only so, the camera motion and
        the share of textured background points that followed (1 where too few have texture
        to tell), both measured on the background points unless the camera is given (then the
        share is 1). LK follows every point on its own, so a box moves the same whichever other
        boxes share the call."""
        bg = self._background_points(gray.shape) if camera is None else np.zeros((0, 2))
        box_points = self._box_points(work)
        start = np.concatenate([bg, box_points]).astype(np.float32)
        ahead = np.concatenate([bg, box_points + np.repeat(prior, self.k * self.k, axis=0)])
        fwd, good, st_f = self._follow(prev, gray, start, ahead)
        textured = int((st_f[: len(bg), 0] == 1).sum())
        background = float(good[: len(bg)].sum() / textured) if textured >= CUT_TEXTURE else 1.0
        if camera is None:
            camera = self._camera_motion(start[: len(bg)], fwd[: len(bg)], good[: len(bg)])
        if not len(work):
            return work, np.ones(0, dtype=bool), np.zeros(0, dtype=bool), camera, background
        own, ok = self._shifts(start[len(bg):], fwd[len(bg):], good[len(bg):])
        lost, found = np.flatnonzero(unknown & ~ok), np.zeros(len(work), dtype=bool)
        if len(lost):
            own[lost], found[lost] = self._search(prev, gray, work[lost])
            ok |= found
        centres = self._centres(work)
        coast = self._carried(centres, camera) - centres + prior  # where a box the flow lost goes
        shift = np.where(ok[:, None], own, coast)
        zoom = float(np.sqrt(abs(np.linalg.det(camera[:, :2]))))
        half = (work[:, 2:] - work[:, :2]) / 2 * zoom
        return np.concatenate([centres + shift - half, centres + shift + half], 1), ok, found, camera, background

    def _follow(self, prev: np.ndarray, gray: np.ndarray, start: np.ndarray,
                guess: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """LK from `prev` to `gray` of the (N, 2) points `start`, each first looked for at
        `guess`: where they went, which passed the forward-backward check, LK's status."""
        start, guess = start.astype(np.float32).reshape(-1, 1, 2), guess.astype(np.float32).reshape(-1, 1, 2)
        fwd, st_f, _ = cv2.calcOpticalFlowPyrLK(prev, gray, start, guess, flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **self.lk)
        back, st_b, _ = cv2.calcOpticalFlowPyrLK(gray, prev, fwd, start.copy(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **self.lk)
        good = (st_f[:, 0] == 1) & (st_b[:, 0] == 1) & (np.linalg.norm((back - start)[:, 0], axis=1) < self.fb)
        return fwd[:, 0], good, st_f

    def _shifts(self, start: np.ndarray, fwd: np.ndarray, good: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per box (its k x k points in a row), the median shift of its points that passed,
        and whether at least `min_good` did (else its shift is 0)."""
        n = self.k * self.k
        disp = np.where(good[:, None], fwd - start, np.nan).reshape(-1, n, 2)
        n_good = good.reshape(-1, n).sum(1)
        disp[n_good == 0] = 0.0  # all-NaN rows: replaced by the caller's coast anyway
        return _median_of_valid(disp), n_good >= self.min_good

    @staticmethod
    def _search(prev: np.ndarray, gray: np.ndarray, work: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Boxes lost from "no motion", looked for by their image: each box of `prev` matched
        (normalised cross-correlation) over `gray` up to SEARCH_REACH of its longest side away
        on every side. The shift of the best match, and whether it scores SEARCH_MATCH."""
        h, w = gray.shape[:2]
        own, ok = np.zeros((len(work), 2), np.float32), np.zeros(len(work), dtype=bool)
        for i, (x0, y0, x1, y1) in enumerate(np.round(work).astype(int)):
            x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
            reach = round(SEARCH_REACH * max(x1 - x0, y1 - y0))
            template = prev[y0:y1, x0:x1]
            if min(template.shape[:2]) < 4 or template.std() < 1:  # too small or flat to tell
                continue
            wx0, wy0 = max(x0 - reach, 0), max(y0 - reach, 0)
            score = cv2.matchTemplate(gray[wy0:min(y1 + reach, h), wx0:min(x1 + reach, w)], template,
                                      cv2.TM_CCOEFF_NORMED)
            _, best, _, (bx, by) = cv2.minMaxLoc(score)
            own[i], ok[i] = (wx0 + bx - x0, wy0 + by - y0), best >= SEARCH_MATCH
        return own, ok

    @staticmethod
    def _camera_motion(src: np.ndarray, dst: np.ndarray, good: np.ndarray) -> np.ndarray:
        """Similarity transform of the background (RANSAC keeps moving vehicles out of it)."""
        if good.sum() >= 6:
            m, _ = cv2.estimateAffinePartial2D(src[good], dst[good], method=cv2.RANSAC, ransacReprojThreshold=1.0)
            if m is not None:
                return m.astype(np.float32)
        return np.eye(2, 3, dtype=np.float32)

    def anchor(self, frame: np.ndarray, ids: np.ndarray, xyxy: np.ndarray) -> None:
        """Nothing to set: points are re-sampled from each box every frame, and a track keeps
        its own motion through a detection's new box."""

    def forget(self, ids: np.ndarray) -> None:
        self.velocity.forget(ids)


def _median_of_valid(disp: np.ndarray) -> np.ndarray:
    """Per object, the median displacement of its points that tracked (NaN rows: the points
    that did not; every object has at least one): `np.nanmedian(disp, axis=1)`, exactly, at a
    tenth of its cost for 100 objects (it goes through masked arrays)."""
    ordered = np.sort(disp, axis=1)  # NaN last
    n = (~np.isnan(disp[..., 0])).sum(1)
    rows = np.arange(len(disp))
    return (ordered[rows, (n - 1) // 2] + ordered[rows, n // 2]) / 2


_OPENCV_TRACKERS = {
    "csrt": lambda: cv2.TrackerCSRT_create(),
    "kcf": lambda: cv2.TrackerKCF_create(),
}


class OpenCVMotion:
    """One OpenCV single-object tracker per box, re-initialised on every detection."""

    cut = lapse = False  # each tracker follows its own box; none judges the whole frame

    def __init__(self, kind: str) -> None:
        self.create = _OPENCV_TRACKERS[kind]
        self.trackers: dict[int, cv2.Tracker] = {}
        self.found = np.zeros(0, dtype=bool)  # no search: every box is followed or lost

    def prepare(self, frame: np.ndarray) -> None:
        """Nothing: each tracker reads the frame itself."""

    def forecast(self, frame: np.ndarray, ids: np.ndarray, xyxy: np.ndarray, prepared: object = None) -> None:
        """Nothing ahead: each tracker's state moves with every frame it sees."""

    def advance(self, frame: np.ndarray, ids: np.ndarray, xyxy: np.ndarray,
                prepared: object = None, forecast: object = None) -> tuple[np.ndarray, np.ndarray]:
        out = xyxy.copy()
        ok, self.found = np.ones(len(ids), dtype=bool), np.zeros(len(ids), dtype=bool)
        for i, tid in enumerate(ids):
            found, (x, y, w, h) = self.trackers[int(tid)].update(frame)
            ok[i] = found
            if found:
                out[i] = (x, y, x + w, y + h)
        return out, ok

    def anchor(self, frame: np.ndarray, ids: np.ndarray, xyxy: np.ndarray) -> None:
        for tid, (x0, y0, x1, y1) in zip(ids, xyxy):
            tracker = self.create()
            tracker.init(frame, (int(x0), int(y0), max(1, int(round(x1 - x0))), max(1, int(round(y1 - y0)))))
            self.trackers[int(tid)] = tracker

    def forget(self, ids: np.ndarray) -> None:
        for tid in ids:
            self.trackers.pop(int(tid), None)


TRACKERS = ("flow", "csrt", "kcf")
OPENCV_WHEELS = ("opencv-python", "opencv-contrib-python", "opencv-python-headless", "opencv-contrib-python-headless")
OPENCV_WHEEL = "opencv-contrib-python-headless"  # the one scope needs: contrib (CSRT, KCF), no GUI


def opencv_wheels() -> list[str]:
    """The OpenCV distributions installed. They all install the same `cv2` folder, so with
    two of them `cv2` is whichever was installed last: often `opencv-python`, pulled in by
    another package, which lacks the contrib trackers."""
    from importlib import metadata

    found = {(d.metadata["Name"] or "").lower() for d in metadata.distributions()}
    return [w for w in OPENCV_WHEELS if w in found]


def check_opencv(tracker: str) -> str | None:
    """Refuse a tracker this cv2 cannot run (ScopeError, with the fix); a warning with the fix
    where several OpenCV packages are installed; None when all is well."""
    wheels = opencv_wheels()
    fix = (f"pip uninstall -y {' '.join(wheels)} && pip install {OPENCV_WHEEL}" if wheels
           else f"pip install --force-reinstall {OPENCV_WHEEL}")
    if tracker in _OPENCV_TRACKERS and not hasattr(cv2, f"Tracker{tracker.upper()}_create"):
        raise ScopeError(f"--tracker {tracker} needs OpenCV's contrib trackers, which this cv2 lacks "
                         f"({', '.join(wheels) or 'no OpenCV package'} installed); {fix}")
    if len(wheels) > 1:
        return f"several OpenCV packages are installed ({', '.join(wheels)}) and overwrite each other's cv2; {fix}"
    return None


def make_motion(name: str) -> MotionModel:
    if name == "flow":
        return FlowMotion()
    if name in _OPENCV_TRACKERS:
        return OpenCVMotion(name)
    raise ValueError(f"unknown tracker {name!r}; choose one of {', '.join(TRACKERS)}")

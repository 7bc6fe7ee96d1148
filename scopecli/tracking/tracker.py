"""Multi-object tracking between sparse detections.

`advance(frame)` moves every live track to the new frame with the motion model;
`update(detections, regions)` folds in whatever the detector saw this frame. A frame without
detection is the common case here (the policy skips most frames), so it is simply
`update(None)`: tracks keep the boxes the motion model gave them.

Lifecycle, in source frames:
- a detection that matches no track starts one with a new id;
- a track matched by a detection takes the detection's box, class and score;
- a track lying inside a region the detector just looked at, that no detection matched, is
  counted a miss; `max_misses` misses in a row end it (the detector should have seen it);
- a track the motion model cannot see for `max_lost` frames in a row ends (tracker failure);
- a track whose centre leaves the frame ends;
- every track ends at a cut: a frame that does not follow the one before (the motion
  model's `cut`: an edit, the next of a folder of unrelated stills, or a frame so far on in
  time that most tracks cannot be followed to it).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from scopecli.core import boxes
from scopecli.core.detections import Detections
from scopecli.core.grid import Rect
from scopecli.tracking.motion import MotionModel


class Tracker:
    # defaults, here and for the command line's --match-iou, --max-misses and --max-lost
    MATCH_IOU, MAX_MISSES, MAX_LOST = 0.3, 2, 30

    def __init__(
        self,
        motion: MotionModel,
        match_iou: float = MATCH_IOU,
        max_misses: int = MAX_MISSES,
        max_lost: int = MAX_LOST,
        seen_containment: float = 0.9,
    ) -> None:
        self.motion = motion
        self.match_iou, self.max_misses, self.max_lost = match_iou, max_misses, max_lost
        self.seen_containment = seen_containment
        self.tracks = Detections.empty()
        self.misses = np.zeros(0, dtype=np.int64)
        self.lost = np.zeros(0, dtype=np.int64)
        self.next_id = 1
        self.cut = False  # the last frame advanced to did not follow the one before; every track ended
        self.frame: np.ndarray | None = None

    def _keep(self, mask: np.ndarray) -> None:
        self.motion.forget(self.tracks.tracker_id[~mask])
        self.tracks, self.misses, self.lost = self.tracks[mask], self.misses[mask], self.lost[mask]

    def advance(self, frame: np.ndarray, prepared: object = None, forecast: object = None) -> Detections:
        """Move all tracks to `frame`; end those lost or gone out of view. Returns live tracks.
        `prepared`: the motion model's `prepare(frame)`, if it was done ahead; `forecast`: what
        the job `forecast(frame)` gave, if one ran."""
        self.frame = frame
        moved, seen = self.motion.advance(frame, self.tracks.tracker_id, self.tracks.xyxy, prepared, forecast)
        self.tracks.xyxy = moved
        self.lost = np.where(seen, 0, self.lost + 1)
        self.cut = self.motion.cut
        if self.cut:  # a frame of another scene: no box of the last one says anything about it
            self._keep(np.zeros(len(self.tracks), dtype=bool))
        h, w = frame.shape[:2]
        c = self.tracks.center
        inside = (c[:, 0] >= 0) & (c[:, 0] < w) & (c[:, 1] >= 0) & (c[:, 1] < h)
        self._keep(inside & (self.lost <= self.max_lost))
        return self.tracks

    def forecast(self, frame: np.ndarray, prepared: object = None) -> Callable[[], object] | None:
        """The motion of the tracks as they stand now to `frame` (the next frame), as a job to
        run on another thread while this frame is planned, detected and updated; None if the
        motion model has nothing to do ahead. `advance` keeps what still holds after the
        update (on a frame without detections, all of it) and redoes the rest."""
        return self.motion.forecast(frame, self.tracks.tracker_id, self.tracks.xyxy, prepared)

    def update(self, detections: Detections | None, regions: Sequence[Rect] = ()) -> Detections:
        """Associate this frame's detections (frame pixels) with the tracks; `regions` are the
        rectangles the detector looked at. Returns the tracks, boxes clipped to the frame."""
        if detections is not None:
            self._associate(detections, regions)
        h, w = self.frame.shape[:2]
        out = self.tracks[np.arange(len(self.tracks))]  # a copy: writers keep it after later updates
        out.xyxy = boxes.clip_xyxy(out.xyxy, w, h)
        return out

    def _associate(self, dets: Detections, regions: Sequence[Rect]) -> None:
        t, d = boxes.match(self.tracks.xyxy, dets.xyxy, self.match_iou)
        matched = np.zeros(len(self.tracks), dtype=bool)
        matched[t] = True
        self.tracks.xyxy[t] = dets.xyxy[d]
        self.tracks.class_id[t] = dets.class_id[d]
        self.tracks.confidence[t] = dets.confidence[d]
        self.misses[t], self.lost[t] = 0, 0
        self.motion.anchor(self.frame, self.tracks.tracker_id[t], dets.xyxy[d])

        seen = np.zeros(len(self.tracks), dtype=bool)
        for rect in regions:
            seen |= boxes.containment(self.tracks.xyxy, rect) >= self.seen_containment
        self.misses = np.where(seen & ~matched, self.misses + 1, self.misses)
        self._keep(self.misses < self.max_misses)

        fresh = np.ones(len(dets), dtype=bool)
        fresh[d] = False
        new = dets[fresh]
        new.tracker_id = np.arange(self.next_id, self.next_id + len(new), dtype=np.int64)
        self.next_id += len(new)
        self.motion.anchor(self.frame, new.tracker_id, new.xyxy)
        self.tracks = Detections.merge([self.tracks, new])
        self.misses = np.concatenate([self.misses, np.zeros(len(new), dtype=np.int64)])
        self.lost = np.concatenate([self.lost, np.zeros(len(new), dtype=np.int64)])

"""Multi-object tracking between sparse detections.

`advance(frame)` moves every live track to the new frame with the motion model;
`update(detections, regions)` folds in whatever the detector saw this frame. A frame without
detection is the common case here (the policy skips most frames), so it is simply
`update(None)`: tracks keep the boxes the motion model gave them.

Lifecycle, in source frames:
- a detection that matches no track starts one with a new id;
- a track matched by a detection takes the detection's box, class and score; the score it
  reports halves every `score_half_life` frames the flow carries it without one (below);
- a track lying inside a region the detector just looked at, that no detection matched, is
  counted a miss; `max_misses` misses in a row end it (the detector should have seen it);
- a track the motion model cannot see for `max_lost` frames in a row ends (tracker failure);
- a track whose centre leaves the frame ends;
- every track ends at a cut: a frame that does not follow the one before (the motion
  model's `cut`: an edit, the next of a folder of unrelated stills, or a frame so far on in
  time that most tracks cannot be followed to it);
- while the tracks are stale, every frame is a cut (below).

Stale tracks. The motion model tells a frame too far on in time only by the tracks it cannot
follow, and only of 8 tracks or more (`motion.FOLLOW_TRACKS`). With fewer, or where the boxes
follow because the ground under them does (a hovering camera over a time-lapse: a box left
by its car still finds its patch of road), every box lies where its vehicle was, not where it
is, and the vehicles that arrived wait for their tile's turn. Looks tell it: between frames
of video a look at a tile finds a vehicle under most of the boxes it holds; between frames
seconds apart, under few. So the tracks are stale when, of the boxes that the tile looks of
the last STALE_LOOKS looks held (STALE_TRACKS or more), a detection matched fewer than
STALE_SHARE, or when the motion model's last cut was such a frame (`lapse`); and while they
are, every frame is a cut, looked at whole, and the boxes the flow carried to it are checked
against its tile looks all the same, which ends it when HELD_SHARE of them hold their
vehicles again: a higher bar, since a parked car's box holds in a time-lapse too (with three
quarters, a look at a tile of mostly parked cars ended it on synthetic time-lapses), while
between frames of video nearly every box carried one frame does (0.88 to 1.0, stale forced
on the validation sequences). On scout's validation sequences and KIT MOS (budgets 0.05 to
0.25) the lowest share over two looks is 0.44, on a 4K scene whose vehicles the detector
finds least; on the time-lapse DJI_0005 it is 0 (0 of 4). A box the motion model found
only by a search (a new track lost from "no motion", `motion.FlowMotion._search`) is judged
where it was, and as not matched: in a time-lapse the search puts it on another car, and
counted where it went it ended stale tracks early (synthetic time-lapse, AP@0.5 0.708 to 0.494).
Only boxes a detection set within FRESH frames are judged: carried longer, boxes drift off
their vehicles in video too (scout at 0.1 on its procedural validation scenes: a look found a
vehicle under 0.94-1.0 of the boxes set within 30 frames, under 0.55 and 0.68 of those set
more than 60 frames before), and with the ideal detector on the held-out 4K scene at 0.1 calls
a frame, four such boxes found empty beside two others made round-robin's tracks stale for
119 of its 200 frames. The boxes checked at a stale cut were all set a frame before.

Scores of carried boxes. A box the flow carried since a detection set it is less sure to lie
on its vehicle the longer it was carried: under scout at 0.1 calls a frame on its training and
validation sequences, of the boxes set 0-10 frames before 0.92 held a true vehicle (IoU >= 0.5),
of those set 30-60 before 0.75, 60-90 before 0.59, 120 or more 0.33. The score a track reports
is its detection's times 0.5 ** (frames since / SCORE_HALF_LIFE), so that the box files rank
boxes as sure as they are; boxes, tracks and their life do not change. A half-life of 120
frames was chosen on scout's validation sequences against 30, 60 and 240 (AP@0.5 pooled at
0.05, 0.1 and 0.25 calls a frame, `scope eval --budgets`). Over parked cars (fly-overs) boxes
hold far longer, and there it costs a little: up to 0.012 AP@0.5 (README, Trackers).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence

import numpy as np

from scopecli.core import boxes
from scopecli.core.detections import Detections
from scopecli.core.grid import Rect
from scopecli.tracking.motion import MotionModel

STALE_SHARE, HELD_SHARE, STALE_TRACKS, STALE_LOOKS, FRESH = 0.25, 0.9, 4, 2, 30


class Tracker:
    # defaults, here and for the command line's --match-iou, --max-misses, --max-lost and --score-half-life
    MATCH_IOU, MAX_MISSES, MAX_LOST, SCORE_HALF_LIFE = 0.3, 2, 30, 120.0

    def __init__(
        self,
        motion: MotionModel,
        match_iou: float = MATCH_IOU,
        max_misses: int = MAX_MISSES,
        max_lost: int = MAX_LOST,
        score_half_life: float = SCORE_HALF_LIFE,
        seen_containment: float = 0.9,
    ) -> None:
        self.motion = motion
        self.match_iou, self.max_misses, self.max_lost = match_iou, max_misses, max_lost
        self.score_half_life = score_half_life  # frames; 0: scores stay the detection's
        self.seen_containment = seen_containment
        self.tracks = Detections.empty()
        self.misses = np.zeros(0, dtype=np.int64)
        self.lost = np.zeros(0, dtype=np.int64)
        self.since = np.zeros(0, dtype=np.int64)  # frames since a detection set each box
        self.searched = np.zeros(0, dtype=bool)  # boxes the motion model found by a search this frame
        self.judged = np.zeros((0, 4), np.float32)  # the boxes as looks judge them (`advance`)
        self.next_id = 1
        self.cut = False  # the last frame advanced to did not follow the one before; every track ended
        self.stale = False  # boxes say nothing of where their vehicles are now: every frame is a cut
        self.checks: deque[tuple[int, int]] = deque(maxlen=STALE_LOOKS)  # a look's boxes held, matched
        self.carried = self.judged, self.searched  # at a stale cut, the boxes as judged and those searched for
        self.frame: np.ndarray | None = None

    def _keep(self, mask: np.ndarray) -> None:
        self.motion.forget(self.tracks.tracker_id[~mask])
        self.tracks, self.misses, self.lost = self.tracks[mask], self.misses[mask], self.lost[mask]
        self.since, self.searched, self.judged = self.since[mask], self.searched[mask], self.judged[mask]

    def advance(self, frame: np.ndarray, prepared: object = None, forecast: object = None) -> Detections:
        """Move all tracks to `frame`; end those lost or gone out of view. Returns live tracks.
        `prepared`: the motion model's `prepare(frame)`, if it was done ahead; `forecast`: what
        the job `forecast(frame)` gave, if one ran."""
        self.frame = frame
        before = self.tracks.xyxy
        moved, seen = self.motion.advance(frame, self.tracks.tracker_id, before, prepared, forecast)
        self.tracks.xyxy = moved
        self.lost = np.where(seen, 0, self.lost + 1)
        self.since += 1
        # a box found by a search did not follow its patch of ground: looks judge it where it was
        self.searched = self.motion.found
        self.judged = np.where(self.searched[:, None], before, moved)
        if self.motion.lapse:  # too far on: what looks said of the tracks before is past
            self.stale = True
            self.checks.clear()
        self.cut = self.motion.cut or self.stale
        self.carried = (self.judged, self.searched) if self.stale and not self.motion.cut else (moved[:0], self.searched[:0])
        if self.cut:  # another scene, or stale boxes: no box of the last frame says anything about it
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

    def update(self, detections: Detections | None, regions: Sequence[Rect] = (),
               tiles: Sequence[Rect] | None = None) -> Detections:
        """Associate this frame's detections (frame pixels) with the tracks; `regions` are the
        rectangles the detector looked at, `tiles` those of them it saw at its own scale (default:
        all; a whole frame shrunk into it misses small vehicles, so it tells nothing of stale
        boxes). Returns the tracks, boxes clipped to the frame, scores halved every
        `score_half_life` frames since a detection set them."""
        if detections is not None:
            # the boxes judged: at a cut, those the flow carried to it while stale (none at another scene)
            # boxes carried long since a detection set them drift off their vehicles in video too
            boxes_, searched = self.carried if self.cut else (self.judged, self.searched)
            fresh = slice(None) if self.cut else self.since <= FRESH
            self._check(boxes_[fresh], searched[fresh], detections, regions if tiles is None else tiles)
            self._associate(detections, regions)
        h, w = self.frame.shape[:2]
        out = self.tracks[np.arange(len(self.tracks))]  # a copy: writers keep it after later updates
        out.xyxy = boxes.clip_xyxy(out.xyxy, w, h)
        if self.score_half_life > 0:
            out.confidence = (out.confidence * 0.5 ** (self.since / self.score_half_life)).astype(np.float32)
        return out

    def _check(self, xyxy: np.ndarray, searched: np.ndarray, dets: Detections, tiles: Sequence[Rect]) -> None:
        """Count the boxes `xyxy` that the `tiles` looked at hold, and those a detection matches.
        A box `searched` for did not follow its patch of ground and counts as unmatched: the
        search puts it on whatever looks like its vehicle, in a time-lapse often another car."""
        held = self._inside(xyxy, tiles)
        if not held.any():
            return
        b, _ = boxes.match(xyxy[held & ~searched], dets.xyxy, self.match_iou)
        self.checks.append((int(held.sum()), len(b)))
        seen, matched = np.sum(self.checks, axis=0)
        if seen >= STALE_TRACKS:  # stale below one share, held again only above a higher one
            self.stale = bool(matched < (HELD_SHARE if self.stale else STALE_SHARE) * seen)

    def _inside(self, xyxy: np.ndarray, regions: Sequence[Rect]) -> np.ndarray:
        inside = np.zeros(len(xyxy), dtype=bool)
        for rect in regions:
            inside |= boxes.containment(xyxy, rect) >= self.seen_containment
        return inside

    def _associate(self, dets: Detections, regions: Sequence[Rect]) -> None:
        t, d = boxes.match(self.tracks.xyxy, dets.xyxy, self.match_iou)
        matched = np.zeros(len(self.tracks), dtype=bool)
        matched[t] = True
        self.tracks.xyxy[t] = dets.xyxy[d]
        self.tracks.class_id[t] = dets.class_id[d]
        self.tracks.confidence[t] = dets.confidence[d]
        self.misses[t], self.lost[t], self.since[t] = 0, 0, 0
        self.motion.anchor(self.frame, self.tracks.tracker_id[t], dets.xyxy[d])

        seen = self._inside(self.tracks.xyxy, regions)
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
        self.since = np.concatenate([self.since, np.zeros(len(new), dtype=np.int64)])
        self.searched = np.concatenate([self.searched, np.zeros(len(new), dtype=bool)])
        self.judged = np.concatenate([self.judged, new.xyxy])

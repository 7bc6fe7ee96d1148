"""Long videos split into segments (`scope detect --segment-seconds S` on Ray): where each
segment starts and stops, and how the segments' track ids become one set.

Segments start every S seconds and run `OVERLAP_SECONDS` into the next one. Each runs the
whole pipeline from a fresh policy and tracker, so on the overlap two trackers see the same
objects: the later segment's tracks take the ids of the earlier segment's tracks they cover
(IoU >= `MATCH_IOU` on `MIN_VOTES` overlap frames or more, the pairs matched most often
first, one to one), others get new ids. The output
switches from one segment to the next half-way through the overlap, where the later tracker
has had time to find what the earlier one carries.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from scopecli.core import boxes
from scopecli.core.detections import Detections
from scopecli.core.grid import Rect

OVERLAP_SECONDS = 2.0
MATCH_IOU = 0.5
MIN_VOTES = 3  # overlap frames two tracks must share before they are one object


def spans(first: int, stop: int, fps: float, seconds: float, overlap: float = OVERLAP_SECONDS) -> list[tuple[int, int]]:
    """[start, stop) of each segment of frames `first` to `stop`; one segment when it is short."""
    step, extra = max(1, round(seconds * fps)), max(1, round(overlap * fps))
    starts = [s for s in range(first, stop, step) if s == first or s < stop - extra]
    return [(s, min(stop, s + step + extra)) for s in starts[:-1]] + [(starts[-1], stop)]


@dataclass
class Part:
    """What a segment's task returns: each frame's tracks and the regions looked at."""

    first: int
    stop: int
    frames: list[tuple[int, Detections, list[Rect]]] = field(default_factory=list)


def _relabel(tracks: Detections, ids: dict[int, int]) -> Detections:
    new = np.array([ids[int(t)] for t in tracks.tracker_id], np.int64)
    return Detections(tracks.xyxy, tracks.confidence, tracks.class_id, new, tracks.data)


def _votes(earlier: dict[int, Detections], later: dict[int, Detections]) -> Counter:
    """(later id, earlier id) -> overlap frames on which the two tracks are matched."""
    votes: Counter = Counter()
    for index in sorted(set(earlier) & set(later)):
        a, b = earlier[index], later[index]
        if not len(a) or not len(b):
            continue
        iou = boxes.iou(b.xyxy, a.xyxy)
        for r, c in zip(*linear_sum_assignment(-iou)):
            if iou[r, c] >= MATCH_IOU:
                votes[int(b.tracker_id[r]), int(a.tracker_id[c])] += 1
    return votes


def stitch(parts: list[Part]) -> list[tuple[int, Detections, list[Rect]]]:
    """One sequence of frames with one set of ids, from segments in order."""
    out = list(parts[0].frames)
    next_id = 1 + max((int(tracks.tracker_id.max()) for _, tracks, _ in out if len(tracks)), default=0)
    for later in parts[1:]:
        earlier = {index: tracks for index, tracks, _ in out if index >= later.first}
        local = {index: tracks for index, tracks, _ in later.frames}
        ids: dict[int, int] = {}
        taken: set[int] = set()
        for (mine, theirs), n in sorted(_votes(earlier, local).items(), key=lambda kv: -kv[1]):
            if n >= MIN_VOTES and mine not in ids and theirs not in taken:
                ids[mine] = theirs
                taken.add(theirs)
        for _, tracks, _ in later.frames:  # new objects get new ids, in order of appearance
            for t in tracks.tracker_id:
                if int(t) not in ids:
                    ids[int(t)] = next_id
                    next_id += 1
        handover = later.first + (out[-1][0] + 1 - later.first) // 2
        out = [f for f in out if f[0] < handover] + [(i, _relabel(d, ids), r) for i, d, r in later.frames if i >= handover]
    return out

"""Box geometry on (N, 4) xyxy arrays: overlaps, non-maximum suppression, greedy merging."""

from __future__ import annotations

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from scopecli.core.detections import Detections


def cxcywh_to_xyxy(b: np.ndarray) -> np.ndarray:
    """(N, 4+) centre, width, height -> (N, 4) corners: the box form most detector heads emit."""
    return np.concatenate([b[:, :2] - b[:, 2:4] / 2, b[:, :2] + b[:, 2:4] / 2], axis=1)


def area(xyxy: np.ndarray) -> np.ndarray:
    return np.clip(xyxy[:, 2] - xyxy[:, 0], 0, None) * np.clip(xyxy[:, 3] - xyxy[:, 1], 0, None)


def intersection(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise intersection areas, shape (len(a), len(b))."""
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    wh = np.clip(rb - lt, 0, None)
    return wh[..., 0] * wh[..., 1]


def iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    inter = intersection(a, b)
    union = area(a)[:, None] + area(b)[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-9), 0.0)


def ios(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Intersection over the smaller box: 1.0 when one box lies inside the other.

    This is the overlap SAHI uses to merge the two halves of an object cut by a tile border,
    where IoU is low because each half is small.
    """
    inter = intersection(a, b)
    smaller = np.minimum(area(a)[:, None], area(b)[None, :])
    return np.where(smaller > 0, inter / np.maximum(smaller, 1e-9), 0.0)


def containment(boxes: np.ndarray, region: tuple[float, float, float, float]) -> np.ndarray:
    """Fraction of each box's area that lies inside `region` (x0, y0, x1, y1)."""
    inter = intersection(boxes, np.asarray([region], dtype=np.float32))[:, 0]
    return np.where(area(boxes) > 0, inter / np.maximum(area(boxes), 1e-9), 0.0)


def nms(dets: Detections, iou_threshold: float = 0.45) -> Detections:
    """Class-aware greedy non-maximum suppression; keeps the highest-scoring box of each cluster."""
    return dets[nms_indices(dets, iou_threshold)]


def nms_indices(dets: Detections, iou_threshold: float = 0.45) -> np.ndarray:
    """The rows `nms` keeps, in their original order. OpenCV's batched NMS: each class apart,
    a box suppressed by a higher-scoring one (ties: the earlier) overlapping it by IoU above
    the threshold. The same boxes as a numpy loop over the IoU matrix, 13x faster at 1200 boxes
    (benchmarks/bench_nms.py)."""
    if len(dets) < 2:
        return np.arange(len(dets))
    xywh = np.concatenate([dets.xyxy[:, :2], dets.xyxy[:, 2:] - dets.xyxy[:, :2]], 1).astype(np.float64)
    keep = cv2.dnn.NMSBoxesBatched(xywh, dets.confidence, dets.class_id.astype(np.int32), -1.0, iou_threshold)
    return np.sort(np.asarray(keep, np.int64).reshape(-1))


def _class_offset(dets: Detections) -> np.ndarray:
    """Shift each class to its own region of the plane so one pass works per class (in
    float64: in float32 an offset of class 66 x 1285 px blurs the boxes by 0.01 px)."""
    if not len(dets):
        return dets.xyxy
    span = float(dets.xyxy.max()) + 1.0
    return dets.xyxy.astype(np.float64) + (dets.class_id.astype(np.float64) * span)[:, None]


def greedy_merge(dets: Detections, ios_threshold: float = 0.5, cut: np.ndarray | None = None) -> Detections:
    """Greedy non-maximum merging (SAHI's GREEDYNMM with IoS), class-aware.

    In score order, each surviving box absorbs every lower-scoring box of its class that
    overlaps it by more than `ios_threshold` (intersection over the smaller box): the merged
    box is the union, the score the highest. This rejoins objects cut by tile borders.
    `cut` (N,) limits merging to pairs where one box touches an inner tile border: IoS is 1.0
    for any small box inside a large one, so unrestricted merging lets one loose box swallow
    the small objects under it. Two cut boxes also merge when they touch across a border and
    overlap along it: without tile overlap, the halves of a cut object barely intersect.
    """
    if len(dets) < 2:
        return dets
    order = np.argsort(-dets.confidence, kind="stable")
    boxes = dets.xyxy[order].copy()
    shifted = _class_offset(dets)[order]
    overlaps = ios(shifted, shifted) > ios_threshold
    if cut is not None:
        c = np.asarray(cut, dtype=bool)[order]
        overlaps &= c[:, None] | c[None, :]
        overlaps |= _abutting(shifted, ios_threshold) & c[:, None] & c[None, :]
    absorbed = np.zeros(len(order), dtype=bool)
    keep = []
    for i in range(len(order)):
        if absorbed[i]:
            continue
        members = np.flatnonzero(~absorbed & overlaps[i])
        members = members[members > i]
        if len(members):
            group = boxes[np.append(members, i)]
            boxes[i] = [group[:, 0].min(), group[:, 1].min(), group[:, 2].max(), group[:, 3].max()]
            absorbed[members] = True
        keep.append(i)
    keep_arr = np.asarray(keep)
    out = dets[order[keep_arr]]
    out.xyxy = boxes[keep_arr]
    return out


def _abutting(xyxy: np.ndarray, threshold: float, gap: float = 2.0) -> np.ndarray:
    """Pairs within `gap` px of each other on one axis that overlap by more than `threshold`
    of the shorter extent on the other: the two sides of one object split by a border."""

    def spans(lo: int, hi: int) -> tuple[np.ndarray, np.ndarray]:
        a0, a1 = xyxy[:, lo], xyxy[:, hi]
        overlap = np.minimum(a1[:, None], a1[None]) - np.maximum(a0[:, None], a0[None])
        shorter = np.minimum((a1 - a0)[:, None], (a1 - a0)[None])
        return overlap, np.where(shorter > 0, overlap / np.maximum(shorter, 1e-9), 0.0)

    ox, fx = spans(0, 2)
    oy, fy = spans(1, 3)
    return ((ox > -gap) & (fy > threshold)) | ((oy > -gap) & (fx > threshold))


def touches_border(xyxy: np.ndarray, rect: tuple[int, int, int, int], frame_wh: tuple[int, int],
                   margin: float = 2.0) -> np.ndarray:
    """Boxes that touch an edge of `rect` lying inside the frame: objects the crop may have cut."""
    x0, y0, x1, y1 = rect
    w, h = frame_wh
    return (
        ((xyxy[:, 0] <= x0 + margin) & (x0 > 0))
        | ((xyxy[:, 1] <= y0 + margin) & (y0 > 0))
        | ((xyxy[:, 2] >= x1 - margin) & (x1 < w))
        | ((xyxy[:, 3] >= y1 - margin) & (y1 < h))
    )


def clip(dets: Detections, width: int, height: int) -> Detections:
    """Clip boxes to the image and drop those left with no area."""
    xyxy = clip_xyxy(dets.xyxy, width, height)
    out = Detections(xyxy, dets.confidence, dets.class_id, dets.tracker_id)
    return out[area(xyxy) > 0]


def clip_xyxy(xyxy: np.ndarray, width: float, height: float) -> np.ndarray:
    """A clipped copy of (N, 4) boxes."""
    out = xyxy.reshape(-1, 4).copy()
    out[:, [0, 2]] = np.clip(out[:, [0, 2]], 0, width)
    out[:, [1, 3]] = np.clip(out[:, [1, 3]], 0, height)
    return out


def match(a: np.ndarray, b: np.ndarray, min_iou: float) -> tuple[np.ndarray, np.ndarray]:
    """The one-to-one pairing of boxes `a` with boxes `b` of largest total IoU (Hungarian
    assignment), keeping pairs that overlap at least `min_iou`: indices into a and into b."""
    if not len(a) or not len(b):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    overlap = iou(a, b)
    rows, cols = linear_sum_assignment(-overlap)
    good = overlap[rows, cols] >= min_iou
    return rows[good], cols[good]

"""Detection and tracking metrics, by the tools the field scores with.

- `coco_ap`: AP@0.5 and AP@[.5:.95] by pycocotools, up to 500 detections per frame (crowded
  aerial frames exceed COCO's default 100), class-agnostic (detector classes and dataset
  categories rarely share names). Ignore regions enter as `iscrowd` annotations, so a
  detection inside one counts as neither hit nor false positive.
- `per_class_ap50`: AP@0.5 per category, where the detector names the dataset's categories.
- `mot_metrics`: MOTA and IDF1 by motmetrics, on IoU >= 0.5; `hota`: HOTA, DetA, AssA.
- `tracked` and `discovery`: which true objects a track covers (IoU >= 0.5) frame by frame,
  the share of object-frames covered (with the ideal detector: the policy's recall through
  the real tracker), and how many frames each object waits from its first labelled frame to
  its first covered one.
- `best_f1_threshold` and `recall_by_size`: a detector's calibration and where it fails.
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Callable

import numpy as np
from scipy.optimize import linear_sum_assignment

from scopecli.core import boxes
from scopecli.core.detections import Detections
from scopecli.core.truth import FrameTruth

F1_THRESHOLDS = np.arange(0.1, 0.81, 0.05)  # the score thresholds best_f1_threshold tries


def coco_ap(truth: list[FrameTruth], predictions: list[Detections], max_dets: int = 500) -> dict[str, object]:
    """AP@0.5, AP@[.5:.95] and the precision-recall curve at IoU 0.5, class-agnostic."""
    recall_axis = np.linspace(0, 1, 101)
    ev = _coco_eval(truth, predictions, lambda t: np.ones(len(t), np.int64), lambda p: np.ones(len(p), np.int64),
                    ["object"], max_dets)
    if ev is None:
        return {"AP50": 0.0, "AP": 0.0, "recall": recall_axis, "precision": np.zeros(101)}
    precision = np.clip(ev.eval["precision"][0, :, 0, 0, -1], 0, None)
    return {"AP50": float(max(ev.stats[1], 0)), "AP": float(max(ev.stats[0], 0)), "recall": recall_axis,
            "precision": precision}


def per_class_ap50(truth: list[FrameTruth], predictions: list[Detections], names: list[str],
                   max_dets: int = 500) -> dict[str, float]:
    """AP@0.5 of each dataset category the detector also names (by name, case apart): its true
    boxes against the detections of that class, as VisDrone-style benchmarks score. A category
    the detector has no class for is left out, not scored 0."""
    present = {str(c).lower() for t in truth for c in t.category}
    categories = list(dict.fromkeys(n for n in names if n.lower() in present))  # the detector's order and spelling
    lower = {c.lower(): k + 1 for k, c in enumerate(categories)}
    detector_to_category = np.array([lower.get(n.lower(), 0) for n in names] or [0])
    if not categories:
        return {}
    def scored(p: Detections) -> np.ndarray:  # a class id the names do not hold (negative too) is not scored
        known = (p.class_id >= 0) & (p.class_id < len(names))
        return np.where(known, detector_to_category[np.clip(p.class_id, 0, len(detector_to_category) - 1)], 0)

    ev = _coco_eval(truth, predictions, lambda t: np.array([lower.get(str(c).lower(), 0) for c in t.category], np.int64),
                    scored, categories, max_dets)
    if ev is None:
        return {c: 0.0 for c in categories}
    precision = ev.eval["precision"][0, :, :, 0, -1]  # IoU 0.5: recall x category
    return {c: float(max(precision[:, k][precision[:, k] > -1].mean(), 0)) if (precision[:, k] > -1).any() else 0.0
            for k, c in enumerate(categories)}


def _coco_eval(truth, predictions, truth_ids: Callable, prediction_ids: Callable, categories: list[str],
               max_dets: int):
    """pycocotools' evaluation of these boxes, category ids (1-based; 0: not scored) from the
    two callables; ignore regions are crowd boxes of every category. None when nothing to score."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    images, anns, results = [], [], []
    for i, (t, p) in enumerate(zip(truth, predictions), 1):
        images.append({"id": i, "width": 1, "height": 1})
        ids = truth_ids(t)
        boxes_here = [(b, 0, int(c)) for b, c in zip(t.xyxy, ids) if c] + \
            [(b, 1, k + 1) for b in t.ignore for k in range(len(categories))]
        for b, crowd, c in boxes_here:
            x0, y0, x1, y1 = map(float, b)
            anns.append({"id": len(anns) + 1, "image_id": i, "category_id": c, "bbox": [x0, y0, x1 - x0, y1 - y0],
                         "area": (x1 - x0) * (y1 - y0), "iscrowd": crowd})
        for (x0, y0, x1, y1), s, c in zip(p.xyxy.tolist(), p.confidence.tolist(), prediction_ids(p).tolist()):
            if c:
                results.append({"image_id": i, "category_id": int(c), "bbox": [x0, y0, x1 - x0, y1 - y0], "score": s})
    if not results or not any(a["iscrowd"] == 0 for a in anns):
        return None
    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO()
        gt.dataset = {"images": images, "annotations": anns,
                      "categories": [{"id": k + 1, "name": c} for k, c in enumerate(categories)]}
        gt.createIndex()
        ev = COCOeval(gt, gt.loadRes(results), "bbox")
        ev.params.maxDets = [1, 100, max_dets]
        ev.params.areaRng, ev.params.areaRngLbl = [[0, 1e10]], ["all"]
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    return ev


def tiled_detections(detector: Callable[[list[np.ndarray]], list[Detections]], images: list[np.ndarray],
                     tile: tuple[int, int]) -> list[Detections]:
    """A detector run as `tiles` runs it: each image cut into the auto grid's native-resolution
    tiles for a detector of that `tile` (`core.grid.grid_for`), the boxes of the tiles merged back."""
    from scopecli.pipeline import GridSpec, detect_regions

    return [detect_regions(image, GridSpec(tile=tile).build(image.shape[1], image.shape[0], "image", check=False).tiles,
                           detector) for image in images]


def best_f1_threshold(truth: list[FrameTruth], found: list[Detections],
                      thresholds: np.ndarray = F1_THRESHOLDS) -> tuple[float, float]:
    """The score threshold with the best F1 at IoU 0.5 (each true box matched once, best
    scores first; detections mostly inside ignore regions count as neither), and that F1:
    the threshold a detector's boxes should be cut at when only boxes above it are kept."""
    scores, hits, positives = [], [], 0
    for t, d in zip(truth, found):
        positives += len(t.xyxy)
        order = np.argsort(-d.confidence)
        overlap = boxes.iou(d.xyxy[order], t.xyxy) if len(t.xyxy) and len(d) else np.zeros((len(d), len(t.xyxy)))
        ignored = np.zeros(len(d), bool)
        for r in t.ignore:
            ignored |= boxes.containment(d.xyxy[order], tuple(r)) >= 0.5
        free = np.ones(len(t.xyxy), bool)
        for i in range(len(order)):
            best = int(np.argmax(np.where(free, overlap[i], -1))) if free.any() else -1
            hit = best >= 0 and overlap[i, best] >= 0.5
            if hit:
                free[best] = False
            if hit or not ignored[i]:
                scores.append(float(d.confidence[order[i]]))
                hits.append(hit)
    s, h = np.array(scores), np.array(hits, bool)
    f1 = [2 * (h & (s >= c)).sum() / max((s >= c).sum() + positives, 1) for c in thresholds]
    best = int(np.argmax(f1))
    return round(float(thresholds[best]), 2), float(f1[best])


SIZE_EDGES = (0, 8, 12, 16, 24, 32, 48, 64, 96, 128, 192)  # px, longest side at the detector's input


def recall_by_size(truth: list[FrameTruth], found: list[Detections], scales: list[float], conf: float,
                   edges: tuple[int, ...] = SIZE_EDGES) -> dict[str, list]:
    """A detector's recall per object size: the share of true boxes that a detection with at
    least `conf` overlaps by IoU >= 0.5, binned by the box's longest side at the detector's
    input (frame px times the frame's `scales`, input over tile). Ignore regions do not count."""
    hits, totals = np.zeros(len(edges), int), np.zeros(len(edges), int)
    for t, d, s in zip(truth, found, scales):
        if not len(t.xyxy):
            continue
        d = d[d.confidence >= conf]
        hit = boxes.iou(t.xyxy, d.xyxy).max(1) >= 0.5 if len(d) else np.zeros(len(t.xyxy), bool)
        side = np.maximum(t.xyxy[:, 2] - t.xyxy[:, 0], t.xyxy[:, 3] - t.xyxy[:, 1]) * s
        bins = np.searchsorted(edges, side, side="right") - 1
        np.add.at(totals, bins, 1)
        np.add.at(hits, bins, hit.astype(int))
    return {"edges_px": list(edges), "recall": [round(h / n, 4) if n else None for h, n in zip(hits.tolist(), totals.tolist())],
            "boxes": totals.tolist(), "conf": float(conf)}


def _outside_ignore(t: FrameTruth, p: Detections) -> Detections:
    """The tracks a frame is scored on: those inside an ignore region count neither way."""
    keep = np.ones(len(p), bool)
    for r in t.ignore:
        keep &= boxes.containment(p.xyxy, tuple(r)) < 0.5
    return p[keep]


def mot_metrics(truth: list[list[FrameTruth]], predictions: list[list[Detections]]) -> dict[str, float]:
    """MOTA and IDF1 over all sequences (IoU >= 0.5), and HOTA with its DetA and AssA."""
    import motmetrics as mm

    accs = []
    for seq_truth, seq_pred in zip(truth, predictions):
        acc = mm.MOTAccumulator(auto_id=True)
        for t, p in zip(seq_truth, seq_pred):
            p = _outside_ignore(t, p)
            distance = 1 - boxes.iou(t.xyxy, p.xyxy) if len(t.xyxy) and len(p) else np.zeros((len(t.xyxy), len(p)))
            acc.update(t.ids.tolist(), p.tracker_id.tolist(), np.where(distance <= 0.5, distance, np.nan))
        accs.append(acc)
    summary = mm.metrics.create().compute_many(accs, metrics=["mota", "idf1"], generate_overall=True)
    row = summary.loc["OVERALL"]
    return {"MOTA": float(row["mota"]), "IDF1": float(row["idf1"]), **hota(truth, predictions)}


HOTA_ALPHAS = np.arange(0.05, 0.96, 0.05)  # the IoU thresholds HOTA averages over


def hota(truth: list[list[FrameTruth]], predictions: list[list[Detections]]) -> dict[str, float]:
    """HOTA (Luiten et al., IJCV 2021) as TrackEval computes it, over all sequences: detection
    (DetA) and association (AssA) accuracy at each IoU threshold alpha, HOTA = sqrt(DetA *
    AssA), averaged over the alphas. Matching per frame is Hungarian on IoU weighted by how
    well the two ids align over the whole sequence, so a track that follows one object
    throughout wins over one that touches it once.

    Written here (about 40 lines) rather than taken from TrackEval, whose package needs
    `opencv-python`, which would replace the OpenCV build scope runs on."""
    tp, fn, fp, assoc = (np.zeros(len(HOTA_ALPHAS)) for _ in range(4))
    for seq_truth, seq_pred in zip(truth, predictions):
        frames = [(t.ids, p.tracker_id, boxes.iou(t.xyxy, p.xyxy) if len(t.xyxy) and len(p) else
                   np.zeros((len(t.xyxy), len(p))))
                  for t, p in ((t, _outside_ignore(t, p)) for t, p in zip(seq_truth, seq_pred))]
        gt_ids = np.unique(np.concatenate([f[0] for f in frames] + [np.zeros(0, np.int64)])).astype(np.int64)
        tr_ids = np.unique(np.concatenate([f[1] for f in frames] + [np.zeros(0, np.int64)])).astype(np.int64)
        frames = [(np.searchsorted(gt_ids, g), np.searchsorted(tr_ids, r), sim) for g, r, sim in frames]
        gt_count, tr_count = np.zeros(len(gt_ids)), np.zeros(len(tr_ids))
        potential = np.zeros((len(gt_ids), len(tr_ids)))
        for g, r, sim in frames:  # how well each pair of ids aligns over the sequence
            gt_count[g] += 1
            tr_count[r] += 1
            if sim.size:
                denominator = sim.sum(0, keepdims=True) + sim.sum(1, keepdims=True) - sim
                potential[np.ix_(g, r)] += np.divide(sim, denominator, out=np.zeros_like(sim),
                                                     where=denominator > np.finfo(float).eps)
        alignment = potential / np.maximum(gt_count[:, None] + tr_count[None, :] - potential, 1e-12)
        matches = np.zeros((len(HOTA_ALPHAS), len(gt_ids), len(tr_ids)))
        for g, r, sim in frames:
            fn += len(g)
            fp += len(r)
            if not sim.size:
                continue
            rows, cols = linear_sum_assignment(-(alignment[np.ix_(g, r)] * sim))
            for a, alpha in enumerate(HOTA_ALPHAS):
                hit = sim[rows, cols] >= alpha - np.finfo(float).eps
                tp[a] += hit.sum()
                fn[a] -= hit.sum()
                fp[a] -= hit.sum()
                matches[a, g[rows[hit]], r[cols[hit]]] += 1
        for a in range(len(HOTA_ALPHAS)):
            union = gt_count[:, None] + tr_count[None, :] - matches[a]
            assoc[a] += (matches[a] * matches[a] / np.maximum(union, 1)).sum()
    det_a = tp / np.maximum(tp + fn + fp, 1)
    ass_a = assoc / np.maximum(tp, 1)
    return {"HOTA": float(np.sqrt(det_a * ass_a).mean()), "DetA": float(det_a.mean()), "AssA": float(ass_a.mean())}


# --- running policies over sequences -------------------------------------------------------


def covered(t: FrameTruth, p: Detections, iou: float = 0.5) -> np.ndarray:
    """Which of a frame's true objects some track overlaps by at least `iou`."""
    if not len(t.xyxy) or not len(p):
        return np.zeros(len(t.xyxy), bool)
    return boxes.iou(t.xyxy, p.xyxy).max(1) >= iou


def discovery(truth: list[list[FrameTruth]], predictions: list[list[Detections]]) -> dict[str, float]:
    """The share of true object-frames a track covers (`tracked`), and the discovery latency:
    per object (its id, per sequence), the frames from its first labelled frame to the first
    frame a track covers it; an object never covered waits until its last labelled frame, one
    past it (its wait is then longer than its life, as the policy made it). Median and 90th
    percentile over objects (`latency_median`, `latency_p90`)."""
    hits = total = 0
    waits: list[int] = []
    for seq_truth, seq_pred in zip(truth, predictions):
        first: dict[int, int] = {}
        found: dict[int, int] = {}
        last: dict[int, int] = {}
        for i, (t, p) in enumerate(zip(seq_truth, seq_pred)):
            hit = covered(t, p)
            hits, total = hits + int(hit.sum()), total + len(hit)
            for obj, h in zip(t.ids.tolist(), hit.tolist()):
                first.setdefault(obj, i)
                last[obj] = i
                if h:
                    found.setdefault(obj, i)
        waits += [found.get(obj, last[obj] + 1) - start for obj, start in first.items()]
    w = np.array(waits or [0], np.float64)
    return {"tracked": hits / total if total else 1.0, "latency_median": float(np.median(w)),
            "latency_p90": float(np.percentile(w, 90))}

"""Scoring policies: detection AP, MOT metrics, and the recall a policy reaches by itself.

- `coco_ap`: AP@0.5 and AP@[.5:.95] by pycocotools, up to 500 detections per frame (crowded
  aerial frames exceed COCO's default 100), class-agnostic (detector classes and dataset
  categories rarely share names). Ignore regions enter as `iscrowd` annotations, so a
  detection inside one counts as neither hit nor false positive.
- `mot_metrics`: MOTA and IDF1 by motmetrics, on IoU >= 0.5.
- `ideal_recall`: the policy alone, with an ideal detector and an ideal tracker (the
  thesis's Table 6.3), by the rules of `ideal` (those ScopeNet trains under): an object
  becomes tracked when a zoom contains it (containment threshold) and stays tracked while
  in view; ignore regions are neither scored nor charged.
- `OraclePolicy` (the upper bound: ground truth names the tile with the most untracked
  objects) and `RandomPolicy` (zooms at a given key-frame ratio), for comparison.
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from scopecli import boxes, observation
from scopecli.datasets import FrameTruth, Sequence
from scopecli.detections import Detections
from scopecli.ideal import IdealTracker
from scopecli.policies import SKIP, Plan, Policy
from scopecli.tiles import TileGrid, busiest_tile, region

CONTAINMENT_THRESHOLDS = (0.5, 0.6, 0.7, 0.8, 0.9, 1.0)


class OraclePolicy(Policy):
    """Zooms into the tile holding the most untracked objects; skips when all are tracked.

    `view` says which true objects are untracked (`untracked_at(frame_index)`) and how much of
    a box a tile must contain (`containment`): the ideal tracker (`ideal.IdealTracker`), or
    the real one (`RealTracked`).
    """

    name = "oracle"

    def __init__(self, view) -> None:
        self.view = view

    def plan(self, frame_index: int, observation: np.ndarray | None) -> Plan:
        best = busiest_tile(self.view.untracked_at(frame_index), self.grid.tiles, self.view.containment)
        return SKIP if best is None else (best,)


class RealTracked:
    """The oracle's view of a real tracker: a true object is tracked when one of the tracks
    overlaps it by IoU >= 0.5; tiles catch at the ideal world's containment."""

    def __init__(self, truth: list[FrameTruth], tracks: Callable[[], np.ndarray], containment: float = 0.5) -> None:
        self.truth, self.tracks, self.containment = truth, tracks, containment

    def untracked_at(self, frame_index: int) -> np.ndarray:
        t, held = self.truth[frame_index].xyxy, self.tracks()
        return t if not len(held) or not len(t) else t[boxes.iou(t, held).max(1) < 0.5]


class RandomPolicy(Policy):
    """Zooms into a uniformly random tile on a random `ratio` of the frames."""

    def __init__(self, ratio: float, seed: int = 0) -> None:
        self.ratio, self.seed = ratio, seed
        self.name = f"random:{ratio:.2f}"

    def reset(self, grid: TileGrid) -> None:
        super().reset(grid)
        self.rng = np.random.default_rng(self.seed)

    def plan(self, frame_index: int, observation: np.ndarray | None) -> Plan:
        return (int(self.rng.integers(len(self.grid))),) if self.rng.random() < self.ratio else SKIP


class Recording(Policy):
    """Wraps a policy to remember the frame it last planned for and its plan: the detector is
    called right after, on the same thread, so this is the frame being detected (frames are
    decoded ahead on another thread, so counting them would run ahead)."""

    def __init__(self, inner: Policy, observe: bool = False) -> None:
        self.inner, self.name, self.observe = inner, inner.name + ("+obs" if observe else ""), observe
        self.needs_observation, self.uses_tiles = inner.needs_observation or observe, inner.uses_tiles
        self.last: Plan = SKIP
        self.index = -1

    def fit(self, grid: TileGrid) -> TileGrid:
        return self.inner.fit(grid)

    @property
    def fallback(self) -> Policy | None:
        return self.inner.fallback

    def reset(self, grid: TileGrid) -> None:
        super().reset(grid)
        self.inner.reset(grid)
        self.needs_observation = self.inner.needs_observation or self.observe

    def plan(self, frame_index: int, observation: np.ndarray | None) -> Plan:
        self.index, self.last = frame_index, self.inner(frame_index, observation)
        return self.last


class IdealDetector:
    """Answers each crop with the true boxes inside it (containment >= 0.5, clipped to it), and
    with the ignore regions inside it: a real detector finds the vehicles there too, and the
    tracker then carries them (marked, unscored), as in the ideal world (`ideal`).

    With `cost`, a real detector also runs on every crop, its answer discarded: the compute of
    that detector with a perfect answer, for speed measurements at a known object count.
    """

    def __init__(self, truth: list[FrameTruth], policy: Recording, cost: Callable | None = None) -> None:
        self.truth, self.policy, self.cost = truth, policy, cost

    def __call__(self, crops: list[np.ndarray]) -> list[Detections]:
        if self.cost is not None:
            self.cost(crops)
        t = self.truth[self.policy.index]
        found = [t.crop(region(self.policy.grid, k)) for k in self.policy.last]
        return [Detections(np.concatenate([f.xyxy, f.ignore]), np.ones(len(f.xyxy) + len(f.ignore)),
                           np.zeros(len(f.xyxy) + len(f.ignore))) for f in found]


@dataclass
class RecallResult:
    recall: dict[float, float]
    keyframe_ratio: float


def ideal_recall(seq: Sequence, make: Callable[[IdealTracker], Policy], grid: TileGrid,
                 obs_size: tuple[int, int] = (640, 360), thresholds=CONTAINMENT_THRESHOLDS) -> RecallResult:
    """Recall of (object, frame) pairs tracked by the ideal tracker (`ideal`) fed by this
    policy's zooms, at each containment threshold.

    `make(world)` builds the policy once; the oracle reads the world, learned policies see
    its marks in their observation.
    """
    recall, keys = {}, 0
    world = IdealTracker()
    policy = make(world)
    planned = policy.fit(grid)
    for c in thresholds:
        world.containment = c
        world.reset()
        policy.reset(planned)
        hit = total = keys = 0
        frames = iter(seq.frames) if policy.needs_observation else None
        for i, t in enumerate(seq.truth):
            world.see(t)
            obs = observation.render(next(frames), world.marks, obs_size) if frames is not None else None
            plan = policy(i, obs)
            keys += bool(plan)
            for k in plan:
                world.zoom(region(planned, k))
            hit += int(world.held.sum())
            total += len(t.ids)
        recall[c] = hit / total if total else 1.0
    return RecallResult(recall, keys / max(len(seq.truth), 1))


def coco_ap(truth: list[FrameTruth], predictions: list[Detections], max_dets: int = 500) -> dict[str, object]:
    """AP@0.5, AP@[.5:.95] and the precision-recall curve at IoU 0.5, class-agnostic."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    images, anns, results = [], [], []
    for i, (t, p) in enumerate(zip(truth, predictions), 1):
        images.append({"id": i, "width": 1, "height": 1})
        for b, crowd in [(b, 0) for b in t.xyxy] + [(b, 1) for b in t.ignore]:
            x0, y0, x1, y1 = map(float, b)
            anns.append({"id": len(anns) + 1, "image_id": i, "category_id": 1, "bbox": [x0, y0, x1 - x0, y1 - y0],
                         "area": (x1 - x0) * (y1 - y0), "iscrowd": crowd})
        for (x0, y0, x1, y1), s in zip(p.xyxy.tolist(), p.confidence.tolist()):
            results.append({"image_id": i, "category_id": 1, "bbox": [x0, y0, x1 - x0, y1 - y0], "score": s})
    recall_axis = np.linspace(0, 1, 101)
    if not results or not any(a["iscrowd"] == 0 for a in anns):
        return {"AP50": 0.0, "AP": 0.0, "recall": recall_axis, "precision": np.zeros(101)}
    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO()
        gt.dataset = {"images": images, "annotations": anns, "categories": [{"id": 1, "name": "object"}]}
        gt.createIndex()
        ev = COCOeval(gt, gt.loadRes(results), "bbox")
        ev.params.maxDets = [1, 100, max_dets]
        ev.params.areaRng, ev.params.areaRngLbl = [[0, 1e10]], ["all"]
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    precision = np.clip(ev.eval["precision"][0, :, 0, 0, -1], 0, None)
    return {"AP50": float(max(ev.stats[1], 0)), "AP": float(max(ev.stats[0], 0)), "recall": recall_axis,
            "precision": precision}


def tiled_detections(detector: Callable[[list[np.ndarray]], list[Detections]], images: list[np.ndarray],
                     tile: tuple[int, int]) -> list[Detections]:
    """A detector run as `tiles` runs it: each image cut into the auto grid's native-resolution
    tiles for a `tile`-sized input (`tiles.grid_for`), the boxes of the tiles merged back."""
    from scopecli.pipeline import GridSpec, detect_regions

    return [detect_regions(image, GridSpec(tile=tile).build(image.shape[1], image.shape[0], "image", check=False).tiles,
                           detector) for image in images]


def best_f1_threshold(truth: list[FrameTruth], found: list[Detections],
                      thresholds: np.ndarray = np.arange(0.1, 0.81, 0.05)) -> tuple[float, float]:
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


def mot_metrics(truth: list[list[FrameTruth]], predictions: list[list[Detections]]) -> dict[str, float]:
    """MOTA and IDF1 over all sequences (IoU >= 0.5); tracks inside ignore regions are dropped."""
    import motmetrics as mm

    accs = []
    for seq_truth, seq_pred in zip(truth, predictions):
        acc = mm.MOTAccumulator(auto_id=True)
        for t, p in zip(seq_truth, seq_pred):
            keep = np.ones(len(p), bool)
            for r in t.ignore:
                keep &= boxes.containment(p.xyxy, tuple(r)) < 0.5
            p = p[keep]
            distance = 1 - boxes.iou(t.xyxy, p.xyxy) if len(t.xyxy) and len(p) else np.zeros((len(t.xyxy), len(p)))
            acc.update(t.ids.tolist(), p.tracker_id.tolist(), np.where(distance <= 0.5, distance, np.nan))
        accs.append(acc)
    summary = mm.metrics.create().compute_many(accs, metrics=["mota", "idf1"], generate_overall=True)
    row = summary.loc["OVERALL"]
    return {"MOTA": float(row["mota"]), "IDF1": float(row["idf1"])}


# --- running policies over sequences -------------------------------------------------------


class _Collect:
    """A writer that keeps each frame's tracks in memory, for scoring."""

    def __init__(self) -> None:
        self.tracks: list[Detections] = []

    def write(self, result) -> None:
        self.tracks.append(result.tracks)


def make_eval_policy(spec: str, view, reference_ratio: float, policy_options: dict | None = None) -> Policy:
    """`oracle` (reading `view`: see `OraclePolicy`), `random[:ratio]`, or any `scope detect`
    policy (`policy_options`: the keyword arguments of `make_policy`: model, providers,
    max_look_gap)."""
    from scopecli.policies import make_policy

    name, _, arg = spec.partition(":")
    if name == "oracle":
        return OraclePolicy(view)
    if name == "random":
        return RandomPolicy(float(arg) if arg else reference_ratio)
    return make_policy(spec, **(policy_options or {}))


@dataclass
class PolicyRun:
    name: str
    tracks: list[list[Detections]]
    stats: object  # pipeline.RunStats, summed over sequences


def run_policy(seqs: list[Sequence], spec: str, detector, make_tracker: Callable, grid_spec, obs_size,
               reference_ratio: float = 0.25, policy_options: dict | None = None) -> PolicyRun:
    """One policy through the real pipeline on every sequence. `detector` is a detector
    callable, or None for the ideal detector (ground truth inside each crop)."""
    from scopecli import pipeline

    total = pipeline.RunStats()
    all_tracks, name = [], spec
    for seq in seqs:
        tracker = make_tracker()
        inner = make_eval_policy(spec, RealTracked(seq.truth, lambda: tracker.tracks.xyxy), reference_ratio, policy_options)
        name = inner.name
        policy = Recording(inner)
        det = detector if detector is not None else IdealDetector(seq.truth, policy)
        collect = _Collect()
        stats = pipeline.run(seq.frames, seq.name, policy, det, tracker, collect, grid_spec, obs_size)
        all_tracks.append(collect.tracks)
        total.add(stats)
    return PolicyRun(name, all_tracks, total)


def score(run: PolicyRun, seqs: list[Sequence]) -> dict[str, object]:
    truth = [t for s in seqs for t in s.truth]
    preds = [p for seq_tracks in run.tracks for p in seq_tracks]
    ap = coco_ap(truth, preds)
    mot = mot_metrics([s.truth for s in seqs], run.tracks)
    summary = run.stats.summary()
    ms = summary["ms_per_frame"]
    return {"policy": run.name, "AP50": ap["AP50"], "AP": ap["AP"], **mot,
            "keyframe_ratio": summary["keyframe_ratio"], "detector_calls_per_frame": summary["detector_calls_per_frame"],
            "megapixels_per_frame": summary["megapixels_per_frame"], "fps": summary["fps"],
            **{f"ms_{k}": v for k, v in ms.items() if k != "observe"}, "pr": ap}


def json_safe(value: object) -> object:
    """`value` with every NaN or infinite number as None (null): JSON has no such numbers, and
    a metric over nothing (MOTA of a sequence without objects: -inf) is undefined, not a value."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if np.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def markdown(rows: list[dict[str, object]], columns: list[tuple[str, str, str]]) -> str:
    """A Markdown table; columns are (key, header, format)."""
    head = "| " + " | ".join(h for _, h, _ in columns) + " |"
    rule = "|" + "|".join("---" for _ in columns) + "|"
    body = ["| " + " | ".join(format(r[k], f) if f else str(r[k]) for k, _, f in columns) + " |" for r in rows]
    return "\n".join([head, rule, *body])


PIPELINE_COLUMNS = [("policy", "policy", ""), ("AP50", "AP@0.5", ".3f"), ("AP", "AP@[.5:.95]", ".3f"),
                    ("MOTA", "MOTA", ".3f"), ("IDF1", "IDF1", ".3f"), ("keyframe_ratio", "key-frames", ".2f"),
                    ("detector_calls_per_frame", "detector calls / frame", ".2f"),
                    ("megapixels_per_frame", "MP / frame", ".3f"), ("fps", "fps", ".1f"),
                    ("ms_decode", "decode ms", ".1f"), ("ms_policy", "policy ms", ".1f"),
                    ("ms_detect", "detect ms", ".1f"), ("ms_track", "track ms", ".1f"), ("ms_write", "write ms", ".1f")]


def recall_rows(seqs: list[Sequence], specs: list[str], grid_of: Callable, obs_size, thresholds=CONTAINMENT_THRESHOLDS,
                policy_options: dict | None = None) -> list[dict[str, object]]:
    """Ideal-detector, ideal-tracker recall per policy: the learned ones given, then the fixed
    tile schedules given (round-robin, interval), round-robin and random at the learned policy's
    key-frame ratio (25% without one), then the oracle; `grid_of(spec)` is each one's grid."""
    learned = [s for s in specs if s.startswith("scopenet")]
    schedules = [s for s in specs if s.partition(":")[0] in ("round-robin", "interval")]
    rows: list[dict[str, object]] = []
    added: dict[str, float] = {}  # spec -> its key-frame ratio: each policy is one row

    def add(spec: str, ratio: float) -> float:
        if spec in added:
            return added[spec]
        results = []
        for seq in seqs:
            grid = grid_of(spec).build(seq.frames.width, seq.frames.height, seq.name)
            results.append((len(seq.truth), ideal_recall(
                seq, lambda world: make_eval_policy(spec, world, ratio, policy_options),
                grid, obs_size, thresholds)))
        frames = sum(n for n, _ in results)
        row: dict[str, object] = {"policy": spec if not spec.startswith("random") else f"random:{ratio:.2f}",
                                  "keyframe_ratio": sum(n * r.keyframe_ratio for n, r in results) / frames}
        for c in thresholds:
            row[f"recall@{c:.1f}"] = sum(n * r.recall[c] for n, r in results) / frames
        rows.append(row)
        added[spec] = float(row["keyframe_ratio"])
        return added[spec]

    def matched(ratio: float) -> str:
        return f"round-robin:{max(1, round(1 / max(ratio, 1e-6)))}"

    reference = 0.25
    for spec in learned:
        reference = max(add(spec, reference), 0.01)  # a policy that never zooms has no ratio to match
        if len(learned) > 1:  # a compute curve (scopenet:P): each point beside round-robin at its ratio
            add(matched(reference), reference)
    for spec in schedules:
        if spec != matched(reference):
            add(spec, reference)
    add(matched(reference), reference)
    add("random", reference)
    add("oracle", reference)
    return rows


def recall_columns(thresholds=CONTAINMENT_THRESHOLDS) -> list[tuple[str, str, str]]:
    return [("policy", "policy", ""), ("keyframe_ratio", "key-frames", ".3f")] + \
           [(f"recall@{c:.1f}", f"recall @{c:.1f}", ".3f") for c in thresholds]


def plot_pr(row: dict[str, object], path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4), dpi=100)
    ax.plot(row["pr"]["recall"], row["pr"]["precision"], lw=2)
    ax.set(xlabel="recall", ylabel="precision", xlim=(0, 1), ylim=(0, 1.02),
           title=f"{row['policy']}: AP@0.5 = {row['AP50']:.3f}")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_recall(rows: list[dict[str, object]], thresholds, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    for r in rows:
        ax.plot(thresholds, [r[f"recall@{c:.1f}"] for c in thresholds], marker="o",
                label=f"{r['policy']} ({r['keyframe_ratio']:.0%} key-frames)")
    ax.set(xlabel="containment threshold", ylabel="recall (ideal detector and tracker)", ylim=(0, 1.02))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)

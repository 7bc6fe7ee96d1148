"""Scoring policies: detection AP, MOT metrics, and the recall a policy reaches by itself.

- `coco_ap`: AP@0.5 and AP@[.5:.95] by pycocotools, up to 500 detections per frame (crowded
  aerial frames exceed COCO's default 100), class-agnostic (detector classes and dataset
  categories rarely share names). Ignore regions enter as `iscrowd` annotations, so a
  detection inside one counts as neither hit nor false positive.
- `mot_metrics`: MOTA and IDF1 by motmetrics, on IoU >= 0.5.
- `ideal_recall`: the policy alone, with an ideal detector and an ideal tracker (the
  thesis's Table 6.3): an object becomes tracked when a zoom contains it (containment
  threshold) and stays tracked while in view.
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
from scopecli.policies import SKIP, Plan, Policy
from scopecli.tiles import TileGrid, busiest_tile, region

CONTAINMENT_THRESHOLDS = (0.5, 0.6, 0.7, 0.8, 0.9, 1.0)


class OraclePolicy(Policy):
    """Zooms into the tile holding the most untracked objects; skips when all are tracked.

    `tracked()` gives the boxes tracked now (the real tracker's, or the ideal tracker's); a
    true object counts as tracked when one of them overlaps it by IoU >= 0.5.
    """

    name = "oracle"

    def __init__(self, truth: list[FrameTruth], tracked: Callable[[], np.ndarray], containment: float = 1.0) -> None:
        self.truth, self.tracked, self.containment = truth, tracked, containment

    def plan(self, frame_index: int, observation: np.ndarray | None) -> Plan:
        t = self.truth[frame_index].xyxy
        held = self.tracked()
        untracked = t if not len(held) else t[boxes.iou(t, held).max(1) < 0.5] if len(t) else t
        best = busiest_tile(untracked, self.grid.tiles, self.containment)
        return SKIP if best is None else (best,)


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
    """Answers each crop with the true boxes inside it (containment >= 0.5, clipped to it).

    With `cost`, a real detector also runs on every crop, its answer discarded: the compute of
    that detector with a perfect answer, for speed measurements at a known object count.
    """

    def __init__(self, truth: list[FrameTruth], policy: Recording, cost: Callable | None = None) -> None:
        self.truth, self.policy, self.cost = truth, policy, cost

    def __call__(self, crops: list[np.ndarray]) -> list[Detections]:
        if self.cost is not None:
            self.cost(crops)
        t = self.truth[self.policy.index]
        found = [t.crop(region(self.policy.grid, k)).xyxy for k in self.policy.last]
        return [Detections(xyxy, np.ones(len(xyxy)), np.zeros(len(xyxy))) for xyxy in found]


@dataclass
class RecallResult:
    recall: dict[float, float]
    keyframe_ratio: float


def ideal_recall(seq: Sequence, make: Callable[[Callable[[], np.ndarray]], Policy], grid: TileGrid,
                 obs_size: tuple[int, int] = (640, 360), thresholds=CONTAINMENT_THRESHOLDS) -> RecallResult:
    """Recall of (object, frame) pairs tracked by an ideal tracker fed by this policy's zooms.

    `make(tracked)` builds the policy; `tracked()` returns the boxes tracked now (an oracle
    reads it, learned policies see them as marks in their observation).
    """
    recall, keys = {}, 0
    current = {"boxes": np.zeros((0, 4), np.float32)}
    policy = make(lambda: current["boxes"])  # built and fitted once; reset for each threshold
    planned = policy.fit(grid)
    for c in thresholds:
        tracked_ids: set[int] = set()
        current["boxes"] = np.zeros((0, 4), np.float32)
        policy.reset(planned)
        hit = total = keys = 0
        frames = iter(seq.frames) if policy.needs_observation else None
        for i, t in enumerate(seq.truth):
            present = {int(v) for v in t.ids}
            tracked_ids &= present  # an object that leaves the view is no longer tracked
            mask = np.isin(t.ids, list(tracked_ids))
            current["boxes"] = t.xyxy[mask]
            obs = observation.render(next(frames), current["boxes"], obs_size) if frames is not None else None
            plan = policy(i, obs)
            keys += bool(plan)
            for k in plan:
                tracked_ids |= t.ids_inside(region(planned, k), c)
            hit += len(tracked_ids & present)
            total += len(present)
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


def make_eval_policy(spec: str, seq: Sequence, tracked: Callable[[], np.ndarray], reference_ratio: float,
                     policy_options: dict | None = None) -> Policy:
    """`oracle`, `random[:ratio]`, or any `scope detect` policy (`policy_options`: the keyword
    arguments of `make_policy`: model, providers, max_look_gap)."""
    from scopecli.policies import make_policy

    name, _, arg = spec.partition(":")
    if name == "oracle":
        return OraclePolicy(seq.truth, tracked)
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
        inner = make_eval_policy(spec, seq, lambda: tracker.tracks.xyxy, reference_ratio, policy_options)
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
                seq, lambda tracked: make_eval_policy(spec, seq, tracked, ratio, policy_options),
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

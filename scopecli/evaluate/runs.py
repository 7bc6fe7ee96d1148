"""Policies through the real pipeline on annotated sequences, scored; and each policy alone.

- `run_policy` and `score`: the pipeline's tracks against the truth (`metrics`).
- `ideal_recall`: the policy alone, with an ideal detector and an ideal tracker (the
  thesis's Table 6.3), by the rules of `data.ideal` (those ScopeNet trains under): an object
  becomes tracked when a zoom contains it (containment threshold) and stays tracked while
  in view; ignore regions are neither scored nor charged.
- `RealTracked`: what the oracle baseline (`policies.baselines`) reads of a real tracker.
- `budget_rows`: policies held to each of several budgets (detector calls a frame) against
  round-robin at the same budget, per sequence: accuracy, discovery latency and, with the
  ideal detector and the real tracker, the share of object-frames tracked beside the
  oracle's at that budget.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from scopecli.core import boxes
from scopecli.core.defaults import OBS_SIZE
from scopecli.core.detections import Detections
from scopecli.core.grid import TileGrid, region
from scopecli.core.truth import FrameTruth
from scopecli.data.datasets import Sequence
from scopecli.data.ideal import IdealTracker
from scopecli.detectors.ideal import IdealDetector
from scopecli.evaluate.metrics import coco_ap, discovery, mot_metrics, per_class_ap50
from scopecli.policies import observation
from scopecli.policies.base import Policy, Recording
from scopecli.policies.registry import Spec, make_policy

CONTAINMENT_THRESHOLDS = (0.5, 0.6, 0.7, 0.8, 0.9, 1.0)


class RealTracked:
    """The oracle's view of a real tracker: a true object is tracked when one of the tracks
    overlaps it by IoU >= 0.5; tiles catch at the ideal world's containment."""

    def __init__(self, truth: list[FrameTruth], tracks: Callable[[], np.ndarray], containment: float = 0.5) -> None:
        self.truth, self.tracks, self.containment = truth, tracks, containment

    def untracked_at(self, frame_index: int) -> np.ndarray:
        t, held = self.truth[frame_index].xyxy, self.tracks()
        return t if not len(held) or not len(t) else t[boxes.iou(t, held).max(1) < 0.5]


@dataclass
class RecallResult:
    recall: dict[float, float]
    keyframe_ratio: float


def ideal_recall(seq: Sequence, make: Callable[[IdealTracker], Policy], grid: TileGrid,
                 obs_size: tuple[int, int] = OBS_SIZE, thresholds=CONTAINMENT_THRESHOLDS) -> RecallResult:
    """Recall of (object, frame) pairs tracked by the ideal tracker (`data.ideal`) fed by this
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


class _Collect:
    """A writer that keeps each frame's tracks in memory, for scoring."""

    def __init__(self) -> None:
        self.tracks: list[Detections] = []

    def write(self, result) -> None:
        self.tracks.append(result.tracks)


def make_eval_policy(spec: str, view, reference_ratio: float, policy_options: dict | None = None) -> Policy:
    """Any policy of the registry, the eval-only baselines among them: `oracle` reads `view`
    (see `baselines.OraclePolicy`), `random` zooms at `reference_ratio` without a ratio of its
    own; `policy_options` are the keyword arguments of `make_policy` (model, providers, ...)."""
    return make_policy(spec, **(policy_options or {}), view=view, reference_ratio=reference_ratio)


@dataclass
class PolicyRun:
    name: str
    tracks: list[list[Detections]]
    stats: object  # pipeline.RunStats, summed over sequences (None: tracks read from result files)
    calls: list[float] | None  # detector calls a frame, per sequence (None: not known)


def run_policy(seqs: list[Sequence], spec: str, detector, make_tracker: Callable, grid_spec, obs_size,
               reference_ratio: float = 0.25, policy_options: dict | None = None,
               whole_frame: bool = True) -> PolicyRun:
    """One policy through the real pipeline on every sequence. `detector` is a detector
    callable, or None for the ideal detector (ground truth inside each crop; with
    `whole_frame=False`, none in a whole-frame look: `IdealDetector`)."""
    from scopecli import pipeline

    total = pipeline.RunStats()
    all_tracks, calls, name = [], [], spec
    for seq in seqs:
        tracker = make_tracker()
        tracked = RealTracked(seq.truth, lambda tracker=tracker: tracker.tracks.xyxy)
        inner = make_eval_policy(spec, tracked, reference_ratio, policy_options)
        name = inner.name
        policy = Recording(inner)
        det = detector if detector is not None else IdealDetector(seq.truth, policy, whole_frame=whole_frame)
        collect = _Collect()
        stats = pipeline.run(seq.frames, seq.name, policy, det, tracker, collect, grid_spec, obs_size)
        all_tracks.append(collect.tracks)
        calls.append(stats.detector_calls / max(stats.frames, 1))
        total.add(stats)
    return PolicyRun(name, all_tracks, total, calls)


def sequence_rows(runs: list[PolicyRun], seqs: list[Sequence]) -> list[dict[str, object]]:
    """AP@0.5 and detector calls a frame of every policy on each sequence alone, then each
    policy's weakest sequence: pooled, the sequences with the most boxes outweigh the rest,
    and a policy is only as good as it is where it does worst."""
    rows: list[dict[str, object]] = []
    for i, seq in enumerate(seqs):
        row: dict[str, object] = {"sequence": seq.name, "frames": len(seq.truth)}
        for run in runs:
            row[run.name] = {"AP50": coco_ap(seq.truth, run.tracks[i])["AP50"],
                             "calls": run.calls[i] if run.calls is not None else None}
        rows.append(row)
    weakest: dict[str, object] = {"sequence": "weakest", "frames": None}
    for run in runs:
        worst = min(rows, key=lambda r: np.nan_to_num(r[run.name]["AP50"], nan=np.inf))  # no boxes: no AP
        weakest[run.name] = {**worst[run.name], "of": worst["sequence"]}
    return rows + [weakest]


def accuracy(name: str, tracks: list[list[Detections]], seqs: list[Sequence],
             names: list[str] | None = None) -> dict[str, object]:
    """AP (and, with the tracks' class `names`, AP@0.5 per class), MOTA and IDF1 of tracks,
    one list per sequence: from a pipeline run or from result files."""
    truth = [t for s in seqs for t in s.truth]
    preds = [p for seq_tracks in tracks for p in seq_tracks]
    ap = coco_ap(truth, preds)
    per_class = per_class_ap50(truth, preds, names) if names else {}
    return {"policy": name, "AP50": ap["AP50"], "AP": ap["AP"], "AP50_per_class": per_class,
            **mot_metrics([s.truth for s in seqs], tracks), "pr": ap}


def score(run: PolicyRun, seqs: list[Sequence], names: list[str] | None = None) -> dict[str, object]:
    """The row of one policy: its accuracy and its cost."""
    row = accuracy(run.name, run.tracks, seqs, names)
    summary = run.stats.summary()
    ms = summary["ms_per_frame"]
    return {**{k: v for k, v in row.items() if k != "pr"}, "fallback": run.stats.fallback,
            "keyframe_ratio": summary["keyframe_ratio"],
            "detector_calls_per_frame": summary["detector_calls_per_frame"],
            "megapixels_per_frame": summary["megapixels_per_frame"], "cuts": summary["cuts"], "fps": summary["fps"],
            **{f"ms_{k}": v for k, v in ms.items() if k != "observe"}, "pr": row["pr"]}


def tracker_readers(specs: list[str], policy_options: dict | None = None) -> list[str]:
    """The learned policies among `specs` that read the real tracker: the ideal world of
    `recall_rows` has none for them to read (`budget_rows` measures them)."""
    return [s for s in specs if Spec.parse(s).learned and make_eval_policy(s, None, 0.25, policy_options).reads_tracker]


def recall_rows(seqs: list[Sequence], specs: list[str], grid_of: Callable, obs_size, thresholds=CONTAINMENT_THRESHOLDS,
                policy_options: dict | None = None) -> list[dict[str, object]]:
    """Ideal-detector, ideal-tracker recall per policy: the learned ones given, then the fixed
    tile schedules given (round-robin, interval), round-robin and random at the learned policy's
    key-frame ratio (25% without one), then the oracle; `grid_of(spec)` is each one's grid."""
    readers = tracker_readers(specs, policy_options)
    learned = [s for s in specs if Spec.parse(s).learned and s not in readers]
    schedules = [s for s in specs if Spec.parse(s).name in ("round-robin", "interval")]
    rows: list[dict[str, object]] = []
    added: dict[str, float] = {}  # spec -> its key-frame ratio: each policy is one row
    # the baselines this table adds at a key-frame ratio (round-robin:N, random) have a fixed
    # cost: a `--budget` given for the policies is not theirs
    fixed = {k: v for k, v in (policy_options or {}).items() if k != "budget"}

    def add(spec: str, ratio: float, options: dict | None = policy_options) -> float:
        if spec in added:
            return added[spec]
        results = []
        for seq in seqs:
            grid = grid_of(spec).build(seq.frames.width, seq.frames.height, seq.name)
            results.append((len(seq.truth), ideal_recall(
                seq, lambda world: make_eval_policy(spec, world, ratio, options),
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
            add(matched(reference), reference, fixed)
    for spec in schedules:
        if spec != matched(reference):
            add(spec, reference)
    add(matched(reference), reference, fixed)
    add("random", reference, fixed)
    add("oracle", reference)
    return rows


BUDGET_BASELINE = "round-robin"  # what `budget_rows` compares every policy with, at the same budget


def budget_rows(seqs: list[Sequence], specs: list[str], budgets: list[float], detector, make_tracker: Callable,
                grid_of: Callable, obs_size, policy_options: dict) -> list[dict[str, object]]:
    """For each budget, each policy of `specs` and round-robin under it, per sequence and
    pooled (`all`): calls a frame, AP@0.5, its lead over round-robin's there (`AP50_lead`),
    MOTA, HOTA and discovery latency with `detector`; the share of object-frames tracked with
    the ideal detector (`ideal_tracked`), and the oracle's at the same budget; `gap_closed`,
    the share of round-robin's gap to the oracle the policy closes there. With several
    sequences, last per budget each policy's row of the sequence it leads round-robin least on
    (of equal leads, the one it scores least on: where round-robin ran in its place, every lead
    is 0), as `weakest (<sequence>)`: a pooled lead can hide a sequence where it falls behind."""
    from scopecli import pipeline

    rows: list[dict[str, object]] = []
    groups = [(s.name, [k]) for k, s in enumerate(seqs)] + ([("all", list(range(len(seqs))))] if len(seqs) > 1 else [])
    for budget in budgets:
        options = {**policy_options, "budget": budget}
        runs: dict[tuple[str, int], tuple[PolicyRun | None, PolicyRun]] = {}  # (spec, sequence's position)
        for spec in [*specs, BUDGET_BASELINE, "oracle"]:
            for k, seq in enumerate(seqs):
                real = None if spec == "oracle" else run_policy([seq], spec, detector, make_tracker, grid_of(spec),
                                                                obs_size, policy_options=options)
                ideal = run_policy([seq], spec, None, make_tracker, grid_of(spec), obs_size, policy_options=options,
                                   whole_frame=False)
                runs[spec, k] = real, ideal
        for group, members in groups:
            truth = [seqs[k].truth for k in members]
            oracle = discovery(truth, [runs["oracle", k][1].tracks[0] for k in members])["tracked"]
            baseline = baseline_ap = None
            for spec in [BUDGET_BASELINE, *specs]:
                real = [runs[spec, k][0] for k in members]
                tracks = [r.tracks[0] for r in real]
                stats = pipeline.RunStats()
                for r in real:
                    stats.add(r.stats)
                ideal = discovery(truth, [runs[spec, k][1].tracks[0] for k in members])["tracked"]
                acc = accuracy(real[0].name, tracks, [seqs[k] for k in members])
                row = {"sequence": group, "budget": budget, "policy": real[0].name, "fallback": stats.fallback,
                       "detector_calls_per_frame": stats.summary()["detector_calls_per_frame"],
                       "AP50": acc["AP50"], "MOTA": acc["MOTA"], "HOTA": acc["HOTA"],
                       **{k: v for k, v in discovery(truth, tracks).items() if k != "tracked"},
                       "ideal_tracked": ideal, "oracle_tracked": oracle}
                if baseline is None:
                    baseline, baseline_ap = ideal, acc["AP50"]
                gap = oracle - baseline
                row["gap_closed"] = (ideal - baseline) / gap if gap > 1e-9 else float("nan")
                row["AP50_lead"] = acc["AP50"] - baseline_ap
                rows.append(row)
        if len(seqs) > 1:
            names = {s.name for s in seqs}
            for name in dict.fromkeys(runs[spec, 0][0].name for spec in specs if spec != BUDGET_BASELINE):
                mine = [r for r in rows if r["budget"] == budget and r["sequence"] in names and r["policy"] == name]
                worst = min(mine, key=lambda r: (np.nan_to_num(r["AP50_lead"], nan=np.inf),
                                                 np.nan_to_num(r["AP50"], nan=np.inf)))
                rows.append({**worst, "sequence": f"weakest ({worst['sequence']})"})
    return rows

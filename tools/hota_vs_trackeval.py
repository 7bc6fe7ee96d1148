"""scope's HOTA against TrackEval's on the same tracks: three random sequences of 60 frames,
25 objects each, with missed boxes, jitter, false tracks and id switches.

    pip install --no-deps trackeval && python tools/hota_vs_trackeval.py

`--no-deps`: TrackEval's package requires opencv-python, which would replace the OpenCV build
scope runs on; its HOTA needs numpy and scipy only.
"""

from __future__ import annotations

import numpy as np
from trackeval.metrics import HOTA

from scopecli.core import boxes
from scopecli.core.detections import Detections
from scopecli.core.truth import FrameTruth
from scopecli.evaluate.metrics import hota


def sequence(rng: np.random.Generator, frames: int = 60, objects: int = 25) -> tuple[list[FrameTruth], list[Detections]]:
    start, velocity = rng.uniform(0, 500, (objects, 2)), rng.normal(0, 3, (objects, 2))
    size, track_of = rng.uniform(15, 40, (objects, 2)), np.arange(objects) + 100
    truth, tracks = [], []
    for f in range(frames):
        corner = start + velocity * f
        xyxy = np.concatenate([corner, corner + size], 1).astype(np.float32)
        seen = rng.random(objects) > 0.05
        truth.append(FrameTruth(xyxy[seen], np.arange(objects)[seen] + 1, np.array(["car"] * seen.sum(), dtype=object)))
        if f % 20 == 10:
            track_of[rng.integers(objects)] = rng.integers(1000, 2000)  # an id switch
        found = rng.random(objects) > 0.15
        false = rng.uniform(0, 500, (3, 2))
        xyxy = np.concatenate([xyxy[found] + rng.normal(0, 3, (found.sum(), 4)).astype(np.float32),
                               np.concatenate([false, false + 20], 1).astype(np.float32)])
        ids = np.concatenate([track_of[found], rng.integers(5000, 5003, 3)])
        tracks.append(Detections(xyxy, np.ones(len(xyxy)), np.zeros(len(xyxy)), ids))
    return truth, tracks


def trackeval_hota(seqs: list[tuple[list[FrameTruth], list[Detections]]]) -> dict[str, float]:
    metric, results = HOTA(), {}
    for k, (truth, tracks) in enumerate(seqs):
        gt = np.unique(np.concatenate([t.ids for t in truth]))
        tr = np.unique(np.concatenate([p.tracker_id for p in tracks]))
        results[k] = metric.eval_sequence({
            "num_gt_ids": len(gt), "num_tracker_ids": len(tr), "num_timesteps": len(truth),
            "num_gt_dets": sum(len(t.ids) for t in truth), "num_tracker_dets": sum(len(p) for p in tracks),
            "gt_ids": [np.searchsorted(gt, t.ids) for t in truth],
            "tracker_ids": [np.searchsorted(tr, p.tracker_id) for p in tracks],
            "similarity_scores": [boxes.iou(t.xyxy, p.xyxy) for t, p in zip(truth, tracks)]})
    combined = metric.combine_sequences(results)
    return {k: float(np.mean(combined[k])) for k in ("HOTA", "DetA", "AssA")}


def main() -> None:
    rng = np.random.default_rng(0)
    seqs = [sequence(rng) for _ in range(3)]
    ours, theirs = hota([s[0] for s in seqs], [s[1] for s in seqs]), trackeval_hota(seqs)
    print("| metric | scope | TrackEval | difference |")
    print("|---|---|---|---|")
    for k in ours:
        print(f"| {k} | {ours[k]:.6f} | {theirs[k]:.6f} | {abs(ours[k] - theirs[k]):.1e} |")


if __name__ == "__main__":
    main()

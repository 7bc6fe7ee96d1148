"""Non-maximum suppression: OpenCV's batched NMS (what scope runs) against the plain numpy loop
over the IoU matrix it replaced, on crowded detector-like boxes; the same boxes kept.

    python benchmarks/bench_nms.py [--repeats 7]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from scopecli.core import boxes
from scopecli.core.detections import Detections


def numpy_loop(dets: Detections, threshold: float) -> np.ndarray:
    """The replaced implementation: classes shifted apart, one IoU matrix, a greedy loop."""
    shifted = boxes._class_offset(dets)
    order = np.argsort(-dets.confidence, kind="stable")
    overlaps = boxes.iou(shifted[order], shifted[order])
    suppressed = np.zeros(len(order), dtype=bool)
    keep = []
    for i in range(len(order)):
        if not suppressed[i]:
            keep.append(order[i])
            suppressed |= overlaps[i] > threshold
    return np.sort(np.asarray(keep))


def crowd(n: int, rng: np.random.Generator) -> Detections:
    centres = rng.uniform(0, 1920, (n // 6 + 1, 2))[rng.integers(n // 6 + 1, size=n)] + rng.normal(0, 6, (n, 2))
    wh = rng.uniform(12, 60, (n, 2))
    return Detections(np.concatenate([centres - wh / 2, centres + wh / 2], 1), rng.random(n), rng.integers(0, 4, n))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    print("| boxes | kept | numpy loop ms | OpenCV ms | ratio | same boxes |")
    print("|---|---|---|---|---|---|")
    for n in (100, 500, 1200, 3000):
        dets = crowd(n, rng)
        times = {}
        for name, fn in (("numpy", numpy_loop), ("opencv", boxes.nms_indices)):
            runs = []
            for _ in range(args.repeats):
                t = time.perf_counter()
                kept = fn(dets, 0.45)
                runs.append(time.perf_counter() - t)
            times[name] = (float(np.median(runs)) * 1000, kept)
        same = np.array_equal(times["numpy"][1], times["opencv"][1])
        print(f"| {n} | {len(times['opencv'][1])} | {times['numpy'][0]:.1f} | {times['opencv'][0]:.2f} | "
              f"{times['numpy'][0] / times['opencv'][0]:.1f}x | {same} |")


if __name__ == "__main__":
    main()

"""Tracker cost per 1080p frame against the number of tracked objects, on one core.

Every tracker gets the true boxes on the first frame, then tracks alone. Prints a Markdown
table: median ms per frame (all of it, and the part left on the pipeline's main thread once
the motion model's `prepare` runs ahead on the decode thread) and per object, and the share
of objects still covered (IoU 0.5) on the last frame.

    python benchmarks/bench_tracker.py [--frames 60] [--counts 25,50,100,200]
"""

from __future__ import annotations

import argparse
import os
import time

import cv2
import numpy as np

from scopecli.core import boxes
from scopecli.core.detections import Detections
from scopecli.data.synth import ProceduralScene
from scopecli.tracking.motion import make_motion
from scopecli.tracking.tracker import Tracker


def measure(name: str, count: int, frames: int, seed: int = 0) -> dict[str, float]:
    scene = ProceduralScene(1920, 1080, n_objects=count, seed=seed, size_range=(24, 48), pan=(2.0, 1.0))
    rendered = list(scene.frames(frames))
    tracker = Tracker(make_motion(name), max_lost=frames)
    first = rendered[0]
    tracker.advance(first.image)
    tracker.update(Detections(first.truth.xyxy, np.ones(len(first.truth)), np.zeros(len(first.truth))), [])
    times, main = [], []
    for frame in rendered[1:]:
        t = time.perf_counter()
        prepared = tracker.motion.prepare(frame.image)
        t_main = time.perf_counter()
        tracker.advance(frame.image, prepared)
        out = tracker.update(None)
        times.append(time.perf_counter() - t)
        main.append(time.perf_counter() - t_main)
    last = rendered[-1]
    covered = (boxes.iou(last.truth.xyxy, out.xyxy).max(1) >= 0.5).mean() if len(out) else 0.0
    ms = float(np.median(times) * 1000)
    return {"objects": len(first.truth), "ms": ms, "main": float(np.median(main) * 1000),
            "ms_per_object": ms / max(len(first.truth), 1), "covered": covered}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--counts", default="25,50,100,200")
    parser.add_argument("--slow-count", type=int, default=10, help="objects for the OpenCV trackers")
    args = parser.parse_args()
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    cv2.setNumThreads(1)
    rows = [("flow", n, args.frames) for n in map(int, args.counts.split(","))]
    rows += [("kcf", args.slow_count, 20), ("csrt", args.slow_count, 20)]
    print("| tracker | objects | frames | ms / frame (median) | of it on the main thread | ms / object | covered at end |")
    print("|---|---|---|---|---|---|---|")
    for name, count, frames in rows:
        r = measure(name, count, frames)
        print(f"| {name} | {r['objects']} | {frames} | {r['ms']:.2f} | {r['main']:.2f} | {r['ms_per_object']:.3f} | "
              f"{r['covered']:.0%} |")


if __name__ == "__main__":
    main()

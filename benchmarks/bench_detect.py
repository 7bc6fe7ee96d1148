"""`scope detect` policies side by side on a 1080p clip, and peak memory against clip length.

One run, one table. The clip is a procedural scene (`scopecli.synth`) with 100 vehicles.
Two groups of rows:
- "yolox": the real YOLOX-Nano on the crops, its own boxes to the tracker;
- "yolox cost, true boxes": YOLOX-Nano still runs on every crop (same compute), but the boxes
  handed to the tracker are the true ones inside the crop, so the tracker really carries
  ~100 objects: that is the load the speed targets are stated for.
All writers are on. "overhead" is decode + observation + policy + tracking + writing per
frame. Fixed schedules need no observation; the "+obs" row renders it anyway, to count it.

    python benchmarks/bench_detect.py [--frames 300] [--memory]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from scopecli import pipeline
from scopecli.detector import OnnxDetector
from scopecli.evaluate import IdealDetector, Recording
from scopecli.motion import make_motion
from scopecli.policies import make_policy
from scopecli.source import VideoSource
from scopecli.synth import ProceduralScene, write_video
from scopecli.tracker import Tracker
from scopecli.writers import OUTPUT_SUFFIXES, open_writers

YOLOX = Path(__file__).resolve().parents[2] / "shared" / "models" / "yolox_nano" / "yolox_nano.onnx"


def run_row(clip: Path, spec: str, detector: OnnxDetector, truth: list | None, out: Path, observe: bool = False) -> dict:
    source = VideoSource(clip)
    policy = Recording(make_policy(spec), observe)
    det = detector if truth is None else IdealDetector(truth, policy, cost=detector)
    name = f"{spec.replace(':', '_')}{'_obs' if observe else ''}{'_truth' if truth else ''}"
    targets = {k: out / f"{name}{s}" for k, s in OUTPUT_SUFFIXES.items() if k != "summary"}
    writers = open_writers(targets, detector.names, name, source.width, source.height, source.fps)
    tracks = []
    tracker = Tracker(make_motion("flow"))
    original_update = tracker.update

    def counting_update(*a, **k):
        result = original_update(*a, **k)
        tracks.append(len(result))
        return result

    tracker.update = counting_update
    stats = pipeline.run(source, name, policy, det, tracker, writers, pipeline.GridSpec())
    writers.commit()
    s = stats.summary()
    ms = s["ms_per_frame"]
    overhead = sum(ms[k] for k in ("decode", "observe", "policy", "track", "write"))
    return {"policy": policy.name, "fps": s["fps"], "calls": s["detector_calls_per_frame"], "tracks": np.mean(tracks),
            "detect": ms["detect"], "overhead": overhead, **{k: ms[k] for k in ("decode", "observe", "track", "write")}}


def peak_rss_mb(clip: Path, out: Path) -> float:
    """Peak resident memory of one `scope detect` process over the clip (round-robin:4, all writers)."""
    code = ("import resource, subprocess, sys; subprocess.run(sys.argv[1:], check=True, stdout=subprocess.DEVNULL); "
            "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)")
    cmd = [sys.executable, "-c", code, sys.executable, "-m", "scopecli.cli", "detect", str(clip), "-o", str(out),
           "--detector", str(YOLOX), "--policy", "round-robin:4", "-q"]
    return int(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.strip()) / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--memory", action="store_true", help="also compare peak RSS on a 30 s and a 5 min clip")
    args = parser.parse_args()
    if not YOLOX.exists():
        sys.exit(f"needs {YOLOX} (../shared beside the checkout)")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        clip = tmp / "clip.mp4"
        scene = ProceduralScene(1920, 1080, n_objects=110, seed=5, size_range=(24, 48), speed=1.5, pan=(1.0, 0.5))
        truth = write_video(str(clip), scene, args.frames)
        detector = OnnxDetector(YOLOX, conf=0.25)
        rows = [run_row(clip, p, detector, None, tmp) for p in ("full-frame", "tiles", "interval:5", "round-robin", "round-robin:4")]
        rows += [run_row(clip, p, detector, truth, tmp) for p in ("tiles", "interval:5", "round-robin", "round-robin:4")]
        rows.append(run_row(clip, "round-robin:4", detector, truth, tmp, observe=True))
        print(f"1920x1080, {args.frames} frames, {np.mean([len(t.xyxy) for t in truth]):.0f} vehicles in view; "
              "YOLOX-Nano 416; 2 cores; all writers on\n")
        print("| boxes | policy | fps | detector calls / frame | tracks / frame | detect ms | overhead ms | "
              "decode | observe | track | write |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for i, r in enumerate(rows):
            kind = "yolox" if i < 5 else "yolox cost, true boxes"
            print(f"| {kind} | {r['policy']} | {r['fps']:.1f} | {r['calls']:.2f} | {r['tracks']:.0f} | {r['detect']:.1f} | "
                  f"{r['overhead']:.1f} | {r['decode']:.1f} | {r['observe']:.1f} | {r['track']:.1f} | {r['write']:.1f} |")
        if args.memory:
            print("\n| clip | frames | peak RSS MB |\n|---|---|---|")
            results = {}
            for label, frames in (("30 s", 900), ("5 min", 9000)):
                long_clip = tmp / f"mem_{frames}.mp4"
                write_video(str(long_clip), ProceduralScene(1920, 1080, n_objects=100, seed=6, speed=0.2, pan=(0.0, 0.0)), frames)
                results[label] = peak_rss_mb(long_clip, tmp / f"mem_{frames}")
                long_clip.unlink()
                print(f"| {label} | {frames} | {results[label]:.0f} |")
            print(f"\ndifference: {results['5 min'] - results['30 s']:.0f} MB")


if __name__ == "__main__":
    main()

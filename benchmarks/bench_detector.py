"""The shipped vehicle detector against YOLOX-Nano on held-out real aerial frames.

Held out from the detector's training (split by source and sequence): KIT AIS
MunichStreet02 (20 consecutive frames, 1284x377), DJI-00760 (11 frames of a 1080p drone
video) and HIT-UAV val (139 thermal frames, 640x512). Each frame is scored twice per
detector: as `tiles` runs it (the auto grid's native tiles for that detector's input, boxes
merged back into the frame), and whole (letterboxed into the network input). AP@0.5 is
class-agnostic over all labelled vehicles; YOLOX-Nano keeps its car, truck and bus classes,
merged; the per-class column scores each dataset category the detector names against that
class's detections (on tiles), as VisDrone-style benchmarks do. Latency: median per call on one core at each model's default threshold (0.5 named
in the shipped model, 0.25 for YOLOX), resize and NMS included, and of the network alone;
both detectors in the same run.
Data: KIT AIS Data Set (CC-BY 3.0); DJI images by Yauhen Kharuzhy and the Minsk OSM
community (CC-BY-SA); HIT-UAV (CC BY 4.0, Suo et al., Scientific Data 10, 227, 2023).

    python benchmarks/bench_detector.py [--model weights_export/vehicles.onnx] [--conf 0.01] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

from scopecli.core.truth import FrameTruth
from scopecli.data.datasets import open_dataset
from scopecli.detectors.onnx import OnnxDetector
from scopecli.evaluate.metrics import coco_ap, per_class_ap50
from scopecli.pipeline import GridSpec, detect_regions

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
HELD_OUT = [SHARED / "data" / "aerial-cars" / "kit-ais" / "MunichStreet02", SHARED / "data" / "aerial-cars" / "dji" / "DJI-00760",
            SHARED / "data" / "hit-uav" / "val"]
YOLOX = SHARED / "models" / "yolox_nano" / "yolox_nano.onnx"


def frames() -> list[tuple[str, np.ndarray, FrameTruth]]:
    out = []
    for folder in HELD_OUT:
        for seq in open_dataset(folder):
            for file, truth in zip(seq.frames.files, seq.truth):
                out.append((seq.name, cv2.imread(str(file), cv2.IMREAD_COLOR), truth))
    return out


def views(image: np.ndarray, detector: OnnxDetector, tiles: bool) -> list[tuple[int, int, int, int]]:
    h, w = image.shape[:2]
    return GridSpec(tile=detector.size).build(w, h, "frame", check=False).tiles if tiles else [(0, 0, w, h)]


def ap50(detector: OnnxDetector, data: list[tuple[str, np.ndarray, FrameTruth]],
         tiles: bool) -> tuple[float, dict[str, float]]:
    """AP@0.5 over all frames, detected on the auto grid's tiles (merged) or whole: class-agnostic,
    and per dataset category the detector names."""
    found = [detect_regions(image, views(image, detector, tiles), detector) for _, image, _ in data]
    truth = [t for _, _, t in data]
    return coco_ap(truth, found)["AP50"], per_class_ap50(truth, found, detector.names)


def latency_ms(detector: OnnxDetector, data: list[tuple[str, np.ndarray, FrameTruth]], tiles: bool) -> float:
    """Median ms of a whole detector call: resize, inference, decoding, NMS."""
    seconds = []
    for _, image, _ in data:
        for x0, y0, x1, y1 in views(image, detector, tiles):
            start = time.perf_counter()
            detector([image[y0:y1, x0:x1]])
            seconds.append(time.perf_counter() - start)
    return 1000 * float(np.median(seconds))


def inference_ms(detector: OnnxDetector, runs: int = 50) -> float:
    """Median ms of the network alone, on one input."""
    x = {detector.input_name: np.random.default_rng(0).random((1, 3, detector.size[1], detector.size[0]), np.float32)}
    seconds = []
    for _ in range(runs):
        start = time.perf_counter()
        detector.session.run(None, x)
        seconds.append(time.perf_counter() - start)
    return 1000 * float(np.median(seconds[5:]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=REPO / "weights_export" / "vehicles.onnx")
    parser.add_argument("--conf", type=float, default=0.01, help="score threshold (low: the whole PR curve counts)")
    parser.add_argument("--json", type=Path, help="also write the table's figures here")
    args = parser.parse_args()
    data = frames()
    by_seq = {}
    for name, _, _ in data:
        by_seq[name] = by_seq.get(name, 0) + 1
    detectors = {
        f"shipped ({args.model.name})": dict(path=args.model),
        "YOLOX-Nano (car+truck+bus)": dict(path=YOLOX, classes=["car", "truck", "bus"]),
    }
    print(f"held-out frames: {', '.join(f'{k} ({v})' for k, v in by_seq.items())}; "
          f"{sum(len(t.xyxy) for _, _, t in data)} vehicles\n")
    print("| detector | input | AP@0.5 auto-grid tiles | per class (tiles) | AP@0.5 full frames | ms per tile (1 core) "
          "| ms per full frame | ms network alone |")
    print("|---|---|---|---|---|---|---|---|")
    rows = []
    for name, kwargs in detectors.items():
        scoring, timing = OnnxDetector(conf=args.conf, threads=1, **kwargs), OnnxDetector(threads=1, **kwargs)
        for seq in [None, *by_seq]:
            subset = [d for d in data if seq is None or d[0] == seq]
            tiles, per_class = ap50(scoring, subset, True)
            row = {"detector": name, "frames": seq or "all", "input": f"{scoring.size[0]}x{scoring.size[1]}",
                   "ap50_tiles": round(tiles, 4), "ap50_per_class_tiles": {k: round(v, 4) for k, v in per_class.items()},
                   "ap50_full_frames": round(ap50(scoring, subset, False)[0], 4)}
            if seq is None:
                row.update(ms_per_tile=round(latency_ms(timing, subset, True), 2),
                           ms_per_full_frame=round(latency_ms(timing, subset, False), 2),
                           ms_network=round(inference_ms(timing), 2))
            rows.append(row)
            speed = (f"{row['ms_per_tile']:.1f} | {row['ms_per_full_frame']:.1f} | {row['ms_network']:.1f}" if seq is None
                     else " | | ")
            classes = ", ".join(f"{k} {v:.3f}" for k, v in per_class.items()) or "-"
            print(f"| {name if seq is None else '  ' + seq} | {row['input']} | {row['ap50_tiles']:.3f} | {classes} | "
                  f"{row['ap50_full_frames']:.3f} | {speed} |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")

if __name__ == "__main__":
    main()

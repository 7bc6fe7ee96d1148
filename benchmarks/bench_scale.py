"""A detector across scales, colour and classes, on real frames held out of the shipped
detector's training: how far it is from seeing vehicles "from about 8 to 150 px".

Each frame is rescaled by 0.5, 0.75, 1, 1.5 and 2 (its boxes with it) and scored as the
pipeline would run it: the auto grid's native tiles for that size (`tiles.grid_for`), the
truth cropped to each tile, AP@0.5 class-agnostic over all labelled vehicles. At 1x it is
also scored grey (colour removed) and dark (a night-like gamma and gain, the same transform
the detector's training draws from), per class for the classes the detector and the labels
share by name, and for "any large vehicle" (van, truck, bus, minibus, other_vehicle labels
against van, truck and bus detections), where labels name no class the detector has. Frames: KIT AIS MunichStreet02 (20,
1284x377) and DJI-00760 (11, 1920x1080), RGB; HIT-UAV val (139, 640x512, thermal).
Attribution: KIT AIS Data Set (CC-BY 3.0); DJI images by Yauhen Kharuzhy and the Minsk OSM
community (CC-BY-SA); HIT-UAV (CC BY 4.0, Suo et al., Scientific Data 10, 227, 2023).

    python benchmarks/bench_scale.py [--model weights_export/vehicles.onnx] [--conf 0.01]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from scopecli.core.detections import Detections
from scopecli.core.truth import FrameTruth
from scopecli.data.datasets import open_dataset
from scopecli.detectors.onnx import OnnxDetector
from scopecli.evaluate.metrics import coco_ap, tiled_detections
from scopecli.training.augment import darken

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
SETS = {"KIT MunichStreet02": DATA / "aerial-cars" / "kit-ais" / "MunichStreet02",
        "DJI-00760": DATA / "aerial-cars" / "dji" / "DJI-00760",
        "HIT-UAV val (thermal)": DATA / "hit-uav" / "val"}
SCALES = (0.5, 0.75, 1.0, 1.5, 2.0)


def load(folder: Path) -> list[tuple[np.ndarray, FrameTruth]]:
    (seq,) = open_dataset(folder)
    return [(cv2.imread(str(f), cv2.IMREAD_COLOR), t) for f, t in zip(seq.frames.files, seq.truth)]


def variant(image: np.ndarray, kind: str) -> np.ndarray:
    if kind == "grey":
        return cv2.cvtColor(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)
    if kind == "dark":
        return darken(image, 2.2, 0.6)
    return image


def scaled(image: np.ndarray, truth: FrameTruth, s: float) -> tuple[np.ndarray, FrameTruth]:
    if s == 1.0:
        return image, truth
    h, w = image.shape[:2]
    size = (max(1, round(w * s)), max(1, round(h * s)))
    resized = cv2.resize(image, size, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    return resized, FrameTruth(truth.xyxy * s, truth.ids, truth.category, truth.ignore * s)


def detect(detector: OnnxDetector, frames: list[tuple[np.ndarray, FrameTruth]]) -> list[Detections]:
    return tiled_detections(detector, [image for image, _ in frames], detector.size)


LARGE = ({"van", "truck", "bus", "minibus", "other_vehicle"}, {"van", "truck", "bus"})  # labels, detector classes


def ap(truth: list[FrameTruth], found: list[Detections], names: list[str], labels: set[str] | None = None,
       classes: set[str] | None = None) -> float:
    """AP@0.5 of all vehicles, or of the boxes labelled `labels` against detections of `classes`."""
    if labels is None:
        return coco_ap(truth, found)["AP50"]
    keep_truth = [t[np.array([str(c).lower() in labels for c in t.category], bool)] for t in truth]
    cls = [i for i, n in enumerate(names) if n.lower() in classes]
    keep_found = [d[np.isin(d.class_id, cls)] for d in found]
    return coco_ap(keep_truth, keep_found)["AP50"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=REPO / "weights_export" / "vehicles.onnx")
    parser.add_argument("--conf", type=float, default=0.01, help="score threshold (low: the whole PR curve counts)")
    args = parser.parse_args()
    detector = OnnxDetector(args.model, conf=args.conf, threads=1)
    print(f"{args.model.name}, AP@0.5 on auto-grid tiles\n")
    print("| frames | " + " | ".join(f"{s:g}x" for s in SCALES) + " | grey 1x | dark 1x | per class at 1x (boxes) |")
    print("|---|" + "---|" * (len(SCALES) + 3))
    for name, folder in SETS.items():
        frames = load(folder)
        cells = []
        for s in SCALES:
            data = [scaled(image, t, s) for image, t in frames]
            cells.append(f"{ap([t for _, t in data], detect(detector, data), detector.names):.3f}")
        for kind in ("grey", "dark"):
            data = [(variant(image, kind), t) for image, t in frames]
            cells.append(f"{ap([t for _, t in data], detect(detector, data), detector.names):.3f}")
        truth, found = [t for _, t in frames], detect(detector, frames)
        shared = sorted({str(c).lower() for t in truth for c in t.category} & {n.lower() for n in detector.names})
        boxes = {c: sum(int((np.array([str(x).lower() for x in t.category]) == c).sum()) for t in truth) for c in shared}
        per_class = [f"{c} {ap(truth, found, detector.names, {c}, {c}):.3f} ({boxes[c]})" for c in shared]
        large = sum(int(np.isin([str(x).lower() for x in t.category], list(LARGE[0])).sum()) for t in truth)
        if large:
            per_class.append(f"any large vehicle {ap(truth, found, detector.names, *LARGE):.3f} ({large})")
        per_class = ", ".join(per_class)
        print(f"| {name} | " + " | ".join(cells) + f" | {per_class} |", flush=True)


if __name__ == "__main__":
    main()

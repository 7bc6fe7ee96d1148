"""Scout on real ground it never saw, scored as its training validates it: fly-overs over
unlabelled aerial photos (at 4K and at 1080p), each scout against round-robin at the same
budgets, the share of true object-frames tracked, zooms answered by the truth at the shipped
detector's recall by size, the real tracker (`scope train --target scout`'s `validate`).

The photos carry no boxes, so their labels are the shipped detector's confident ones: its
boxes on the photo's auto-grid tiles and on tiles 1.5x finer, merged, scoring 0.6 or more and
100 px at most. A stand-in for labels that leans to what the detector sees; a vehicle it never
finds counts for neither policy.

    python benchmarks/bench_scout_real_ground.py --data runs/scout/train \\
        --photos ../shared/data/drift-sites/Site{C,D,I}.jpg [--model old-scout.json] [--frames 20]

`--data` is what the recall by size is measured on (the training sequences, as in training).
`--output DIR` keeps the fly-overs and each photo's labels (`DIR/labels/<photo>.txt`, YOLO,
class `car`), for `scope synth --background PHOTO --labels DIR/labels/<photo>.txt` and
`scope eval --budgets` through the real detector.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from scopecli.api import build_detector
from scopecli.core import boxes
from scopecli.core.detections import Detections
from scopecli.core.grid import TileGrid
from scopecli.data import synth
from scopecli.data.datasets import open_dataset
from scopecli.detectors.onnx import OnnxDetector
from scopecli.pipeline import GridSpec, detect_regions
from scopecli.policies.scout import ScoutModel, shipped_scout
from scopecli.sources.frames import read_image
from scopecli.training.hyperparameters import ScoutConfig
from scopecli.training.train_policy import zoom_recall
from scopecli.training.train_scout import validate

SIZES = ((3840, 2160, 200), (1920, 1080, 300))  # width, height, frames of each photo's fly-overs
SURE, LONGEST = 0.6, 100.0  # a label: the detector's box at this score or more, this long at most (px)


def confident_boxes(image: np.ndarray, detector: OnnxDetector) -> np.ndarray:
    """The photo's labels (xyxy, photo px): see the module's docstring."""
    h, w = image.shape[:2]
    native = GridSpec(tile=detector.tile).build(w, h, "photo", check=False)
    finer = TileGrid(w, h, round(native.rows * 1.5), round(native.cols * 1.5))
    found = boxes.nms(Detections.merge([detect_regions(image, g.tiles, detector) for g in (native, finer)]), 0.5)
    side = np.sqrt(boxes.area(found.xyxy))
    return found.xyxy[(found.confidence >= SURE) & (side <= LONGEST)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", action="append", required=True, help="sequences the recall by size is measured on")
    parser.add_argument("--photos", nargs="+", type=Path, required=True, help="unlabelled aerial photos to fly over")
    parser.add_argument("--model", action="append", default=[], help="a scout.json (repeatable; default: the shipped one)")
    parser.add_argument("--frames", type=int, help="frames of every fly-over (default: 200 at 4K, 300 at 1080p)")
    parser.add_argument("--budgets", default="0.05,0.1,0.25")
    parser.add_argument("--output", type=Path, help="keep the fly-overs and labels here (default: a temporary folder)")
    args = parser.parse_args()
    cfg = ScoutConfig(budgets=args.budgets)
    detector = build_detector()
    recall = zoom_recall("shipped", [s for d in args.data for s in open_dataset(d)])
    with tempfile.TemporaryDirectory() as temporary:
        root = args.output or Path(temporary)
        (root / "labels").mkdir(parents=True, exist_ok=True)
        for photo in args.photos:
            image = read_image(photo)
            xyxy = confident_boxes(image, detector)
            print(f"{photo.name}: {len(xyxy)} labels", flush=True)
            h, w = image.shape[:2]
            centre, size = (xyxy[:, :2] + xyxy[:, 2:]) / 2, xyxy[:, 2:] - xyxy[:, :2]
            (root / "labels" / f"{photo.stem}.txt").write_text("".join(
                f"0 {cx / w:.6f} {cy / h:.6f} {bw / w:.6f} {bh / h:.6f}\n" for (cx, cy), (bw, bh) in zip(centre, size)))
            for width, height, frames in SIZES:
                frames = args.frames or frames
                scene = synth.FlyOver(image, xyxy, ["car"] * len(xyxy), width, height, seed=1, frames_hint=frames)
                synth.write_visdrone(root / "flyovers", f"{photo.stem}-{height}p", scene, frames, video=False)
        seqs = list(open_dataset(root / "flyovers"))
        base = validate(seqs, None, cfg, recall)
        print("\n| scout | budget | scout | round-robin | scout - round-robin |\n|---|---|---|---|---|")
        for path in args.model or [str(shipped_scout())]:
            score = validate(seqs, ScoutModel.load(path), cfg, recall)
            for b in score:
                print(f"| {path} | {b:g} | {score[b]:.3f} | {base[b]:.3f} | {score[b] - base[b]:+.3f} |")
            print(f"| {path} | mean | | | {np.mean([score[b] - base[b] for b in score]):+.4f} |", flush=True)


if __name__ == "__main__":
    main()

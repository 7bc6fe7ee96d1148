"""16-bit thermal frames, read the way scope reads them: AP@0.5 of the shipped detector on
HIT-UAV's thermal frames written back as a radiometric camera's 16-bit counts, by how the
counts become 8 bits, beside the 8-bit frames themselves.

HIT-UAV ships its frames as the camera's 8-bit video (its gain already applied). Each is
written here as 16-bit PNG (into a temporary folder, deleted after): counts = base + grey x
span / 255 + noise, base and span drawn per frame (a scene spanning 300 to 2,000 counts of a
16-bit range), and one pixel in a thousand far hotter or colder than the scene (a hot engine,
the sky), which a camera's gain clips (the row "with the hot and cold pixels clipped" is the
8-bit frame as such a camera would show it). Scored at two thresholds: 0.01 (the whole
precision-recall curve) and the detector's own (scope.conf, where `scope detect` starts
tracks). Read back through `scopecli.sources.frames`: OpenCV's
own 16 to 8 bit read (the top byte), and `to_8bit` stretching each frame's percentiles to 0
and 255, for several pairs. The percentiles are chosen on the detector's validation split (the
HIT-UAV train frames flown at 110 m, as `weights_export/detector-data.sh` splits them) and
reported on the held-out HIT-UAV val frames. Whole frames: 640x512 is one tile of the auto
grid for a 640 detector.

    python benchmarks/bench_deep_frames.py [--seed 0]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import cv2
import numpy as np

from scopecli.core.shipped import shipped_model
from scopecli.data.datasets import open_dataset
from scopecli.detectors.onnx import OnnxDetector
from scopecli.evaluate.metrics import coco_ap
from scopecli.sources.frames import LEVELS, STRETCH, read_image, to_8bit

HIT_UAV = Path(__file__).resolve().parents[2] / "shared" / "data" / "hit-uav"
VALIDATION = "_110_"  # the HIT-UAV train frames flown at 110 m: the detector's validation split
PERCENTILES = ((0.0, 100.0), (0.5, 99.5), (1.0, 99.0), (2.0, 98.0), (5.0, 95.0))


def radiometric(grey: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """An 8-bit thermal frame as 16-bit counts of a camera before its gain (see above), and
    the 8-bit frame with the same hot and cold pixels as the camera's gain shows them (clipped)."""
    base, span = rng.uniform(15000, 40000), rng.uniform(300, 2000)
    counts = base + grey.astype(np.float64) * span / 255 + rng.normal(0, span / 255, grey.shape)
    shown = grey.copy()
    outliers = rng.random(grey.shape) < 1e-3
    hot = rng.random(outliers.sum()) < 0.5
    counts[outliers] = base + span * np.where(hot, 8.0, -3.0)
    shown[outliers] = np.where(hot, 255, 0)
    return np.clip(counts, 0, 65535).astype(np.uint16), shown


def frames(folder: str, validation: bool | None = None):
    """(file, truth) of the HIT-UAV frames of `folder`: all, or those in (or out of) the
    validation split."""
    for seq in open_dataset(HIT_UAV / folder):
        for file, t in zip(seq.frames.files, seq.truth):
            if validation is None or (VALIDATION in file.name) == validation:
                yield file, t


def training_levels(percentiles: tuple[float, float]) -> tuple[float, float]:
    """The levels of the 8-bit training frames at these percentiles, medians over frames."""
    greys = [read_image(f)[..., 0] for f, _ in list(frames("train", False))[::10]]
    return tuple(float(np.median([np.percentile(g, p) for g in greys])) for p in percentiles)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    mappings = {f"16-bit, percentiles {lo:g}-{hi:g} to 0-255": ((lo, hi), (0.0, 255.0)) for lo, hi in PERCENTILES}
    for pair in PERCENTILES[1:]:
        levels = training_levels(pair)
        mappings[f"16-bit, percentiles {pair[0]:g}-{pair[1]:g} to {levels[0]:g}-{levels[1]:g}"] = (pair, levels)
    detector = OnnxDetector(shipped_model(), conf=0.01)
    sets = {"validation (HIT-UAV train, 110 m)": ("train", True), "held out (HIT-UAV val)": ("val", None)}
    rows: dict[str, dict[str, float]] = {}
    rng = np.random.default_rng(args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        for name, (folder, validation) in sets.items():
            truth, reads = [], {}
            for file, t in frames(folder, validation):
                grey = read_image(file)[..., 0]
                deep = Path(tmp) / f"{file.stem}.png"
                counts, shown = radiometric(grey, rng)
                cv2.imwrite(str(deep), counts)
                raw = cv2.imread(str(deep), cv2.IMREAD_ANYDEPTH)
                truth.append(t)
                reads.setdefault("8-bit frame, as HIT-UAV ships it", []).append(cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR))
                reads.setdefault("8-bit, with the hot and cold pixels clipped", []).append(
                    cv2.cvtColor(shown, cv2.COLOR_GRAY2BGR))
                reads.setdefault("16-bit, OpenCV's top byte", []).append(cv2.imread(str(deep), cv2.IMREAD_COLOR))
                reads.setdefault("16-bit, as scope reads it", []).append(read_image(deep))
                for label, (pair, levels) in mappings.items():
                    reads.setdefault(label, []).append(cv2.cvtColor(to_8bit(raw, pair, levels), cv2.COLOR_GRAY2BGR))
            for label, images in reads.items():
                found = detector(images)
                for conf in (0.01, detector.calibrated_conf):
                    kept = [d[d.confidence >= conf] for d in found]
                    rows.setdefault(label, {})[f"{name}, {conf:g}"] = float(coco_ap(truth, kept)["AP50"])
            print(f"{name}: {len(truth)} frames, {sum(len(t.xyxy) for t in truth)} boxes")
    print(f"scope: percentiles {STRETCH[0]:g}-{STRETCH[1]:g} to {LEVELS[0]:g}-{LEVELS[1]:g}")
    columns = list(next(iter(rows.values())))
    print("\nAP@0.5 at scores of at least 0.01 and the detector's threshold:")
    print("\n| frames read as | " + " | ".join(columns) + " |\n|---|" + "---|" * len(columns))
    for label, cells in rows.items():
        print(f"| {label} | " + " | ".join(f"{cells[c]:.3f}" for c in columns) + " |")


if __name__ == "__main__":
    main()

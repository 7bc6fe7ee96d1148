"""Vehicle detectors on held-out real aerial frames: per set, per class, and across rotation,
scale, viewpoint and light; cost per call and per frame. Every detector in the same run.

Held out from the detector's training (split by source and sequence, `weights_export/vehicles.sh`):
KIT AIS MunichStreet02 (20 consecutive frames, 1284x377), DJI-00760 (11 frames of a 1080p drone
video), the drone stills DJI_0019 and DJI_0020 (4000x2250; some parked cars unlabelled) and
HIT-UAV val (139 thermal frames, 640x512). Frames are scored as `tiles` runs them (the auto
grid's native tiles for the detector's tile, its input unless it was exported for another,
boxes merged back) and whole (letterboxed into the input). AP@0.5 is class-agnostic over all
labelled vehicles; "by true class" scores all detections against the boxes of one labelled
class, the other vehicles ignored (a detector with one `vehicle` class is scored on how it
finds each kind).

Sweeps, on the RGB sets (MunichStreet02 and DJI-00760), tiles, AP@0.5:
- rotation: each frame turned about its centre by 0, 30, 45, 60 and 90 degrees on a canvas
  that holds it whole (boxes: the mean of the turned corners' and inscribed ellipse's boxes);
- scale: each frame resized by 0.5x to 3x with its boxes;
- oblique: each frame seen by a camera pitched 30, 45 and 60 degrees off straight down
  (a perspective warp, the ground at the centre at its scale);
- light: grey, dark (a night-like gamma and gain) and dark under street light (orange).
"worst / upright" is the worst rotation or scale cell against the 0 degree, 1x figure.
Real viewpoints and night: HIT-UAV val by light (day, night) and camera pitch off the horizon
(30-40, 50-60, 70-90 degrees; 90 is straight down), read off its file names; and in the
palettes a thermal camera records besides white-hot grey: black-hot, and false colour
(OpenCV's inferno and hot maps for the ironbow ones, jet and turbo for the rainbow ones), as
recorded and as `scope detect --palette` reads them back.

Cost: median ms of a whole call (resize, network, decoding, NMS) on one core, the detectors
interleaved tile by tile, and per frame at the default schedule's detector budget
(`--calls-per-frame`, 0.27: the default `scope detect` on 1080p in benchmarks/bench_detect.py).
Detectors: `--model` (the shipped one by default), each `--baseline` ONNX file, and COCO
YOLOX-Nano (car, truck, bus merged into `vehicle`).
Data: KIT AIS Data Set (CC-BY 3.0); DJI images by Yauhen Kharuzhy and the Minsk OSM
community (CC-BY-SA); HIT-UAV (CC BY 4.0, Suo et al., Scientific Data 10, 227, 2023).

    python benchmarks/bench_detector.py [--model weights_export/vehicles.onnx] [--baseline old.onnx] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

from scopecli.core.detections import Detections
from scopecli.core.truth import FrameTruth
from scopecli.data.datasets import open_dataset
from scopecli.detectors.onnx import OnnxDetector
from scopecli.evaluate.metrics import coco_ap, tiled_detections
from scopecli.sources.frames import as_bgr, read_image
from scopecli.sources.palettes import reader
from scopecli.training.augment import STREET_LIGHT_TINT, darken, view_matrix, warp_boxes

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
DATA = SHARED / "data"
THERMAL = "HIT-UAV val (thermal)"
SETS = {"MunichStreet02": DATA / "aerial-cars" / "kit-ais" / "MunichStreet02",
        "DJI-00760": DATA / "aerial-cars" / "dji" / "DJI-00760",
        "stills DJI_0019, DJI_0020": DATA / "aerial-cars" / "dji" / "stills",
        THERMAL: DATA / "hit-uav" / "val"}
SWEPT = ("MunichStreet02", "DJI-00760")
PITCHES = ((30, 40), (50, 60), (70, 90))  # degrees off the horizon, HIT-UAV's 30-90 in bands
STILLS = ("DJI_0019", "DJI_0020")  # the stills held out; DJI_0010 and DJI_0012 train
YOLOX = SHARED / "models" / "yolox_nano" / "yolox_nano.onnx"
ROTATIONS, SCALES, TILTS = (0, 30, 45, 60, 90), (0.5, 0.75, 1.0, 1.5, 2.0, 3.0), (30, 45, 60)
LIGHTS = ("grey", "dark", "street light")
# thermal cameras record white-hot grey (HIT-UAV's), black-hot, or a false-colour palette;
# OpenCV's colour maps stand in for the ironbow and rainbow ones: each with the `--palette`
# that reads it back (`sources.palettes`)
PALETTES = {"white-hot": (None, "none"), "black-hot": (-1, "black-hot"), "inferno": (cv2.COLORMAP_INFERNO, "ironbow"),
            "hot": (cv2.COLORMAP_HOT, "ironbow"), "jet": (cv2.COLORMAP_JET, "rainbow"),
            "turbo": (cv2.COLORMAP_TURBO, "rainbow")}
CLASSES = ("car", "minibus", "van", "bus", "truck", "other_vehicle")

Frames = list[tuple[np.ndarray, FrameTruth]]


def load(folder: Path) -> Frames:
    out = []
    for seq in open_dataset(folder):
        for file, truth in zip(seq.frames.files, seq.truth):
            if folder.name == "stills" and not file.stem.startswith(STILLS):
                continue
            out.append((read_image(file), truth))
    return out


def camera_views(folder: Path) -> dict[str, list[int]]:
    """HIT-UAV frames by light and camera pitch, from their names (scene_altitude_pitch_...,
    scene 0 by day, 1 at night): per view, indices into `load(folder)`."""
    views: dict[str, list[int]] = {f"{light} {low}-{high} deg": [] for light in ("day", "night") for low, high in PITCHES}
    files = [f for seq in open_dataset(folder) for f in seq.frames.files]
    for i, f in enumerate(files):
        scene, _, pitch = f.name.split("_")[:3]
        for low, high in PITCHES:
            if low <= int(pitch) <= high:
                views[f"{'day' if scene == '0' else 'night'} {low}-{high} deg"].append(i)
    return views


def warped(image: np.ndarray, truth: FrameTruth, m: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, FrameTruth]:
    out = cv2.warpPerspective(image, m, size, flags=cv2.INTER_LINEAR, borderValue=(114, 114, 114))
    return out, FrameTruth(warp_boxes(truth.xyxy, m), truth.ids, truth.category, warp_boxes(truth.ignore, m))


def rotated(image: np.ndarray, truth: FrameTruth, angle: float) -> tuple[np.ndarray, FrameTruth]:
    h, w = image.shape[:2]
    a = np.deg2rad(angle)
    size = (int(np.ceil(w * abs(np.cos(a)) + h * abs(np.sin(a)))), int(np.ceil(w * abs(np.sin(a)) + h * abs(np.cos(a)))))
    return warped(image, truth, view_matrix((w / 2, h / 2), 1.0, angle, False, size), size)


def tilted(image: np.ndarray, truth: FrameTruth, tilt: float) -> tuple[np.ndarray, FrameTruth]:
    h, w = image.shape[:2]
    return warped(image, truth, view_matrix((w / 2, h / 2), 1.0, 0.0, False, (w, h), tilt), (w, h))


def scaled(image: np.ndarray, truth: FrameTruth, s: float) -> tuple[np.ndarray, FrameTruth]:
    h, w = image.shape[:2]
    resized = cv2.resize(image, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    return resized, FrameTruth(truth.xyxy * s, truth.ids, truth.category, truth.ignore * s)


def lit(image: np.ndarray, kind: str) -> np.ndarray:
    if kind == "grey":
        return cv2.cvtColor(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)
    dark = darken(image, 2.2, 0.6)
    return dark if kind == "dark" else np.clip(dark * STREET_LIGHT_TINT, 0, 255).astype(np.uint8)


def in_palette(image: np.ndarray, palette: int | None) -> np.ndarray:
    """A white-hot thermal frame as a camera set to another palette records it."""
    if palette is None:
        return image
    return 255 - image if palette == -1 else cv2.applyColorMap(image[..., 0], palette)


def of_class(truth: FrameTruth, name: str) -> FrameTruth:
    """The boxes labelled `name`; every other box an ignore region."""
    mine = np.array([str(c).lower() == name for c in truth.category], bool)
    return FrameTruth(truth.xyxy[mine], truth.ids[mine], truth.category[mine], np.concatenate([truth.ignore, truth.xyxy[~mine]]))


def ap50(truth: list[FrameTruth], found: list[Detections]) -> float:
    return float(coco_ap(truth, found)["AP50"])


def tiles_ap(detector: OnnxDetector, frames: Frames) -> float:
    return ap50([t for _, t in frames], tiled_detections(detector, [i for i, _ in frames], detector.tile))


def ms_per_call(detectors: dict[str, OnnxDetector], frames: Frames, repeats: int = 3) -> dict[str, float]:
    """Median ms of a whole detector call on the auto grid's tiles (resize, network, decoding,
    NMS), every detector on each tile in turn, so that a machine slowing down weighs on all alike."""
    from scopecli.pipeline import GridSpec

    seconds: dict[str, list[float]] = {name: [] for name in detectors}
    for _ in range(repeats):
        for image, _ in frames:
            for name, detector in detectors.items():
                grid = GridSpec(tile=detector.tile).build(image.shape[1], image.shape[0], "f", check=False)
                for x0, y0, x1, y1 in grid.tiles:
                    start = time.perf_counter()
                    detector([image[y0:y1, x0:x1]])
                    seconds[name].append(time.perf_counter() - start)
    return {name: 1000 * float(np.median(s)) for name, s in seconds.items()}


def evaluate(name: str, detector: OnnxDetector, sets: dict[str, Frames], views: dict[str, list[int]]) -> dict:
    tiles = "" if detector.tile == detector.size else f", tiles {detector.tile[0]}x{detector.tile[1]}"
    row: dict = {"detector": name, "input": f"{detector.size[0]}x{detector.size[1]}{tiles}", "sets": {}}
    for set_name, frames in sets.items():
        truth = [t for _, t in frames]
        found = tiled_detections(detector, [i for i, _ in frames], detector.tile)
        if set_name == THERMAL:
            row["views"] = {v: round(ap50([truth[i] for i in at], [found[i] for i in at]), 4) for v, at in views.items()}
            row["palettes"] = {}
            for k, (colour_map, palette) in PALETTES.items():
                recorded = [(in_palette(i, colour_map), t) for i, t in frames]
                read = reader(palette) or (lambda image: image)  # grey, one channel: as_bgr makes it BGR
                row["palettes"][k] = [round(tiles_ap(detector, recorded), 4),
                                      round(tiles_ap(detector, [(as_bgr(read(i)), t) for i, t in recorded]), 4)]
        whole = [detector([i])[0] for i, _ in frames]
        present = [c for c in CLASSES if any(str(x).lower() == c for t in truth for x in t.category)]
        row["sets"][set_name] = {
            "ap50_tiles": round(ap50(truth, found), 4), "ap50_full_frame": round(ap50(truth, whole), 4),
            "by_true_class": {c: [round(ap50([of_class(t, c) for t in truth], found), 4),
                                  sum(int(sum(str(x).lower() == c for x in t.category)) for t in truth)] for c in present}}
    swept = [f for s in SWEPT for f in sets[s]]
    row["rotation"] = {a: round(tiles_ap(detector, [rotated(i, t, a) for i, t in swept]), 4) for a in ROTATIONS}
    row["scale"] = {s: round(tiles_ap(detector, [scaled(i, t, s) for i, t in swept]), 4) for s in SCALES}
    row["oblique"] = {a: round(tiles_ap(detector, [tilted(i, t, a) for i, t in swept]), 4) for a in TILTS}
    row["light"] = {k: round(tiles_ap(detector, [(lit(i, k), t) for i, t in swept]), 4) for k in LIGHTS}
    base = row["rotation"][0]
    cells = [*row["rotation"].values(), *[v for s, v in row["scale"].items() if s >= 0.5]]
    row["worst_vs_upright"] = round(min(cells) / base, 3) if base else 0.0  # rotation and scale, the whole range
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=REPO / "weights_export" / "vehicles.onnx")
    parser.add_argument("--baseline", type=Path, action="append", default=[], help="another detector ONNX (repeatable)")
    parser.add_argument("--conf", type=float, default=0.01, help="score threshold (low: the whole PR curve counts)")
    parser.add_argument("--calls-per-frame", type=float, default=0.27, help="the default schedule's detector calls a frame")
    parser.add_argument("--json", type=Path, help="also write the figures here")
    args = parser.parse_args()
    sets = {name: load(folder) for name, folder in SETS.items()}
    detectors = {f"shipped ({args.model.name})": dict(path=args.model),
                 **{f"baseline ({p.name})": dict(path=p) for p in args.baseline},
                 "COCO YOLOX-Nano (car+truck+bus)": dict(path=YOLOX, classes=["car", "truck", "bus"],
                                                          class_map={"car": "vehicle", "truck": "vehicle", "bus": "vehicle"})}
    views = camera_views(SETS[THERMAL])
    print("held-out frames: " + ", ".join(f"{k} ({len(v)}, {sum(len(t.xyxy) for _, t in v)} vehicles)" for k, v in sets.items()))
    rows = [evaluate(name, OnnxDetector(conf=args.conf, threads=1, **kw), sets, views) for name, kw in detectors.items()]
    ms = ms_per_call({name: OnnxDetector(threads=1, **kw) for name, kw in detectors.items()}, sets["DJI-00760"])
    for r in rows:
        r["ms_per_call"] = round(ms[r["detector"]], 2)
        r["ms_per_frame"] = round(r["ms_per_call"] * args.calls_per_frame, 2)

    print("\n| detector | input | set | AP@0.5 tiles | AP@0.5 full frame | AP@0.5 by true class (boxes) |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        for set_name, s in r["sets"].items():
            classes = ", ".join(f"{c} {ap:.3f} ({n})" for c, (ap, n) in s["by_true_class"].items())
            print(f"| {r['detector']} | {r['input']} | {set_name} | {s['ap50_tiles']:.3f} | {s['ap50_full_frame']:.3f} "
                  f"| {classes} |")
    head = ([f"{a} deg" for a in ROTATIONS] + [f"{s:g}x" for s in SCALES] + [f"tilt {a}" for a in TILTS] + list(LIGHTS))
    print(f"\nSweeps ({' + '.join(SWEPT)}, tiles, AP@0.5); cost on one core\n")
    print("| detector | " + " | ".join(head) + " | worst / upright | ms per call | ms per frame |")
    print("|---|" + "---|" * (len(head) + 3))
    for r in rows:
        cells = [*r["rotation"].values(), *r["scale"].values(), *r["oblique"].values(), *r["light"].values()]
        print(f"| {r['detector']} | " + " | ".join(f"{c:.3f}" for c in cells)
              + f" | {r['worst_vs_upright']:.2f} | {r['ms_per_call']:.1f} | {r['ms_per_frame']:.1f} |")
    thermal = sets[THERMAL]
    print(f"\n{THERMAL} by light and camera pitch off the horizon (tiles, AP@0.5; frames, vehicles)\n")
    print("| detector | " + " | ".join(f"{v} ({len(at)}, {sum(len(thermal[i][1].xyxy) for i in at)})"
                                        for v, at in views.items()) + " |")
    print("|---|" + "---|" * len(views))
    for r in rows:
        print(f"| {r['detector']} | " + " | ".join(f"{ap:.3f}" for ap in r["views"].values()) + " |")
    print(f"\n{THERMAL} in other thermal palettes (tiles, AP@0.5: as recorded / read back by --palette)\n")
    print("| detector | " + " | ".join(f"{k} (--palette {p})" for k, (_, p) in PALETTES.items()) + " |\n|---|"
          + "---|" * len(PALETTES))
    for r in rows:
        print(f"| {r['detector']} | " + " | ".join(f"{a:.3f} / {b:.3f}" for a, b in r["palettes"].values()) + " |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()

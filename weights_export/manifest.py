"""Write the manifest of a shipped model: what it is, how it was made, how well it does.

    python weights_export/manifest.py CHECKPOINT MODEL --script weights_export/vehicles.sh --bench bench.json
    python weights_export/manifest.py CHECKPOINT MODEL --script weights_export/scopenet.sh --eval ideal=eval.json ...
    python weights_export/manifest.py RUN/scout.json MODEL --script weights_export/scout.sh --eval budgets=eval.json

The checkpoint says which kind it is (detector or ScopeNet policy; a scout run's scout.json,
with the run's config.json and metrics.csv beside it); `--bench` takes the JSON of
benchmarks/bench_detector.py, `--eval NAME=FILE` the eval.json that `scope eval -o` writes.
`--weights` names the weights-only file that ships with a detector (model D's trunk), and
`--output` where the manifest goes (default: beside MODEL, as MODEL's stem + .manifest.json).
A detector started from a third-party model's weights (`--pretrained`) records that file, its
sha256, licence and attribution.
"""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import torch

PROCEDURAL = "scope synth procedural scenes, seeds 1, 2, 3, 150 frames each, 1920x1080"
DETECTOR_TRAIN = [PROCEDURAL, "scope synth fly-overs over dji/stills/DJI_0010.JPG and DJI_0012.JPG, 150 frames each, "
                  "1920x1080", "kit-ais/MOS frames MOS74-MOS89 (16)", "dji/DJI_0005 but frames 0187 and 0202-0204 (22)",
                  "hit-uav/train, all altitudes but 110 m (915 thermal frames; 253 held in memory, evenly spaced)"]
DETECTOR_VAL = ["kit-ais/MOS frames MOS90-MOS93 (4)", "dji/DJI_0005 frames 0187 and 0202-0204 (4)",
                "hit-uav/train frames flown at 110 m (98 thermal frames)"]
POLICY_TRAIN = [PROCEDURAL, "scope synth fly-overs over the dji/DJI_0005 frames 0018, 0090, 0147 and 0202, 150 frames "
                "each, 1920x1080", "trunk: the shipped vehicle detector's weights (vehicles.pt), frozen; zooms fail "
                "with its recall by size measured on these frames (vehicles.onnx)"]
POLICY_VAL = ["scope synth procedural scene, seed 4, 150 frames",
              "scope synth fly-overs over the dji/DJI_0005 frames 0118 and 0176, 150 frames each"]
HELD_OUT = ["kit-ais/MunichStreet02", "dji/DJI-00760", "dji/stills/DJI_0019.JPG", "dji/stills/DJI_0020.JPG",
            "hit-uav/val", "scope synth procedural scenes, seeds 7 and 8"]
PRETRAINED = {  # starting weights a detector may be fine-tuned from: their origin and licence
    "yolox_nano.onnx": {"what": "YOLOX-Nano, COCO-trained (mAP@.5:.95 25.8 at 416), Megvii YOLOX "
                                "(github.com/Megvii-BaseDetection/YOLOX)", "licence": "Apache-2.0",
                        "licence_file": "YOLOX-LICENSE"}}
ATTRIBUTION = ("KIT AIS Data Set, CC-BY 3.0 (boxes by Yauhen Kharuzhy, jekhor/aerial-cars-dataset); "
               "DJI images and boxes by Yauhen Kharuzhy and the Minsk OSM community, CC-BY-SA; "
               "HIT-UAV, CC BY 4.0 (J. Suo, T. Wang, X. Zhang, H. Chen, W. Zhou, W. Shi, Scientific Data 10, 227, "
               "2023, doi:10.1038/s41597-023-02066-6; suojiashun/HIT-UAV-Infrared-Thermal-Dataset)")


def commands(script: Path) -> list[str]:
    """The `scope` commands of a script, those of the scripts it sources in their place."""
    out = []
    for line in script.read_text().splitlines():
        line = line.strip()
        if line.startswith("source "):
            out += commands(script.parent / line.split("/")[-1].strip('"'))
        elif line.startswith("scope "):
            out.append(line)
    return out


def detector_fields(ckpt: dict, args: argparse.Namespace) -> dict:
    cfg = ckpt["config"]
    start = Path(cfg.get("pretrained") or "")
    weights = {"weights": {"file": args.weights.name, "what": "the weights alone (scope export-onnx --weights): "
                           "model D's trunk", "sha256": hashlib.sha256(args.weights.read_bytes()).hexdigest()}} \
        if args.weights else {}
    return {"architecture": cfg.get("arch", "vehicle-net"),
            "starting_weights": {"file": start.name, "sha256": hashlib.sha256(start.read_bytes()).hexdigest(),
                                 **PRETRAINED.get(start.name, {})} if start.name else "none: trained from scratch",
            "classes": ckpt["classes"],
            "input": f"images [batch, 3, {ckpt['input_size']}, {ckpt['input_size']}]: "
                     "RGB / 255, letterboxed at the centre on grey 114",
            "output": "output0 [batch, 4 + classes, cells]: cx, cy, w, h in input pixels, "
                      "then per-class scores (ultralytics layout)",
            "train_data": DETECTOR_TRAIN, "val_data": DETECTOR_VAL, "epochs": ckpt["epoch"],
            "steps": ckpt.get("steps", ckpt["epoch"] * cfg["steps_per_epoch"]),  # all runs of it, resumed ones too
            "views": ckpt.get("views", ckpt["epoch"] * cfg["steps_per_epoch"] * cfg["batch"]),
            "validation": ckpt.get("validation", {}),
            **weights, "metrics": json.loads(args.bench.read_text())}


def policy_fields(ckpt: dict, args: argparse.Namespace) -> dict:
    cfg = ckpt["config"]
    w, h = ckpt["obs_size"]
    return {"model": cfg["model"], "grid": cfg["grid"],
            "input": f"observation [batch, 3, {h}, {w}]: BGR / 255, the frame downsampled with a 4x4 px mark at the "
                     "centre of each tracked box; h0, c0 [1, batch, hidden]: LSTM state",
            "output": "logits [batch, 1 + tiles] (skip, then each tile), value, h1, c1, counts (objects, tracked)",
            "train_data": POLICY_TRAIN, "val_data": POLICY_VAL, "validation": ckpt.get("validation", {}),
            "sequences": ckpt.get("sequences", []), "checkpoint": args.checkpoint.name,
            "perception_steps": cfg["perception_steps"], "imitation_updates": cfg["imitation_updates"],
            "updates": ckpt["update"], "env_steps": ckpt["env_steps"],
            "metrics": {name: json.loads(Path(path).read_text()) for name, path in (e.split("=", 1) for e in args.eval)}}


SCOUT_TRAIN = ["scope synth procedural scenes, seeds 1, 2, 3, 300 frames each, 1920x1080",
               "scope synth procedural scene, seed 11, 200 frames, 3840x2160, 300 vehicles",
               "scope synth fly-overs over the dji/DJI_0005 frames 0041, 0099, 0147 and 0203, 300 frames each, 1920x1080"]
SCOUT_VAL = ["scope synth procedural scene, seed 5, 300 frames, 1920x1080",
             "scope synth procedural scene, seed 15, 200 frames, 3840x2160, 300 vehicles",
             "scope synth fly-over over the dji/DJI_0005 frame 0118, 300 frames"]
SCOUT_HELD_OUT = ["scope synth procedural scenes, seeds 7 and 8 (1920x1080) and 17 (3840x2160)",
                  "scope synth fly-over over the dji/DJI-00760 frame 00021 (another drone video)",
                  "kit-ais/MunichStreet02 (real consecutive frames)"]


def scout_manifest(args: argparse.Namespace) -> dict:
    """A scout network: its run's config, rounds and choice, and the held-out budget tables."""
    run = args.checkpoint.parent
    model = json.loads(args.model.read_text())
    meta = model["meta"]
    return {
        "file": args.model.name, "sha256": hashlib.sha256(args.model.read_bytes()).hexdigest(),
        "bytes": args.model.stat().st_size, "made_by": commands(args.script), "script": args.script.name,
        "interface": model["interface"], "features": model["features"],
        "network": f"{len(model['layers']) - 1} hidden ReLU layers of {len(model['layers'][0][1])} units, "
                   "standardised features in, log(1 + untracked vehicles in the tile) out",
        "look_threshold": model["threshold"], "chosen_round": meta["round"], "validation_gain": meta["gain"],
        "thresholds_tried": meta["thresholds"], "records": meta["samples"],
        "rounds": (run / "metrics.csv").read_text().splitlines(),
        "data": {"train": SCOUT_TRAIN, "validation": SCOUT_VAL, "held_out": SCOUT_HELD_OUT,
                 "split": "by scene and source: held-out seeds, another drone video's frame and a real sequence; the "
                          "round and threshold were chosen on the validation split", "attribution": ATTRIBUTION},
        "wall_time_s": meta["wall_s"], "hardware": "2 CPU cores, torch CPU build",
        "hyperparameters": {k: v for k, v in json.loads((run / "config.json").read_text()).items()
                            if k not in ("data", "val", "output")},
        "metrics": {name: json.loads(Path(path).read_text()) for name, path in (e.split("=", 1) for e in args.eval)},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("model", type=Path)
    parser.add_argument("--script", type=Path, required=True, help="the script that made the model")
    parser.add_argument("--bench", type=Path, help="detector: JSON written by benchmarks/bench_detector.py --json")
    parser.add_argument("--eval", action="append", default=[], metavar="NAME=FILE", help="policy: eval.json of scope eval -o")
    parser.add_argument("--weights", type=Path, help="detector: the weights-only file shipped beside it (model D's trunk)")
    parser.add_argument("--output", type=Path, help="where the manifest goes (default: beside MODEL)")
    args = parser.parse_args()
    target = args.output or args.model.with_name(args.model.stem + ".manifest.json")
    if args.checkpoint.suffix == ".json":
        target.write_text(json.dumps(scout_manifest(args), indent=1) + "\n")
        print(target)
        return
    ckpt = torch.load(args.checkpoint, map_location="cpu", weights_only=False)
    cfg = ckpt["config"]
    detector = ckpt.get("kind") == "detector"
    manifest = {
        "file": args.model.name,
        "sha256": hashlib.sha256(args.model.read_bytes()).hexdigest(),
        "bytes": args.model.stat().st_size,
        "made_by": commands(args.script),
        "script": args.script.name,
        **(detector_fields if detector else policy_fields)(ckpt, args),
        "wall_time_s": round(ckpt["wall"]),
        "hardware": "2 CPU cores, torch CPU build",
        "date": ckpt["date"],
        "hyperparameters": {k: v for k, v in cfg.items() if k not in ("data", "val", "output", "resume", "trunk", "pretrained")},
    }
    manifest["data"] = {"train": manifest.pop("train_data"), "validation": manifest.pop("val_data"), "held_out": HELD_OUT,
                        "split": "by source and sequence: no frame of a held-out sequence or still was seen in training; "
                                 "the checkpoint was chosen on the validation split",
                        "attribution": ATTRIBUTION}
    target.write_text(json.dumps(manifest, indent=1) + "\n")
    print(target)


if __name__ == "__main__":
    main()

"""Write the manifest of a shipped detector: what it is, how it was made, how well it does.

    python weights_export/manifest.py CHECKPOINT MODEL --bench bench.json --script weights_export/vehicles.sh
"""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import torch

TRAIN = ["scope synth procedural scenes, seeds 1, 2, 3, 150 frames each, 1920x1080",
         "scope synth fly-overs over dji/stills/DJI_0010.JPG and DJI_0012.JPG, 150 frames each, 1920x1080",
         "kit-ais/MOS (20 frames)", "dji/DJI_0005 (26 frames)"]
ATTRIBUTION = ("KIT AIS Data Set, CC-BY 3.0 (boxes by Yauhen Kharuzhy, jekhor/aerial-cars-dataset); "
               "DJI images and boxes by Yauhen Kharuzhy and the Minsk OSM community, CC-BY-SA")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("model", type=Path)
    parser.add_argument("--bench", type=Path, required=True, help="JSON written by benchmarks/bench_detector.py --json")
    parser.add_argument("--script", type=Path, required=True, help="the script that made the model")
    args = parser.parse_args()
    ckpt = torch.load(args.checkpoint, map_location="cpu", weights_only=False)
    cfg = ckpt["config"]
    manifest = {
        "file": args.model.name,
        "sha256": hashlib.sha256(args.model.read_bytes()).hexdigest(),
        "bytes": args.model.stat().st_size,
        "classes": ckpt["classes"],
        "input": f"images [batch, 3, {ckpt['input_size']}, {ckpt['input_size']}]: RGB / 255, letterboxed at the centre on grey 114",
        "output": "output0 [batch, 4 + classes, cells]: cx, cy, w, h in input pixels, then per-class scores (ultralytics layout)",
        "made_by": [line.strip() for line in args.script.read_text().splitlines() if line.strip().startswith("scope ")],
        "script": args.script.name,
        "data": {"train": TRAIN,
                 "held_out": ["kit-ais/MunichStreet02", "dji/DJI-00760", "dji/stills/DJI_0019.JPG", "dji/stills/DJI_0020.JPG"],
                 "split": "by sequence: no frame of a held-out sequence or still was seen in training",
                 "attribution": ATTRIBUTION},
        "epochs": ckpt["epoch"],
        "views": ckpt["epoch"] * cfg["steps_per_epoch"] * cfg["batch"],
        "wall_time_s": round(ckpt["wall"]),
        "hardware": "2 CPU cores, torch CPU build",
        "date": ckpt["date"],
        "hyperparameters": {k: v for k, v in cfg.items() if k not in ("data", "output", "resume")},
        "metrics": json.loads(args.bench.read_text()),
    }
    target = args.model.with_name(args.model.stem + ".manifest.json")
    target.write_text(json.dumps(manifest, indent=1) + "\n")
    print(target)


if __name__ == "__main__":
    main()

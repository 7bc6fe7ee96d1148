"""`scope eval` with YOLOX-Nano (classes car, truck, bus) on three kinds of data, one table each:

1. procedural `scope synth` scenes, 3 seeds, 1080p;
2. fly-overs over the four drone stills in ../shared/data/aerial-cars/dji/stills, 1080p;
3. the real consecutive KIT AIS frames in ../shared/data/aerial-cars/kit-ais (short; a check
   that nothing is tuned to synthetic data).

Policies: full-frame, tiles, interval:5, round-robin, oracle. Scores are class-agnostic over
all labelled vehicles; the tracker is the real one. Each data set is run twice: with
YOLOX-Nano, and with the ideal detector (the true boxes inside each zoom), which shows where
each policy sits on the cost/recall trade-off whatever the detector, plus the ideal-recall
table. Data attribution: KIT AIS Data Set
(CC-BY 3.0); DJI images by Yauhen Kharuzhy and the Minsk OSM community (CC-BY-SA).

    python benchmarks/bench_eval.py [--frames 120] [--conf 0.05]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

SHARED = Path(__file__).resolve().parents[2] / "shared"
YOLOX = SHARED / "models" / "yolox_nano" / "yolox_nano.onnx"
STILLS = SHARED / "data" / "aerial-cars" / "dji" / "stills"
KIT = SHARED / "data" / "aerial-cars" / "kit-ais"
POLICIES = ("full-frame", "tiles", "interval:5", "round-robin", "oracle")


def scope(*args: str) -> str:
    return subprocess.run([sys.executable, "-m", "scopecli.cli", *args], check=True, capture_output=True,
                          text=True).stdout


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=120, help="frames per synthetic sequence")
    parser.add_argument("--conf", default="0.05", help="detector threshold (low: AP integrates over it)")
    args = parser.parse_args()
    if not YOLOX.exists():
        sys.exit(f"needs {YOLOX} (../shared beside the checkout)")
    with tempfile.TemporaryDirectory() as tmp:
        procedural, flyovers = Path(tmp) / "procedural", Path(tmp) / "flyovers"
        for seed in (1, 2, 3):
            scope("synth", str(procedural), "--seed", str(seed), "--frames", str(args.frames), "--no-video")
        for photo in sorted(STILLS.glob("*.JPG")):
            scope("synth", str(flyovers), "--background", str(photo), "--labels", str(photo.with_suffix(".txt")),
                  "--frames", str(args.frames), "--no-video")
        policy_args = [a for p in POLICIES for a in ("--policy", p)]
        for title, data in (("Procedural scenes, seeds 1-3", procedural), ("Fly-overs over the 4 DJI stills", flyovers),
                            ("KIT AIS (MOS, MunichStreet02), real consecutive frames", KIT)):
            print(f"## {title}\n")
            print(scope("eval", "--data", str(data), "--detector", str(YOLOX), "--classes", "car,truck,bus",
                        "--conf", args.conf, "--no-ideal-recall", "-q", *policy_args))
            print(scope("eval", "--data", str(data), "--detector", "ideal", "-q", *policy_args))


if __name__ == "__main__":
    main()

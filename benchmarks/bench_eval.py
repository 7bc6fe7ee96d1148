"""`scope eval` of the policies on data held out of the shipped models' training, one table each:

1. procedural `scope synth` scenes, seeds 7 and 8, 1080p;
2. fly-overs over the drone stills DJI_0019 and DJI_0020, 1080p;
3. the real consecutive KIT AIS MunichStreet02 frames (short; real video, ids by association).

Policies: full-frame, tiles, interval:5, round-robin:4, oracle, and the
shipped ScopeNet policy when there is one. Scores are class-agnostic over all labelled
vehicles; the tracker is the real one. Each data set is run three times: with the shipped
detector (at its own threshold), with YOLOX-Nano (classes car, truck, bus, threshold 0.05),
and with the ideal detector (the true boxes inside each zoom), which shows where each policy
sits on the cost/recall trade-off whatever the detector, plus the ideal-recall table.
Data attribution: KIT AIS Data Set (CC-BY 3.0); DJI images by Yauhen Kharuzhy and the Minsk
OSM community (CC-BY-SA).

    python benchmarks/bench_eval.py [--frames 150]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

SHARED = Path(__file__).resolve().parents[2] / "shared"
YOLOX = SHARED / "models" / "yolox_nano" / "yolox_nano.onnx"
STILLS = [SHARED / "data" / "aerial-cars" / "dji" / "stills" / f"{name}.JPG" for name in ("DJI_0019", "DJI_0020")]
NAMES = SHARED / "data" / "aerial-cars" / "aerial.names"
KIT = SHARED / "data" / "aerial-cars" / "kit-ais" / "MunichStreet02"
POLICIES = ("full-frame", "tiles", "interval:5", "round-robin:4", "oracle")


def scope(*args: str) -> str:
    return subprocess.run([sys.executable, "-m", "scopecli.cli", *args], check=True, capture_output=True,
                          text=True).stdout


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=150, help="frames per synthetic sequence")
    args = parser.parse_args()
    if not YOLOX.exists():
        sys.exit(f"needs {YOLOX} (../shared beside the checkout)")
    from scopecli.policies.scopenet import shipped_policy

    policy = shipped_policy()
    policies = [*POLICIES, *(["scopenet"] if policy else [])]
    policy_args = [a for p in policies for a in ("--policy", p)]
    with tempfile.TemporaryDirectory() as tmp:
        procedural, flyovers = Path(tmp) / "procedural", Path(tmp) / "flyovers"
        for seed in (7, 8):
            scope("synth", str(procedural), "--seed", str(seed), "--frames", str(args.frames), "--no-video")
        for photo in STILLS:
            scope("synth", str(flyovers), "--background", str(photo), "--labels", str(photo.with_suffix(".txt")),
                  "--names", str(NAMES), "--frames", str(args.frames), "--no-video")
        for title, data in (("Procedural scenes, seeds 7 and 8", procedural), ("Fly-overs over DJI_0019 and DJI_0020", flyovers),
                            ("KIT AIS MunichStreet02, real consecutive frames", KIT)):
            print(f"## {title}\n")
            print(scope("eval", "--data", str(data), "--no-ideal-recall", "-q", *policy_args))
            print(scope("eval", "--data", str(data), "--detector", str(YOLOX), "--classes", "car,truck,bus",
                        "--conf", "0.05", "--no-ideal-recall", "-q", *policy_args))
            print(scope("eval", "--data", str(data), "--detector", "ideal", "-q", *policy_args))


if __name__ == "__main__":
    main()

"""The zoom grid on real frames of several sizes: `--grid auto` (tiles of about the detector's
input at full resolution) against the fixed 2x3, for the fixed schedules, with the shipped
detector and the real tracker (AP@0.5, detector calls per frame in brackets).

Real data in ../shared: KIT AIS MunichStreet02 (1284x377; held out of the shipped detector's
training), KIT AIS MOS (684x547; in its training), DJI-00760 (1920x1080; held out), HIT-UAV
val (640x512 thermal; held out, its training had HIT-UAV train). Attribution: KIT AIS Data
Set (CC-BY 3.0); DJI images by Yauhen Kharuzhy and the Minsk OSM community (CC-BY-SA);
HIT-UAV (CC BY 4.0, Suo et al., Scientific Data 10, 227, 2023).

    python benchmarks/bench_grid.py
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
SETS = {"KIT MunichStreet02 (1284x377)": DATA / "aerial-cars" / "kit-ais" / "MunichStreet02",
        "KIT MOS (684x547)": DATA / "aerial-cars" / "kit-ais" / "MOS",
        "DJI-00760 (1920x1080)": DATA / "aerial-cars" / "dji" / "DJI-00760",
        "HIT-UAV val (640x512, thermal)": DATA / "hit-uav" / "val"}
POLICIES = ("tiles", "interval:5", "round-robin:4", "full-frame")


def run(data: Path, grid: str, out: Path) -> dict[str, str]:
    subprocess.run([sys.executable, "-m", "scopecli.cli", "eval", "--data", str(data), "--grid", grid, "-q",
                    "--no-ideal-recall", "-o", str(out), *[a for p in POLICIES for a in ("--policy", p)]],
                   check=True, capture_output=True)
    rows = json.loads((out / "eval.json").read_text())["pipeline"]
    return {r["policy"]: f"{r['AP50']:.3f} ({r['detector_calls_per_frame']:.2f})" for r in rows}


def main() -> None:
    if not DATA.exists():
        sys.exit(f"needs {DATA} (../shared beside the checkout)")
    print("| data | grid | " + " | ".join(POLICIES) + " |")
    print("|---|---|" + "---|" * len(POLICIES))
    with tempfile.TemporaryDirectory() as tmp:
        for name, data in SETS.items():
            for grid in ("2x3", "auto"):
                cells = run(data, grid, Path(tmp) / "eval")
                print(f"| {name} | {grid} | " + " | ".join(cells[p] for p in POLICIES) + " |", flush=True)


if __name__ == "__main__":
    main()

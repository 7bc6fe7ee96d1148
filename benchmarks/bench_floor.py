"""The look floor under the shipped policy (`--max-look-gap`), per sequence: what each gap
costs in key-frames and gives in recall, next to round-robin at the same key-frame ratio.

The gap is chosen on the validation sequences and reported on the held-out ones:
- validation: procedural seed 5; fly-overs over DJI_0005 frames 0118 and 0176 (frames the
  policy did not train on); KIT AIS MOS (real consecutive frames);
- held out: procedural seeds 7 and 8; fly-overs over the stills DJI_0019 and DJI_0020 and the
  frame DJI-00760-00021; KIT AIS MunichStreet02 (real consecutive frames).
Part 1: the policy alone with an ideal detector and ideal tracker (`scope eval --detector
ideal`, recall of object-frames at containment 0.5). Part 2: the shipped detector and the
real tracker (AP@0.5) on every sequence. Data attribution: KIT AIS Data Set (CC-BY 3.0);
DJI images by Yauhen Kharuzhy and the Minsk OSM community (CC-BY-SA).

    python benchmarks/bench_floor.py [--frames 150] [--gaps 0,12,default,48,96]

(`default`: no --max-look-gap, the default of 4 frames per tile: 24 on the 2x3 grid, 8 on
KIT's 1x2 and 4 on MOS's single tile.)
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

SHARED = Path(__file__).resolve().parents[2] / "shared"
CARS = SHARED / "data" / "aerial-cars"
NAMES = CARS / "aerial.names"


def scope(*args: str) -> str:
    return subprocess.run([sys.executable, "-m", "scopecli.cli", *args], check=True, capture_output=True,
                          text=True).stdout


def sequences(root: Path, frames: int) -> dict[str, dict[str, Path]]:
    """split -> sequence name -> folder scope eval reads."""
    photos = {"validation": [CARS / "dji" / "DJI_0005" / f"DJI_0005-{f}.jpg" for f in ("0118", "0176")],
              "held out": [CARS / "dji" / "stills" / "DJI_0019.JPG", CARS / "dji" / "stills" / "DJI_0020.JPG",
                           CARS / "dji" / "DJI-00760" / "DJI-00760-00021.jpg"]}
    seeds = {"validation": [5], "held out": [7, 8]}
    real = {"validation": [CARS / "kit-ais" / "MOS"], "held out": [CARS / "kit-ais" / "MunichStreet02"]}
    out: dict[str, dict[str, Path]] = {}
    for split in ("validation", "held out"):
        found = out.setdefault(split, {})
        for seed in seeds[split]:
            folder = root / f"procedural-{seed}"
            scope("synth", str(folder), "--seed", str(seed), "--frames", str(frames), "--no-video")
            found[f"procedural-{seed}"] = folder
        for photo in photos[split]:
            folder = root / f"flyover-{photo.stem}"
            scope("synth", str(folder), "--background", str(photo), "--labels", str(photo.with_suffix(".txt")),
                  "--names", str(NAMES), "--frames", str(frames), "--no-video", "--name", f"flyover-{photo.stem}")
            found[f"flyover-{photo.stem}"] = folder
        for folder in real[split]:
            found[f"KIT {folder.name} (real)"] = folder
    return out


def _gap(gap: str) -> list[str]:
    return [] if gap == "default" else ["--max-look-gap", gap]


def ideal(folder: Path, gap: str, tmp: Path) -> dict[str, dict]:
    out = tmp / "eval"
    scope("eval", "--data", str(folder), "--detector", "ideal", "--policy", "scopenet", *_gap(gap),
          "--containment", "0.5", "-q", "-o", str(out))
    return {r["policy"].split(":")[0]: r for r in json.loads((out / "eval.json").read_text())["ideal_recall"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=150, help="frames per synthetic sequence")
    parser.add_argument("--gaps", default="0,12,default,48,96", help="gaps to compare (0: no floor; default: the default)")
    args = parser.parse_args()
    if not CARS.exists():
        sys.exit(f"needs {CARS} (../shared beside the checkout)")
    gaps = args.gaps.split(",")
    if any(g != "default" and not g.isdigit() for g in gaps):
        parser.error(f"--gaps {args.gaps!r}: comma-separated frame counts or 'default'")
    with tempfile.TemporaryDirectory() as tmp:
        splits = sequences(Path(tmp), args.frames)
        print("## The policy alone, ideal detector and tracker: recall@0.5 (key-frames) / round-robin's recall "
              "at the same key-frames\n")
        print("| split | sequence | " + " | ".join(f"gap {'off' if g == '0' else g}" for g in gaps) + " | oracle |")
        print("|---|---|" + "---|" * (len(gaps) + 1))
        for split, seqs in splits.items():
            for name, folder in seqs.items():
                cells = []
                for gap in gaps:
                    rows = ideal(folder, gap, Path(tmp))
                    net, rr = rows["scopenet"], rows["round-robin"]
                    cells.append(f"{net['recall@0.5']:.3f} ({net['keyframe_ratio']:.2f}) / {rr['recall@0.5']:.3f}")
                print(f"| {split} | {name} | " + " | ".join(cells)
                      + f" | {rows['oracle']['recall@0.5']:.3f} ({rows['oracle']['keyframe_ratio']:.2f}) |", flush=True)
        print("\n## Shipped detector, real tracker: AP@0.5 (detector calls per frame)\n")
        policies = [f"scopenet gap {'off' if g == '0' else g}" for g in gaps] + ["round-robin:4", "full-frame", "tiles"]
        print("| split | sequence | " + " | ".join(policies) + " |")
        print("|---|---|" + "---|" * len(policies))
        for split, seqs in splits.items():
            for name, folder in seqs.items():
                cells = []
                for gap in gaps:
                    cells.append(_ap(folder, ["scopenet"], Path(tmp), gap)["scopenet"])
                fixed = _ap(folder, ["round-robin:4", "full-frame", "tiles"], Path(tmp), "0")
                print(f"| {split} | {name} | " + " | ".join(cells + list(fixed.values())) + " |", flush=True)


def _ap(folder: Path, policies: list[str], tmp: Path, gap: str) -> dict[str, str]:
    out = tmp / "eval-ap"
    scope("eval", "--data", str(folder), "--no-ideal-recall", *_gap(gap), "-q", "-o", str(out),
          *[a for p in policies for a in ("--policy", p)])
    rows = json.loads((out / "eval.json").read_text())["pipeline"]
    return {r["policy"]: f"{r['AP50']:.3f} ({r['detector_calls_per_frame']:.2f})" for r in rows}


if __name__ == "__main__":
    main()

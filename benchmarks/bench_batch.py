"""Many inputs and long videos on Ray: `scope detect` sequential against `--workers N`, and one
long clip unsplit against `--segment-seconds S --workers N`, side by side in one run.

    pip install '.[ray]' && python benchmarks/bench_batch.py [--clips 8] [--clip-seconds 8] [--long-seconds 120]

Part 1: `--clips` procedural 1080p clips (100 vehicles, 30 fps), every default (the shipped
detector and policy, all writers), run one after another and as `--workers N` tasks; the
throughput ratio. Part 2: one `--long-seconds` 1280x720 clip run whole and in segments; wall
time ratio, and MOTA, IDF1 and HOTA of both against the clip's true boxes.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from scopecli.core.detections import Detections
from scopecli.data.synth import roads, write_video
from scopecli.evaluate.metrics import mot_metrics


def detect(inputs: list[Path], out: Path, *extra: str) -> tuple[float, list[dict]]:
    start = time.perf_counter()
    done = subprocess.run(["scope", "detect", *map(str, inputs), "-o", str(out), "-q", *extra], check=True,
                          capture_output=True, text=True)
    return time.perf_counter() - start, [json.loads(line) for line in done.stdout.splitlines()]


def tracks_of(mot: Path, frames: int) -> list[Detections]:
    rows = np.loadtxt(mot, delimiter=",", ndmin=2)
    out = []
    for i in range(frames):
        mine = rows[rows[:, 0] == i + 1]
        out.append(Detections(np.c_[mine[:, 2:4], mine[:, 2:4] + mine[:, 4:6]], mine[:, 6], np.zeros(len(mine)),
                              mine[:, 1].astype(int)))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clips", type=int, default=8)
    parser.add_argument("--clip-seconds", type=float, default=8.0)
    parser.add_argument("--long-seconds", type=float, default=120.0)
    parser.add_argument("--segment-seconds", type=float, default=30.0)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 2)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        clips = []
        for k in range(args.clips):
            clips.append(root / f"clip{k}.mp4")
            frames = round(args.clip_seconds * 30)
            write_video(str(clips[-1]), roads(1920, 1080, 100, k, frames), frames, 30.0)
        frames = round(args.long_seconds * 30)
        long_clip = root / "long.mp4"
        truth = write_video(str(long_clip), roads(1280, 720, 60, 99, frames), frames, 30.0)

        print("| run | inputs | frames | wall s | frames/s | ratio |")
        print("|---|---|---|---|---|---|")
        seq_s, seq = detect(clips, root / "seq")
        par_s, par = detect(clips, root / "par", "--workers", str(args.workers))
        n = sum(r["frames"] for r in seq)
        assert all(r["status"] == "ok" for r in seq + par)
        same = all((root / "seq" / f"{c.stem}{s}").read_bytes() == (root / "par" / f"{c.stem}{s}").read_bytes()
                   for c in clips for s in (".mot.txt", ".visdrone.txt", ".coco.json"))
        print(f"| sequential | {len(clips)} x {args.clip_seconds:g} s 1080p | {n} | {seq_s:.1f} | {n / seq_s:.1f} | 1.00 |")
        print(f"| --workers {args.workers} | {len(clips)} x {args.clip_seconds:g} s 1080p | {n} | {par_s:.1f} | "
              f"{n / par_s:.1f} | {seq_s / par_s:.2f} |")
        print(f"\nbox files identical to the sequential run's: {same}\n")

        print("| run | frames | wall s | ratio | segments | MOTA | IDF1 | HOTA |")
        print("|---|---|---|---|---|---|---|---|")
        whole_s, (whole,) = detect([long_clip], root / "whole")
        split_s, (split,) = detect([long_clip], root / "split", "--workers", str(args.workers), "--segment-seconds",
                                   str(args.segment_seconds))
        for name, seconds, record, folder in (("unsplit", whole_s, whole, "whole"),
                                              (f"--segment-seconds {args.segment_seconds:g} --workers {args.workers}",
                                               split_s, split, "split")):
            m = mot_metrics([truth], [tracks_of(root / folder / "long.mot.txt", frames)])
            print(f"| {name} | {record['frames']} | {seconds:.1f} | {whole_s / seconds:.2f} | {record.get('segments', 1)} | "
                  f"{m['MOTA']:.4f} | {m['IDF1']:.4f} | {m['HOTA']:.4f} |")


if __name__ == "__main__":
    main()

"""How much of what a look would find scout's features can tell, by the resolution of the grey
its change map is read on (`observation.GREY_ACROSS`, points across the frame; 32 is one point
a cell). Per sequence, a random policy under a budget records each frame's tile features beside
the untracked vehicles in each tile (as `scope train --target scout` records them, zooms
answered by the truth at the shipped detector's recall by size); a quadratic least-squares fit
of log(1 + untracked) on the features gives the share of its variance explained (R2), with and
without the change feature, and the correlation of change alone.

    python benchmarks/bench_scout_grey.py --data runs/scout/val [--across 32,120,240,480] [--budget 0.1]
"""

from __future__ import annotations

import argparse

import numpy as np

from scopecli.data.datasets import open_dataset
from scopecli.policies import observation
from scopecli.policies.floor import Floor
from scopecli.policies.scout import FEATURES
from scopecli.training.train_policy import zoom_recall
from scopecli.training.train_scout import Recorder, run


def explained(x: np.ndarray, y: np.ndarray) -> float:
    """R2 of a least-squares fit of y on the columns of x and their squares."""
    design = np.c_[x, x ** 2, np.ones(len(x))]
    residual = y - design @ np.linalg.lstsq(design, y, rcond=None)[0]
    return float(1 - residual.var() / y.var())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", action="append", required=True, help="fully labelled sequences (repeatable)")
    parser.add_argument("--across", default="32,120,240,480", help="grey points across the frame, comma-separated")
    parser.add_argument("--budget", type=float, default=0.1, help="detector calls a frame of the random policy")
    args = parser.parse_args()
    seqs = [s for d in args.data for s in open_dataset(d)]
    recall = zoom_recall("shipped", seqs)
    change = FEATURES.index("change")
    print("| sequence | grey points across | R2, all features | R2 without change | correlation of change |")
    print("|---|---|---|---|---|")
    for seq in seqs:
        for across in (int(a) for a in args.across.split(",")):
            observation.GREY_ACROSS = across  # read by observation.grey on every frame
            recorder = Recorder(seq.truth, None, np.random.default_rng(0), 0.0)
            run(seq, Floor(recorder, None, budget=args.budget), recall, 0)
            x, y = np.concatenate(recorder.x), np.log1p(np.concatenate(recorder.y))
            # a change map that stays 0 has no correlation: nan
            alone = np.corrcoef(x[:, change], y)[0, 1] if x[:, change].std() > 0 else float("nan")
            print(f"| {seq.name} | {across} | {explained(x, y):.3f} | {explained(np.delete(x, change, 1), y):.3f} | "
                  f"{alone:.3f} |", flush=True)


if __name__ == "__main__":
    main()

"""Scout against round-robin under several seeds of the zoom failures, scored as its training
validates (`scope train --target scout`): the share of true object-frames tracked, per
sequence and pooled, zooms answered by the truth at a detector's recall by size, the real
tracker. A seed decides which zooms fail; the spread across seeds is the noise of one
validation score.

    bash weights_export/scout.sh's synth lines (or any fully labelled sequences), then
    python benchmarks/bench_scout_seeds.py --data runs/scout/train --val runs/scout/val [--seeds 4]

`--data` is what the recall by size is measured on (the training sequences, as in training).
"""

from __future__ import annotations

import argparse

import numpy as np

from scopecli.data.datasets import open_dataset
from scopecli.evaluate.metrics import discovery
from scopecli.policies.floor import Floor, parse_budgets
from scopecli.policies.registry import make_policy
from scopecli.policies.scout import ScoutModel, ScoutPolicy, shipped_scout
from scopecli.training.train_policy import zoom_recall
from scopecli.training.train_scout import run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", action="append", required=True, help="sequences the recall by size is measured on")
    parser.add_argument("--val", action="append", required=True, help="fully labelled sequences scored")
    parser.add_argument("--model", default=None, help="a scout.json (default: the shipped one)")
    parser.add_argument("--budgets", default="0.05,0.1,0.25")
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--zoom-recall", default="shipped", help="as scope train's --zoom-recall")
    args = parser.parse_args()
    val = [s for d in args.val for s in open_dataset(d)]
    recall = zoom_recall(args.zoom_recall, [s for d in args.data for s in open_dataset(d)])
    model = ScoutModel.load(args.model or shipped_scout())
    budgets = parse_budgets(args.budgets)
    policies = {"scout": lambda b: Floor(ScoutPolicy(model), None, budget=b),
                "round-robin": lambda b: make_policy("round-robin", budget=b)}
    print("| seed | budget | sequence | scout | round-robin | scout - round-robin |")
    print("|---|---|---|---|---|---|")
    gains = []
    for seed in range(args.seeds):
        per_budget = []
        for budget in budgets:
            tracks = {name: [run(seq, make(budget), recall, seed + k) for k, seq in enumerate(val)]
                      for name, make in policies.items()}
            groups = [(seq.name, [k]) for k, seq in enumerate(val)] + [("pooled", list(range(len(val))))]
            for group, members in groups:
                share = {name: discovery([val[k].truth for k in members], [t[k] for k in members])["tracked"]
                         for name, t in tracks.items()}
                print(f"| {seed} | {budget:g} | {group} | {share['scout']:.3f} | {share['round-robin']:.3f} "
                      f"| {share['scout'] - share['round-robin']:+.3f} |")
            per_budget.append(share["scout"] - share["round-robin"])
        gains.append(float(np.mean(per_budget)))
    print(f"\nValidation gain (pooled, mean over budgets) by seed: {', '.join(f'{g:+.3f}' for g in gains)}; "
          f"mean {np.mean(gains):+.3f}, spread {max(gains) - min(gains):.3f}")


if __name__ == "__main__":
    main()

"""A training run's folder, shared by both trainers: checkpoints written atomically with
`last.json` naming the newest, and the metrics CSV read back for plots."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import torch


def save_checkpoint(out: Path, name: str, ckpt: dict, progress: dict[str, int]) -> Path:
    """Write `out/checkpoints/<name>.pt` under a temporary name, then point last.json at it."""
    path = out / "checkpoints" / f"{name}.pt"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".partial")
    torch.save(ckpt, tmp)
    tmp.replace(path)
    (out / "last.json").write_text(json.dumps({"checkpoint": str(path), **progress}) + "\n")
    return path


def metrics_and_pyplot(metrics: Path):
    """The rows of metrics.csv and matplotlib's pyplot on a file-only backend (None, None
    when there is nothing to plot)."""
    with open(metrics) as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return None, None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return rows, plt

"""A training run's folder, shared by both trainers: checkpoints written atomically with
`last.json` naming the newest, read back safely, and the metrics CSV read back for plots."""

from __future__ import annotations

import csv
import json
import pickle
import shutil
from pathlib import Path

import torch

from scopecli.core.errors import ScopeError
from scopecli.core.files import replacing


def save_checkpoint(out: Path, name: str, ckpt: dict, progress: dict[str, int] | None) -> Path:
    """Write `out/checkpoints/<name>.pt` under a temporary name, then point last.json at it
    (unless `progress` is None: a checkpoint a run does not go on from)."""
    path = out / "checkpoints" / f"{name}.pt"
    path.parent.mkdir(parents=True, exist_ok=True)
    with replacing(path) as tmp:
        torch.save(ckpt, tmp)
    if progress is not None:
        (out / "last.json").write_text(json.dumps({"checkpoint": str(path), **progress}) + "\n")
    return path


def keep_best(out: Path, path: Path, score: float, best: float) -> float:
    """Copy the checkpoint at `path` to `out/checkpoints/best.pt` when its validation `score`
    beats `best` (the first of equals stays); returns the best score so far."""
    if score > best:
        shutil.copyfile(path, out / "checkpoints" / "best.pt")
    return max(best, score)


KINDS = {"policy": "a `scope train` (policy)", "detector": "a `scope train --target detector`"}


def load_checkpoint(path: Path, what: str, kinds: tuple[str, ...] = ("policy",)) -> dict:
    """A checkpoint as plain data. A checkpoint is a pickle, and unpickling can run code, so
    only tensors, numbers, strings, lists, tuples and dicts are accepted (torch's
    `weights_only`): a crafted or foreign file is refused, never executed. `kinds` are the
    trainers it may come from (a detector checkpoint says kind "detector"); `what` is the
    option or argument that named the file, for the message."""
    path = Path(path)
    if not path.is_file():
        raise ScopeError(f"{what} {path}: no such checkpoint")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, ValueError, OSError, EOFError, AttributeError, ImportError,
            TypeError, IndexError, KeyError) as exc:
        first = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else type(exc).__name__
        raise ScopeError(f"{what} {path}: not a scope train checkpoint, or one holding more than plain data "
                         f"(refused: {first})") from None
    if not isinstance(ckpt, dict) or "model" not in ckpt or ckpt.get("kind", "policy") not in kinds:
        raise ScopeError(f"{what} {path}: not {' or '.join(KINDS[k] for k in kinds)} checkpoint")
    return ckpt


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

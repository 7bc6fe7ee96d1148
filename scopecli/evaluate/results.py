"""Tracking results already written (by `scope detect` or another tracker), read back to be
scored against the annotations without running anything: MOTChallenge files
(`frame,id,left,top,width,height,score,...`) and VisDrone-VID files (the same, then the
category), frames 1-based."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from scopecli.core.detections import Detections
from scopecli.core.errors import ScopeError
from scopecli.data.datasets import VISDRONE_NAMES, Sequence, read_rows

SUFFIXES = (".visdrone.txt", ".mot.txt", ".txt")  # looked for in this order (VisDrone files carry classes)


def find(folder: Path, seq: Sequence) -> Path:
    """The result file of a sequence in `folder`, named after it."""
    for suffix in SUFFIXES:
        if (folder / f"{seq.name}{suffix}").is_file():
            return folder / f"{seq.name}{suffix}"
    raise ScopeError(f"{folder}: no result file for sequence {seq.name} "
                     f"({', '.join(seq.name + s for s in SUFFIXES)})")


def read(path: Path, frames: int) -> tuple[list[Detections], list[str] | None]:
    """Per frame, the tracks of a result file for a sequence of `frames` frames; and the class
    names its class ids index (VisDrone's categories), or None for MOT files, which have none."""
    visdrone = path.name.endswith(".visdrone.txt")
    rows = read_rows(path, 8 if visdrone else 6, integers=(0, 1, 7) if visdrone else (0, 1))
    per_frame: list[list[tuple[float, ...]]] = [[] for _ in range(frames)]
    for lineno, v in rows:
        if not 1 <= v[0] <= frames:
            raise ScopeError(f"{path}:{lineno}: frame {int(v[0])}, but the sequence has {frames} frames")
        if visdrone and not 0 <= v[7] < len(VISDRONE_NAMES):
            raise ScopeError(f"{path}:{lineno}: category {int(v[7])} is not a VisDrone category "
                             f"(0-{len(VISDRONE_NAMES) - 1}: {', '.join(VISDRONE_NAMES)})")
        # id, left, top, width, height, score (1 where a MOT file has none), category
        per_frame[int(v[0]) - 1].append((*v[1:6], v[6] if len(v) > 6 else 1.0, v[7] if visdrone else 0.0))
    out = []
    for found in per_frame:
        a = np.array(found, np.float64).reshape(-1, 7)
        out.append(Detections(np.c_[a[:, 1:3], a[:, 1:3] + a[:, 3:5]], a[:, 5], a[:, 6].astype(np.int64),
                              a[:, 0].astype(np.int64)))
    return out, (VISDRONE_NAMES if visdrone else None)

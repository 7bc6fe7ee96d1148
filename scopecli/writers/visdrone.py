"""VisDrone-VID result files."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from scopecli.core.result import FrameResult
from scopecli.writers.base import Clip, LineWriter, xywh

# VisDrone-VID object categories, for writing results under the toolkit's ids. VisDrone has no
# "vehicle": a detector of one vehicle class (the shipped one) writes car, which nearly all
# of them are; "others" (11) is a category VisDrone's evaluation ignores.
VISDRONE_CATEGORIES = {
    "pedestrian": 1, "person": 1, "people": 2, "bicycle": 3, "car": 4, "vehicle": 4, "van": 5, "minibus": 5,
    "truck": 6, "tricycle": 7, "awning-tricycle": 8, "bus": 9, "motor": 10, "motorbike": 10,
    "motorcycle": 10,
}
VISDRONE_OTHERS = 11


class VisDroneWriter(LineWriter):
    """VisDrone-VID results: frame,id,left,top,width,height,score,category,-1,-1; each
    frame's rows sorted by score, as the toolkit's evaluation expects."""

    def __init__(self, target: Path, names: list[str]) -> None:
        super().__init__(target)
        self.category = np.array([VISDRONE_CATEGORIES.get(n.lower(), VISDRONE_OTHERS) for n in names] or [0])

    @classmethod
    def open(cls, target: Path, clip: Clip) -> VisDroneWriter:
        return cls(target, clip.names)

    def write(self, result: FrameResult) -> None:
        t = result.tracks
        order = np.argsort(-t.confidence, kind="stable")
        boxes = xywh(t.xyxy)
        for i in order:
            x, y, w, h = boxes[i]
            self.file.handle.write(
                f"{result.index + 1},{t.tracker_id[i]},{x:.2f},{y:.2f},{w:.2f},{h:.2f},"
                f"{t.confidence[i]:.4f},{self.category[t.class_id[i]]},-1,-1\n"
            )

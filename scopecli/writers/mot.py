"""MOTChallenge box files."""

from __future__ import annotations

from scopecli.core.result import FrameResult
from scopecli.writers.base import LineWriter, xywh


class MotWriter(LineWriter):
    """MOTChallenge: frame,id,left,top,width,height,conf,-1,-1,-1 (frames 1-based)."""

    def write(self, result: FrameResult) -> None:
        t = result.tracks
        for tid, (x, y, w, h), conf in zip(t.tracker_id, xywh(t.xyxy), t.confidence):
            self.file.handle.write(f"{result.index + 1},{tid},{x:.2f},{y:.2f},{w:.2f},{h:.2f},{conf:.4f},-1,-1,-1\n")

"""What the frame loop hands the writers after each frame."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from scopecli.core.detections import Detections
from scopecli.core.grid import Rect


@dataclass
class FrameResult:
    """What the pipeline knows after one frame: the tracks and where the detector looked."""

    index: int  # 0-based source frame
    image: np.ndarray
    tracks: Detections
    regions: list[Rect] = field(default_factory=list)

    @property
    def keyframe(self) -> bool:
        return bool(self.regions)

"""The one box container every stage takes and returns.

Numpy-first: a `Detections` is a set of parallel arrays, filtered with boolean masks
(`dets[dets.confidence > 0.5]`), so stages never loop over Python box objects.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def _empty_ids() -> np.ndarray:
    return np.zeros(0, dtype=np.int64)


@dataclass
class Detections:
    """Boxes in pixel coordinates of one image: xyxy (N, 4), confidence (N,), class_id (N,).

    `tracker_id` (N,) is -1 for boxes that belong to no track.
    """

    xyxy: np.ndarray
    confidence: np.ndarray
    class_id: np.ndarray
    tracker_id: np.ndarray = field(default_factory=_empty_ids)

    def __post_init__(self) -> None:
        self.xyxy = np.asarray(self.xyxy, dtype=np.float32).reshape(-1, 4)
        n = len(self.xyxy)
        self.confidence = np.asarray(self.confidence, dtype=np.float32).reshape(n)
        self.class_id = np.asarray(self.class_id, dtype=np.int64).reshape(n)
        tid = np.asarray(self.tracker_id, dtype=np.int64).reshape(-1)
        self.tracker_id = tid if len(tid) == n else np.full(n, -1, dtype=np.int64)

    @classmethod
    def empty(cls) -> Detections:
        return cls(np.zeros((0, 4)), np.zeros(0), np.zeros(0))

    @classmethod
    def merge(cls, parts: list[Detections]) -> Detections:
        parts = [p for p in parts if len(p)]
        if not parts:
            return cls.empty()
        return cls(
            np.concatenate([p.xyxy for p in parts]),
            np.concatenate([p.confidence for p in parts]),
            np.concatenate([p.class_id for p in parts]),
            np.concatenate([p.tracker_id for p in parts]),
        )

    def __len__(self) -> int:
        return len(self.xyxy)

    def __getitem__(self, index: np.ndarray | slice | list[int]) -> Detections:
        return Detections(
            self.xyxy[index], self.confidence[index], self.class_id[index], self.tracker_id[index]
        )

    def shifted(self, dx: float, dy: float) -> Detections:
        """The same boxes moved by (dx, dy): maps tile coordinates to frame coordinates."""
        offset = np.array([dx, dy, dx, dy], dtype=np.float32)
        return Detections(self.xyxy + offset, self.confidence, self.class_id, self.tracker_id)

    @property
    def center(self) -> np.ndarray:
        return np.stack(
            [(self.xyxy[:, 0] + self.xyxy[:, 2]) / 2, (self.xyxy[:, 1] + self.xyxy[:, 3]) / 2], axis=1
        )

"""The one box container every stage takes and returns.

Numpy-first: a `Detections` is a set of parallel arrays, filtered with boolean masks
(`dets[dets.confidence > 0.5]`), so stages never loop over Python box objects. Per-box fields
that only some producers have (a dataset's category names, VisDrone's occlusion flags) ride
along in `data` and are filtered, shifted and merged with the boxes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def _empty_ids() -> np.ndarray:
    return np.zeros(0, dtype=np.int64)


@dataclass
class Detections:
    """Boxes in pixel coordinates of one image: xyxy (N, 4), confidence (N,), class_id (N,).

    `tracker_id` (N,) is -1 for boxes that belong to no track (left empty: all -1). Every
    array must have one entry per box: a mismatch is an error here, not a silent reshape.
    """

    xyxy: np.ndarray
    confidence: np.ndarray
    class_id: np.ndarray
    tracker_id: np.ndarray = field(default_factory=_empty_ids)
    data: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        xyxy = np.asarray(self.xyxy, dtype=np.float32)
        if xyxy.size == 0:
            xyxy = xyxy.reshape(0, 4)
        if xyxy.ndim != 2 or xyxy.shape[1] != 4:
            raise ValueError(f"xyxy must be (N, 4) boxes, not an array of shape {xyxy.shape}")
        self.xyxy, n = xyxy, len(xyxy)
        self.confidence = self._per_box("confidence", self.confidence, np.float32, n)
        self.class_id = self._per_box("class_id", self.class_id, np.int64, n)
        tid = np.asarray(self.tracker_id, dtype=np.int64).reshape(-1)
        self.tracker_id = np.full(n, -1, dtype=np.int64) if len(tid) == 0 and n else self._per_box("tracker_id", tid, np.int64, n)
        self.data = {k: self._per_box(k, v, None, n) for k, v in self.data.items()}

    @staticmethod
    def _per_box(name: str, values: object, dtype: type | None, n: int) -> np.ndarray:
        array = np.asarray(values, dtype=dtype)
        if array.ndim == 0 or len(array) != n:
            raise ValueError(f"{name} has {array.size if array.ndim == 0 else len(array)} entries for {n} boxes")
        return array

    @classmethod
    def empty(cls) -> Detections:
        return cls(np.zeros((0, 4)), np.zeros(0), np.zeros(0))

    @classmethod
    def merge(cls, parts: list[Detections]) -> Detections:
        parts = [p for p in parts if len(p)]
        if not parts:
            return cls.empty()
        keys = set(parts[0].data)
        if any(set(p.data) != keys for p in parts):
            raise ValueError("cannot merge detections with different data fields")
        return cls(
            np.concatenate([p.xyxy for p in parts]),
            np.concatenate([p.confidence for p in parts]),
            np.concatenate([p.class_id for p in parts]),
            np.concatenate([p.tracker_id for p in parts]),
            {k: np.concatenate([p.data[k] for p in parts]) for k in keys},
        )

    def __len__(self) -> int:
        return len(self.xyxy)

    def __getitem__(self, index: int | np.ndarray | slice | list[int]) -> Detections:
        if isinstance(index, (int, np.integer)):
            index = [index]  # one box is still a container
        return self._like(self.xyxy[index], self.confidence[index], self.class_id[index], self.tracker_id[index],
                          {k: v[index] for k, v in self.data.items()})

    def _like(self, xyxy: np.ndarray, confidence: np.ndarray, class_id: np.ndarray, tracker_id: np.ndarray,
              data: dict[str, np.ndarray]) -> Detections:
        """The same kind of container with other boxes (subclasses keep their extra state)."""
        return Detections(xyxy, confidence, class_id, tracker_id, data)

    def shifted(self, dx: float, dy: float) -> Detections:
        """The same boxes moved by (dx, dy): maps tile coordinates to frame coordinates."""
        offset = np.array([dx, dy, dx, dy], dtype=np.float32)
        return self._like(self.xyxy + offset, self.confidence, self.class_id, self.tracker_id, self.data)

    def to_supervision(self, names: list[str] | None = None) -> object:
        """The same boxes as a `supervision.Detections` (`pip install supervision`), for its
        annotators, zones and line counters. Untracked boxes (all -1) have no tracker ids there;
        `names` (the detector's) fill its `class_name` data."""
        import supervision as sv

        data = dict(self.data)
        if names is not None:
            data["class_name"] = np.array([names[c] if 0 <= c < len(names) else str(c) for c in self.class_id])
        tracked = len(self) and (self.tracker_id >= 0).any()
        return sv.Detections(xyxy=self.xyxy.astype(np.float32), confidence=self.confidence, class_id=self.class_id,
                             tracker_id=self.tracker_id if tracked else None, data=data)

    @classmethod
    def from_supervision(cls, detections: object) -> Detections:
        """A `supervision.Detections` as scope's: missing confidences are 1, missing classes 0,
        missing tracker ids -1; its per-box `data` rides along."""
        n = len(detections.xyxy)
        confidence = detections.confidence if detections.confidence is not None else np.ones(n)
        class_id = detections.class_id if detections.class_id is not None else np.zeros(n)
        tracker_id = detections.tracker_id if detections.tracker_id is not None else np.full(n, -1)
        return cls(detections.xyxy, confidence, class_id, tracker_id, {k: np.asarray(v) for k, v in detections.data.items()})

    @property
    def center(self) -> np.ndarray:
        return np.stack(
            [(self.xyxy[:, 0] + self.xyxy[:, 2]) / 2, (self.xyxy[:, 1] + self.xyxy[:, 3]) / 2], axis=1
        )

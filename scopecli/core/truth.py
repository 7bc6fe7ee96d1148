"""Ground truth, as `Detections`: the annotations of a frame, and an image with its labels."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from scopecli.core import boxes
from scopecli.core.detections import Detections

_NO_REGIONS = np.zeros((0, 4), np.float32)


class FrameTruth(Detections):
    """The true boxes of one frame: a `Detections` whose tracker ids are the objects' ids
    (`ids`), with confidence 1, category names in `data["category"]` (`category`), class ids
    where the consumer has a class list (else -1), and `ignore` regions (M, 4) inside which
    nothing is scored. Further per-box fields of the annotations go in `data` too."""

    def __init__(self, xyxy: np.ndarray, ids: np.ndarray, category: np.ndarray, ignore: np.ndarray | None = None,
                 class_id: np.ndarray | None = None, **fields: np.ndarray) -> None:
        n = len(np.asarray(ids))
        super().__init__(xyxy, np.ones(n, np.float32), np.full(n, -1) if class_id is None else class_id, ids,
                         {"category": np.asarray(category, dtype=object), **fields})
        self.ignore = _NO_REGIONS if ignore is None else np.asarray(ignore, np.float32).reshape(-1, 4)

    @property
    def ids(self) -> np.ndarray:
        return self.tracker_id

    @ids.setter
    def ids(self, value: np.ndarray) -> None:
        self.tracker_id = self._per_box("ids", value, np.int64, len(self))

    @property
    def category(self) -> np.ndarray:
        return self.data["category"]

    @classmethod
    def empty(cls) -> FrameTruth:
        return cls(np.zeros((0, 4), np.float32), np.zeros(0, np.int64), np.zeros(0, dtype=object))

    def _like(self, xyxy, confidence, class_id, tracker_id, data) -> FrameTruth:
        return self.with_regions(xyxy, tracker_id, data, class_id, self.ignore)

    @classmethod
    def with_regions(cls, xyxy, ids, data, class_id, ignore) -> FrameTruth:
        fields = dict(data)
        return cls(xyxy, ids, fields.pop("category"), ignore, class_id, **fields)

    def crop(self, rect: tuple[int, int, int, int]) -> FrameTruth:
        """The truth of a sub-image, in its pixels: boxes at least half inside it and ignore
        regions that reach into it, clipped to it."""
        shift, size = np.array(rect[:2] * 2, np.float32), (rect[2] - rect[0], rect[3] - rect[1])
        keep = boxes.containment(self.xyxy, rect) >= 0.5 - 1e-6 if len(self.xyxy) else np.zeros(0, bool)
        reach = boxes.containment(self.ignore, rect) > 0 if len(self.ignore) else np.zeros(0, bool)
        inside = self[keep]
        return self.with_regions(boxes.clip_xyxy(inside.xyxy - shift, *size), inside.ids, inside.data,
                                 inside.class_id, boxes.clip_xyxy(self.ignore[reach] - shift, *size))


class Labelled(NamedTuple):
    """An image and its truth: a synthetic frame, a training frame, an augmented view."""

    image: np.ndarray
    truth: FrameTruth

"""Raw detector outputs -> candidate boxes, one function per model family.

Every decoder takes the model's output arrays for one image (batch axis removed) and the
network input size, and returns (xyxy, scores (N, C) per class) in network-input pixels.
Thresholds, class selection and NMS happen once, in `onnx.OnnxDetector`, for all families. A new
layout is a decode function (in its own module if you like) plus an entry in `FAMILIES`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from scopecli.core.boxes import cxcywh_to_xyxy

STRIDES = (8, 16, 32)


def grid_points(height: int, width: int, strides: tuple[int, ...] = STRIDES) -> tuple[np.ndarray, np.ndarray]:
    """Grid cell (x, y) and stride of every prediction of a multi-scale head, row by row."""
    cells, scale = [], []
    for s in strides:
        gh, gw = -(-height // s), -(-width // s)
        ys, xs = np.mgrid[0:gh, 0:gw]
        cells.append(np.stack([xs.ravel(), ys.ravel()], 1))
        scale.append(np.full(gh * gw, s))
    return np.concatenate(cells).astype(np.float32), np.concatenate(scale).astype(np.float32)[:, None]


def decode_yolox(outputs: list[np.ndarray], size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """[N, 5+C], raw head: x, y offsets and log w, h per grid point; objectness and classes sigmoid."""
    p = outputs[0]
    cells, stride = grid_points(size[1], size[0])
    cxcy = (p[:, :2] + cells) * stride
    wh = np.exp(np.clip(p[:, 2:4], -20, 20)) * stride
    return cxcywh_to_xyxy(np.concatenate([cxcy, wh], 1)), p[:, 4:5] * p[:, 5:]


def decode_yolov5(outputs: list[np.ndarray], size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """[N, 5+C], decoded in the graph: cx, cy, w, h in pixels, objectness, class probabilities."""
    p = outputs[0]
    return cxcywh_to_xyxy(p[:, :4]), p[:, 4:5] * p[:, 5:]


def decode_ultralytics(outputs: list[np.ndarray], size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """[4+C, N] (YOLOv8 / YOLO11): cx, cy, w, h in pixels, then per-class scores; no objectness."""
    p = outputs[0].T
    return cxcywh_to_xyxy(p[:, :4]), p[:, 4:]


def decode_fastestdet(outputs: list[np.ndarray], size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """[5+C, H, W], one scale: objectness, tanh centre offsets, sigmoid w, h (image fractions)."""
    p = outputs[0]
    c, gh, gw = p.shape
    p = p.reshape(c, -1).T
    ys, xs = np.mgrid[0:gh, 0:gw]
    cx = (xs.ravel() + np.tanh(p[:, 1])) / gw * size[0]
    cy = (ys.ravel() + np.tanh(p[:, 2])) / gh * size[1]
    w = 1 / (1 + np.exp(-p[:, 3])) * size[0]
    h = 1 / (1 + np.exp(-p[:, 4])) * size[1]
    scores = np.power(p[:, :1], 0.6) * np.power(np.clip(p[:, 5:], 0, None), 0.4)
    return cxcywh_to_xyxy(np.stack([cx, cy, w, h], 1)), scores


def decode_end2end(outputs: list[np.ndarray], size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Final boxes from a model with NMS inside: [N, 6] (x1, y1, x2, y2, score, class), or
    separate boxes [N, 4], scores [N] and labels [N] (an optional detection count first)."""
    if len(outputs) == 1:
        p = outputs[0]
        boxes, score, label = p[:, :4], p[:, 4], p[:, 5]
    else:
        count = next((o for o in outputs if o.size == 1), None)
        boxes = next(o for o in outputs if o.ndim == 2 and o.shape[1] == 4)
        flat = [o for o in outputs if o.ndim == 1 and o.size == len(boxes) and o is not count]
        integer = [o for o in flat if np.issubdtype(o.dtype, np.integer)]
        label = integer[0] if integer else flat[1]
        score = next(o for o in flat if o is not label)
        if count is not None:
            n = int(count.ravel()[0])
            boxes, score, label = boxes[:n], score[:n], label[:n]
    label = label.astype(np.int64)
    n_classes = int(label.max()) + 1 if len(label) else 1
    scores = np.zeros((len(boxes), n_classes), dtype=np.float32)
    scores[np.arange(len(boxes)), label] = score
    return boxes.astype(np.float32), scores


Decoder = Callable[[list[np.ndarray], tuple[int, int]], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class Family:
    """How a model family wants its input, and how to read its output."""

    decode: Decoder
    rgb: bool  # channel order the model was trained on
    scale: float  # multiply 0..255 pixels by this
    letterbox: str  # "top-left", "centre" (pad 114, keep aspect) or "stretch" (plain resize)


FAMILIES: dict[str, Family] = {
    "yolox": Family(decode_yolox, rgb=False, scale=1.0, letterbox="top-left"),
    "yolov5": Family(decode_yolov5, rgb=True, scale=1 / 255, letterbox="centre"),
    "ultralytics": Family(decode_ultralytics, rgb=True, scale=1 / 255, letterbox="centre"),
    "fastestdet": Family(decode_fastestdet, rgb=False, scale=1 / 255, letterbox="stretch"),
    "end2end": Family(decode_end2end, rgb=True, scale=1 / 255, letterbox="centre"),
}


def _probabilities(values: np.ndarray) -> bool:
    """Scores that went through a sigmoid or softmax, as every family's do."""
    return bool(values.size == 0 or (np.isfinite(values).all() and values.min() >= 0 and values.max() <= 1))


def sniff(outputs: list[np.ndarray], size: tuple[int, int], n_names: int | None) -> str | None:
    """Name the family whose layout these outputs (batch axis removed) have, or None.

    Multi-scale heads are told apart by their prediction count for this input size:
    one per grid point (YOLOX), three anchors per grid point (YOLOv5), or the same count on
    the last axis (ultralytics, channels first). A single-scale map (FastestDet) must cover
    the input at one stride. Whatever the shape says, the scores must be probabilities (the
    outputs of a zero image, which every model is given once): a model that is no detector
    (a classifier's feature map, a policy) is refused rather than read as boxes.
    """
    points = len(grid_points(size[1], size[0])[0])
    shapes = [o.shape for o in outputs]
    if len(outputs) > 1 and any(len(s) == 2 and s[1] == 4 for s in shapes):
        return "end2end"
    first, p = shapes[0], outputs[0]
    if len(first) == 3 and first[0] >= 6:
        c, gh, gw = first
        strides = [s for s in (8, 16, 32) if -(-size[1] // s) == gh and -(-size[0] // s) == gw]
        ok = strides and _probabilities(p[0]) and _probabilities(p[5:])
        return "fastestdet" if ok else None
    if len(first) != 2:
        return None
    rows, cols = first
    if rows in (points, 3 * points) and cols >= 6:
        return ("yolox" if rows == points else "yolov5") if _probabilities(p[:, 4:]) else None
    if (cols == points and rows >= 5) or (n_names is not None and rows == 4 + n_names):
        return "ultralytics" if _probabilities(p[4:]) else None
    if cols == 6:
        labels = p[:, 5]
        return "end2end" if _probabilities(p[:, 4]) and np.all(labels == np.round(labels)) and np.all(labels >= 0) else None
    return None

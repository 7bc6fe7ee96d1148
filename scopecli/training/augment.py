"""Training views for the vehicle detector: one affine warp per sample, boxes warped with it.

Aerial imagery has no "up": a view is a random crop at a random scale, turned by a multiple
of 90 degrees and maybe mirrored, so boxes stay axis-aligned and exact. The scale range
spans what the pipeline feeds the detector: a 1080p frame letterboxed whole into 640 px
(about 1/3) up to a tile at native resolution, and beyond (low flights, 4K). Parts of a view
off the image are grey 114, as in the letterbox. Colour jitter covers light, haze and camera
differences; grey and night-like views cover monochrome, thermal and dusk footage.
"""

from __future__ import annotations

import cv2
import numpy as np

from scopecli.core import boxes
from scopecli.core.truth import FrameTruth, Labelled


def view_matrix(centre: tuple[float, float], scale: float, quarter_turns: int, mirror: bool, size: int) -> np.ndarray:
    """2x3 affine: image pixels -> view pixels, `centre` landing at the middle of the view."""
    c, s = [(1, 0), (0, 1), (-1, 0), (0, -1)][quarter_turns % 4]
    rot = np.array([[c, -s], [s, c]], np.float64) * scale
    if mirror:
        rot[0] *= -1
    shift = np.array([size / 2, size / 2]) - rot @ np.asarray(centre, np.float64)
    return np.hstack([rot, shift[:, None]])


def warp_boxes(xyxy: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Axis-aligned boxes through an affine that turns by multiples of 90 degrees."""
    if not len(xyxy):
        return xyxy.reshape(0, 4).astype(np.float32)
    corners = np.stack([xyxy[:, [0, 1]], xyxy[:, [2, 3]]], 1)  # (N, 2, 2)
    moved = corners @ m[:, :2].T + m[:, 2]
    return np.concatenate([moved.min(1), moved.max(1)], 1).astype(np.float32)


GREY, NIGHT = 0.2, 0.15  # shares of views turned grey, and darkened like dusk or night footage


def darken(image: np.ndarray, gamma: float, gain: float) -> np.ndarray:
    """Night-like: shadows crushed by a gamma, everything dimmed by a gain."""
    return np.clip(255 * (image / 255.0) ** gamma * gain, 0, 255).astype(np.uint8)


def jitter_colour(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Brightness, contrast, saturation and hue shifts; now and then grey, dark, blurred or noisy."""
    out = image.astype(np.float32)
    out = (out - 128) * rng.uniform(0.7, 1.3) + 128 + rng.uniform(-30, 30)
    hsv = cv2.cvtColor(np.clip(out, 0, 255).astype(np.uint8), cv2.COLOR_BGR2HSV).astype(np.int16)
    hsv[..., 0] = (hsv[..., 0] + rng.integers(-8, 9)) % 180
    hsv[..., 1] = np.clip(hsv[..., 1] * rng.uniform(0.6, 1.4), 0, 255)
    out = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2BGR)
    if rng.random() < GREY:
        out = cv2.cvtColor(cv2.cvtColor(out, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)
    if rng.random() < NIGHT:
        out = darken(out, rng.uniform(1.5, 2.6), rng.uniform(0.35, 0.8))
    if rng.random() < 0.2:
        out = cv2.GaussianBlur(out, (0, 0), rng.uniform(0.5, 1.5))
    if rng.random() < 0.2:
        out = np.clip(out + rng.normal(0, rng.uniform(2, 8), out.shape), 0, 255).astype(np.uint8)
    return out


def random_view(labelled: Labelled, size: int, rng: np.random.Generator, scales: tuple[float, float] = (0.3, 1.6),
                focus: float = 0.7, min_visible: float = 0.5) -> Labelled:
    """One augmented `size` x `size` view of a labelled image (its class ids in `class_id`).

    With probability `focus` the view is centred near a random box (vehicles are sparse in
    large frames); otherwise anywhere. A box cut by the view's edge is kept, clipped, when at
    least `min_visible` of it is inside, and otherwise becomes an ignore region: the model is
    neither asked to find it nor punished for finding it.
    """
    image, truth = labelled
    xyxy, h, w = truth.xyxy, *image.shape[:2]
    scale = float(np.exp(rng.uniform(np.log(scales[0]), np.log(scales[1]))))
    reach = size / scale / 2
    if len(xyxy) and rng.random() < focus:
        b = xyxy[rng.integers(len(xyxy))]
        centre = ((b[0] + b[2]) / 2 + rng.uniform(-reach, reach) * 0.8, (b[1] + b[3]) / 2 + rng.uniform(-reach, reach) * 0.8)
    else:
        centre = (rng.uniform(0, w), rng.uniform(0, h))
    m = view_matrix(centre, scale, int(rng.integers(4)), bool(rng.random() < 0.5), size)
    flags = cv2.INTER_AREA if scale < 0.7 else cv2.INTER_LINEAR
    warped = cv2.warpAffine(image, m, (size, size), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=(114, 114, 114))
    moved = warp_boxes(xyxy, m)
    clipped = boxes.clip_xyxy(moved, size, size)
    visible = boxes.area(clipped) / np.maximum(boxes.area(moved), 1e-6)
    keep = (visible >= min_visible) & (np.minimum(clipped[:, 2] - clipped[:, 0], clipped[:, 3] - clipped[:, 1]) >= 2)
    partial = ~keep & (visible > 0)
    regions = np.concatenate([clipped[partial], boxes.clip_xyxy(warp_boxes(truth.ignore, m), size, size)]).astype(np.float32)
    kept = truth[keep]
    return Labelled(jitter_colour(warped, rng), FrameTruth.with_regions(clipped[keep], kept.ids, kept.data, kept.class_id, regions))

"""Training views for the vehicle detector: one warp per sample, boxes warped with it.

Aerial imagery has no "up": a view is a random crop at a random scale, turned by a multiple
of 90 degrees (boxes stay axis-aligned and exact) or by any angle, maybe mirrored, and now
and then tilted by a perspective warp into the view of a camera pitched 30-60 degrees off
straight down (what oblique drone footage shows). The scale range spans what the pipeline
feeds the detector: a 1080p frame letterboxed whole into 640 px (about 1/3) up to a tile at
native resolution, and beyond (low flights, 4K). Parts of a view off the image are grey 114,
as in the letterbox. Colour jitter covers light, haze and camera differences; grey,
night-like, street-lit and compressed views cover monochrome, thermal, dusk and streamed
footage.
"""

from __future__ import annotations

import cv2
import numpy as np

from scopecli.core import boxes
from scopecli.core.truth import FrameTruth, Labelled

TILT = (30.0, 60.0)  # degrees off straight down of an oblique view


def view_matrix(centre: tuple[float, float], scale: float, angle: float, mirror: bool, size: int | tuple[int, int],
                tilt: float = 0.0) -> np.ndarray:
    """3x3 homography: image pixels -> view pixels (a square side, or width and height),
    `centre` landing at the middle of the view, turned by `angle` degrees (counter-clockwise
    on screen) and, with `tilt`, seen by a camera pitched that many degrees towards the view's
    top (focal length: the view's longer side), the ground at the centre kept at `scale`."""
    w, h = (size, size) if isinstance(size, int) else size
    mid = np.array([w / 2, h / 2])
    a = np.deg2rad(angle)
    rot = np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]]) * scale
    if mirror:
        rot[0] *= -1
    m = np.eye(3)
    m[:2, :2] = rot
    m[:2, 2] = mid - rot @ np.asarray(centre, np.float64)
    if tilt:
        f, t = float(max(w, h)), np.deg2rad(tilt)
        k = np.array([[f, 0, mid[0]], [0, f, mid[1]], [0, 0, 1]])
        pitch = k @ np.array([[1, 0, 0], [0, np.cos(t), np.sin(t)], [0, -np.sin(t), np.cos(t)]]) @ np.linalg.inv(k)
        # shift first, so that `centre` lies on the pitched camera's axis: there the ground is
        # foreshortened along the view's height by cos(tilt), as an oblique camera sees it
        shift = np.eye(3)
        shift[:2, 2] = _through(mid, np.linalg.inv(pitch)) - mid
        m = pitch @ shift @ m
        # back to `centre` at the middle, the ground there at `scale` across
        c = _through(np.asarray(centre, np.float64), m)
        d = _through(np.array([centre[0] + 1.0, centre[1]]), m)
        grow = scale / np.hypot(*(d - c))
        m = np.array([[grow, 0, mid[0] - grow * c[0]], [0, grow, mid[1] - grow * c[1]], [0, 0, 1]]) @ m
    return m


def _through(points: np.ndarray, m: np.ndarray) -> np.ndarray:
    moved = points @ m[:, :2].T + m[:, 2]
    return moved[..., :2] / np.maximum(moved[..., 2:], 1e-6)


_ANGLES = np.linspace(0, 2 * np.pi, 16, endpoint=False)
ELLIPSE = np.stack([np.cos(_ANGLES), np.sin(_ANGLES)], 1)


def warp_boxes(xyxy: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Axis-aligned boxes through a homography. Where it turns a box by a quarter turn (or
    only tilts it), the box around its moved corners is exact. Turned by another angle, the
    vehicle's outline is unknown: the box around the turned corners is too large for a
    vehicle that was already at an angle, the one around the turned inscribed ellipse too
    small for one that was axis-aligned. The box given moves from the first towards the
    second as the turn nears 45 degrees (by |sin 2 theta| / 2: their mean at 45)."""
    if not len(xyxy):
        return xyxy.reshape(0, 4).astype(np.float32)
    x0, y0, x1, y1 = (xyxy[:, i:i + 1] for i in range(4))
    corners = np.stack([np.hstack([x0, x0, x1, x1]), np.hstack([y0, y1, y0, y1])], -1)  # (N, 4, 2)
    centre, half = (xyxy[:, None, :2] + xyxy[:, None, 2:]) / 2, (xyxy[:, None, 2:] - xyxy[:, None, :2]) / 2
    boxes_of = []
    for pts in (corners, centre + ELLIPSE[None] * half):
        moved = _through(pts, m)
        boxes_of.append(np.concatenate([moved.min(1), moved.max(1)], 1))
    along = _through(centre[:, 0] + [1.0, 0.0], m) - _through(centre[:, 0], m)  # where the box's x axis goes
    turn = np.abs(np.sin(2 * np.arctan2(along[:, 1], along[:, 0])))[:, None]
    return (boxes_of[0] + turn / 2 * (boxes_of[1] - boxes_of[0])).astype(np.float32)


GREY, NIGHT, STREET_LIGHT, JPEG = 0.2, 0.15, 0.5, 0.25  # shares of views: grey; dark; of the dark, lit orange; compressed
STREET_LIGHT_TINT = np.array([0.55, 0.9, 1.3], np.float32)  # BGR gains of sodium and warm LED lamps: blue down, red up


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
        if rng.random() < STREET_LIGHT:
            tint = STREET_LIGHT_TINT * rng.uniform(0.8, 1.2, 3).astype(np.float32)
            out = np.clip(out * tint, 0, 255).astype(np.uint8)
    if rng.random() < 0.2:
        out = cv2.GaussianBlur(out, (0, 0), rng.uniform(0.5, 1.5))
    if rng.random() < 0.2:
        out = np.clip(out + rng.normal(0, rng.uniform(2, 8), out.shape), 0, 255).astype(np.uint8)
    if rng.random() < JPEG:
        _, data = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(15, 60))])
        out = cv2.imdecode(data, cv2.IMREAD_COLOR)
    return out


def random_view(labelled: Labelled, size: int, rng: np.random.Generator, scales: tuple[float, float] = (0.3, 1.6),
                focus: float = 0.7, min_visible: float = 0.5, rotate: float = 0.0, oblique: float = 0.0) -> Labelled:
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
    angle = rng.uniform(0, 360) if rng.random() < rotate else 90.0 * rng.integers(4)
    tilt = rng.uniform(*TILT) if rng.random() < oblique else 0.0
    m = view_matrix(centre, scale, angle, bool(rng.random() < 0.5), size, tilt)
    warped = cv2.warpPerspective(image, m, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                 borderValue=(114, 114, 114))
    moved = warp_boxes(xyxy, m)
    clipped = boxes.clip_xyxy(moved, size, size)
    visible = boxes.area(clipped) / np.maximum(boxes.area(moved), 1e-6)
    keep = (visible >= min_visible) & (np.minimum(clipped[:, 2] - clipped[:, 0], clipped[:, 3] - clipped[:, 1]) >= 2)
    partial = ~keep & (visible > 0)
    regions = np.concatenate([clipped[partial], boxes.clip_xyxy(warp_boxes(truth.ignore, m), size, size)]).astype(np.float32)
    kept = truth[keep]
    truth = FrameTruth.with_regions(clipped[keep], kept.ids, kept.data, kept.class_id, regions)
    return Labelled(jitter_colour(warped, rng), truth)

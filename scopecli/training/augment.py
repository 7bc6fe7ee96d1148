"""Training views for the vehicle detector: one warp per sample, boxes warped with it.

Aerial imagery has no "up": a view is a random crop at a random scale, turned by a multiple
of 90 degrees (boxes stay axis-aligned and exact) or by any angle, maybe mirrored, and now
and then tilted by a perspective warp into the view of a camera pitched 30-60 degrees off
straight down (what oblique drone footage shows). The scale range spans what the pipeline
feeds the detector: a 1080p frame letterboxed whole into 640 px (about 1/3) up to a tile at
native resolution, and beyond (low flights, 4K). Parts of a view off the image are grey 114,
as in the letterbox. Colour jitter covers light, haze and camera differences; grey,
night-like, street-lit and compressed views cover monochrome, thermal, dusk and streamed
footage. Real data is scarce, so views may also get real vehicles of their own sequence cut out
of other frames and pasted in at any size and heading, with a shadow (`paste_vehicles`).
"""

from __future__ import annotations

from dataclasses import dataclass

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


PASTE_LEAST = 10  # px: the shorter side of a labelled vehicle worth cutting out (smaller ones are blur)
PASTE_MARGIN = 0.3  # of a vehicle's longer side: its own ground cut out around it (the part nearest it blended in)
PASTE_SIZES = (8.0, 200.0)  # px: the longer side of a pasted vehicle in the view, log-uniform
PASTE_UPSCALE = 1.5  # most a cut-out vehicle is enlarged: beyond, it is a blur no camera shows
PASTE_MOST = 8  # vehicles pasted into one view, at most
SHADOW = (0.45, 0.8)  # share of the light left in a pasted vehicle's shadow
SHADOW_REACH = (0.05, 0.3)  # how far a shadow falls, of the vehicle's longer side (the sun's height)


@dataclass(frozen=True)
class Cutout:
    """A real vehicle to paste elsewhere: its patch with a margin of its own ground, its box in
    the patch, and its truth (one box: its class id and the dataset's fields)."""

    patch: np.ndarray
    box: np.ndarray
    truth: FrameTruth


def cut_vehicles(frames: list[Labelled], most: int, rng: np.random.Generator) -> list[Cutout]:
    """Up to `most` vehicles of these frames, cut out with their margin: those at least
    `PASTE_LEAST` px across, whose margin holds no other vehicle or ignore region (a neighbour
    cut in half would be pasted as an unlabelled half vehicle) and stays inside the frame."""
    found = []
    for f, (image, truth) in enumerate(frames):
        h, w = image.shape[:2]
        others = np.concatenate([truth.xyxy, truth.ignore]).reshape(-1, 4)
        for i, b in enumerate(truth.xyxy):
            side, long = min(b[2] - b[0], b[3] - b[1]), max(b[2] - b[0], b[3] - b[1])
            m = PASTE_MARGIN * long
            x0, y0, x1, y1 = int(b[0] - m), int(b[1] - m), int(np.ceil(b[2] + m)), int(np.ceil(b[3] + m))
            if side < PASTE_LEAST or x0 < 0 or y0 < 0 or x1 > w or y1 > h:
                continue
            inter = boxes.intersection(np.array([[x0, y0, x1, y1]], np.float32), np.delete(others, i, 0))
            if inter.size and inter.max() > 0:
                continue
            found.append((f, i, (x0, y0, x1, y1)))
    picks = rng.permutation(len(found))[:most]
    out = []
    for f, i, (x0, y0, x1, y1) in (found[k] for k in picks):
        image, truth = frames[f]
        out.append(Cutout(image[y0:y1, x0:x1].copy(), truth.xyxy[i] - np.float32([x0, y0, x0, y0]), truth[i]))
    return out


def _masks(cutout: Cutout) -> tuple[np.ndarray, np.ndarray]:
    """Opacity of a cut-out (1 over the vehicle's box, fading to 0 across its margin) and the
    shape of its shadow (its box, soft-edged)."""
    h, w = cutout.patch.shape[:2]
    x0, y0, x1, y1 = cutout.box
    long = max(x1 - x0, y1 - y0)
    masks = []
    for grow, soft in ((PASTE_MARGIN * long / 6, PASTE_MARGIN * long / 8), (0.0, 0.08 * long)):
        mask = np.zeros((h, w), np.float32)
        mask[max(0, int(y0 - grow)):int(np.ceil(y1 + grow)), max(0, int(x0 - grow)):int(np.ceil(x1 + grow))] = 1.0
        masks.append(cv2.GaussianBlur(mask, (0, 0), max(soft, 0.5)))
    return masks[0], masks[1]


def _warp_into(image: np.ndarray, layer: np.ndarray, m: np.ndarray) -> tuple[np.ndarray, tuple[slice, slice]]:
    """`layer` through the homography `m`, only over the part of `image` it reaches: the warped
    pixels and where they go."""
    h, w = layer.shape[:2]
    corners = _through(np.array([[0, 0], [w, 0], [0, h], [w, h]], np.float64), m)
    x0, y0 = np.maximum(np.floor(corners.min(0)).astype(int), 0)
    x1, y1 = np.minimum(np.ceil(corners.max(0)).astype(int), [image.shape[1], image.shape[0]])
    shift = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]], np.float64)
    size = (max(int(x1 - x0), 1), max(int(y1 - y0), 1))
    return cv2.warpPerspective(layer, shift @ m, size, flags=cv2.INTER_LINEAR), (slice(y0, y0 + size[1]), slice(x0, x0 + size[0]))


def paste_vehicles(view: Labelled, cutouts: list[Cutout], count: int, rng: np.random.Generator) -> Labelled:
    """`count` cut-out vehicles pasted into a view (fewer where no free ground is found): each
    at a size drawn from `PASTE_SIZES` (at most `PASTE_UPSCALE` its own), at any heading,
    maybe mirrored, on ground that holds no vehicle, ignore region or letterbox grey, with a
    shadow cast by one sun for the whole view. Its box is warped like every other box."""
    image, truth = view.image.copy(), view.truth
    h, w = image.shape[:2]
    taken = np.concatenate([truth.xyxy, truth.ignore]).reshape(-1, 4)
    sun, reach, light = rng.uniform(0, 2 * np.pi), rng.uniform(*SHADOW_REACH), rng.uniform(*SHADOW)
    added, rows = [], []
    for _ in range(count):
        c = cutouts[rng.integers(len(cutouts))]
        long = float(max(c.box[2] - c.box[0], c.box[3] - c.box[1]))
        length = min(float(np.exp(rng.uniform(*np.log(PASTE_SIZES)))), PASTE_UPSCALE * long, 0.5 * min(w, h))
        at = rng.uniform(length / 2, [w - length / 2, h - length / 2])
        centre = ((c.box[0] + c.box[2]) / 2, (c.box[1] + c.box[3]) / 2)
        m = view_matrix(centre, length / long, rng.uniform(0, 360), bool(rng.random() < 0.5), (w, h))
        m = np.array([[1, 0, at[0] - w / 2], [0, 1, at[1] - h / 2], [0, 0, 1]]) @ m
        box = warp_boxes(c.box[None], m)
        x0, y0, x1, y1 = np.clip(box[0], 0, [w, h, w, h]).astype(int)
        if taken.size and boxes.intersection(box, taken).max() > 0:
            continue
        if (image[y0:y1, x0:x1] == 114).all(-1).mean() > 0.2:  # mostly letterbox: off the image
            continue
        alpha, shadow = _masks(c)
        shade = np.array([[1, 0, np.cos(sun) * reach * length], [0, 1, np.sin(sun) * reach * length], [0, 0, 1]]) @ m
        dark, at_dark = _warp_into(image, shadow, shade)
        image[at_dark] = (image[at_dark] * (1 - (1 - light) * dark[..., None])).astype(np.uint8)
        layer, at_patch = _warp_into(image, np.dstack([c.patch.astype(np.float32), alpha]), m)  # pixels and opacity
        opacity = layer[..., 3:]
        image[at_patch] = (layer[..., :3] * opacity + image[at_patch] * (1 - opacity)).astype(np.uint8)
        taken = np.concatenate([taken, box])
        added.append(box)
        rows.append(c.truth)
    if not added:
        return Labelled(image, truth)
    fields = {k: np.concatenate([truth.data[k], *(r.data[k] for r in rows)]) for k in truth.data}
    xyxy = np.concatenate([truth.xyxy, *added]).astype(np.float32)
    ids = np.concatenate([truth.ids, np.full(len(added), -1)])
    class_id = np.concatenate([truth.class_id, [r.class_id[0] for r in rows]])
    return Labelled(image, FrameTruth.with_regions(xyxy, ids, fields, class_id, truth.ignore))


def random_view(labelled: Labelled, size: int, rng: np.random.Generator, scales: tuple[float, float] = (0.3, 1.6),
                focus: float = 0.7, min_visible: float = 0.5, rotate: float = 0.0, oblique: float = 0.0,
                cutouts: list[Cutout] | None = None, paste: float = 0.0) -> Labelled:
    """One augmented `size` x `size` view of a labelled image (its class ids in `class_id`).

    With probability `focus` the view is centred near a random box (vehicles are sparse in
    large frames); otherwise anywhere. A box cut by the view's edge is kept, clipped, when at
    least `min_visible` of it is inside, and otherwise becomes an ignore region: the model is
    neither asked to find it nor punished for finding it. With probability `paste`, a view seen
    from straight above gets up to `PASTE_MOST` of `cutouts` (`paste_vehicles`): pasted into a
    tilted one they would be seen from above on ground seen from the side.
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
    view = Labelled(warped, FrameTruth.with_regions(clipped[keep], kept.ids, kept.data, kept.class_id, regions))
    if cutouts and not tilt and rng.random() < paste:
        view = paste_vehicles(view, cutouts, int(rng.integers(1, PASTE_MOST + 1)), rng)
    return Labelled(jitter_colour(view.image, rng), view.truth)

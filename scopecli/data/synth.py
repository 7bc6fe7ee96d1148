"""Synthetic aerial sequences with exact ground truth.

A camera (pan, drift, altitude change as zoom, slight roll) looks down on a world image and
renders each frame with one affine warp; each object's true box is the bounding box of its
world box's corners under the same transform, so boxes follow the pixels exactly.
Two worlds:

- `ProceduralScene`: textured ground, roads, vehicles of several sizes and colours driving
  along them at their own speeds, some parked, trees that partly hide some of them.
- `FlyOver`: a real labelled aerial photo; its objects stand still and enter and leave the
  view as the camera flies over.

Seeded: the same arguments give the same frames. `write_visdrone` saves a sequence in the
VisDrone-VID layout (plus an mp4), so every other command reads it.
"""

from __future__ import annotations

import math
import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from scopecli.core import boxes
from scopecli.core.files import publish, temporary_name
from scopecli.core.truth import FrameTruth, Labelled
from scopecli.sources.frames import read_image
from scopecli.writers.encoder import Encoding, Mp4Encoder
from scopecli.writers.visdrone import VISDRONE_CATEGORIES, VISDRONE_OTHERS


def ground_texture(width: int, height: int, rng: np.random.Generator) -> np.ndarray:
    """Multi-scale noise with a soft colour cast: enough texture for optical flow everywhere."""
    out = np.zeros((height, width, 3), dtype=np.float32)
    for cell, weight in ((64, 0.55), (16, 0.35), (4, 0.1)):
        small = rng.random((height // cell + 2, width // cell + 2, 3)).astype(np.float32)
        out += weight * cv2.resize(small, (width + 2 * cell, height + 2 * cell), interpolation=cv2.INTER_CUBIC)[
            cell : cell + height, cell : cell + width
        ]
    tint = np.array([0.55, 0.6, 0.5], dtype=np.float32)
    return np.clip((out * 0.6 + 0.2) * tint * 255 * 1.4, 0, 255).astype(np.uint8)


def vehicle_sprite(length: int, breadth: int, rng: np.random.Generator) -> np.ndarray:
    """A vehicle seen from above, long axis horizontal: body, windscreen, rear window, roof."""
    colour = rng.integers(30, 240, 3)
    body = np.empty((breadth, length, 3), dtype=np.uint8)
    body[:] = colour
    body = np.clip(body.astype(np.int16) + rng.integers(-12, 12, (breadth, length, 1)), 0, 255).astype(np.uint8)
    a, b, c, d = (int(length * f) for f in (0.22, 0.32, 0.72, 0.8))
    body[1:-1, a:b] = (35, 35, 40)
    body[1:-1, c:d] = (50, 50, 55)
    body[breadth // 3 : breadth - breadth // 3, b:c] = np.clip(colour.astype(np.int16) + 60, 0, 255)
    cv2.rectangle(body, (0, 0), (length - 1, breadth - 1), (20, 20, 20), 1)
    return body


@dataclass
class Camera:
    """World -> frame similarity transform at frame t: pan plus drift, zoom (altitude), roll."""

    width: int
    height: int
    start: tuple[float, float]  # world point at the frame centre at t = 0
    pan: tuple[float, float] = (2.0, 1.0)  # world px per frame
    zoom: float = 1.0  # frame px per world px at t = 0
    altitude_change: float = 0.0  # zoom varies by this fraction over `period` frames
    roll_degrees: float = 0.0  # amplitude of the slow rotation
    drift: float = 0.0  # amplitude (world px) of a slow sideways wander
    period: int = 240

    def matrix(self, t: int) -> np.ndarray:
        phase = 2 * math.pi * t / self.period
        s = self.zoom * (1 + self.altitude_change * math.sin(phase))
        theta = math.radians(self.roll_degrees * math.sin(phase * 0.7))
        cx = self.start[0] + self.pan[0] * t + self.drift * math.sin(phase * 1.3)
        cy = self.start[1] + self.pan[1] * t + self.drift * math.cos(phase * 0.9)
        c, s_ = math.cos(theta) * s, math.sin(theta) * s
        return np.array([[c, -s_, self.width / 2 - c * cx + s_ * cy],
                         [s_, c, self.height / 2 - s_ * cx - c * cy]], dtype=np.float64)

    def view(self, world: np.ndarray, t: int) -> tuple[np.ndarray, np.ndarray]:
        m = self.matrix(t)
        exact = np.allclose(m[:, :2], np.eye(2)) and np.allclose(m[:, 2], np.round(m[:, 2]))
        flags = cv2.INTER_NEAREST if exact else cv2.INTER_LINEAR
        # Outside the world is black: a mirrored border would show unlabelled copies of objects.
        return cv2.warpAffine(world, m, (self.width, self.height), flags=flags, borderMode=cv2.BORDER_CONSTANT), m


def project(world_xyxy: np.ndarray, m: np.ndarray, width: int, height: int, min_visible: float = 0.5):
    """Frame boxes of world boxes under `m`: the bounding box of the four transformed corners,
    clipped to the frame. Returns boxes, truncation flags and the mask of boxes kept (at least
    `min_visible` of the box inside the frame)."""
    x0, y0, x1, y1 = world_xyxy.T
    corners = np.stack([np.stack([x0, y0], 1), np.stack([x1, y0], 1), np.stack([x0, y1], 1), np.stack([x1, y1], 1)], 1)
    moved = corners @ m[:, :2].T + m[:, 2]
    full = np.concatenate([moved.min(1), moved.max(1)], 1)
    clipped = boxes.clip_xyxy(full, width, height)
    area = boxes.area
    visible = np.where(area(full) > 0, area(clipped) / np.maximum(area(full), 1e-9), 0)
    keep = visible >= min_visible
    return clipped[keep].astype(np.float32), (visible[keep] < 0.999).astype(np.int64), keep


class ProceduralScene:
    """Vehicles on roads over textured ground, under a moving camera.

    `speed` is the vehicles' top speed and `pan` the camera's velocity, in pixels per frame;
    a fraction `parked` stands still beside the roads; `trees` per megapixel of world hide
    parts of some vehicles. With roads off, vehicles wander in straight lines (dense traffic
    that crosses itself, for tracker stress tests).
    """

    def __init__(
        self,
        width: int = 1920,
        height: int = 1080,
        n_objects: int = 40,
        seed: int = 0,
        size_range: tuple[int, int] = (24, 48),
        speed: float = 3.0,
        pan: tuple[float, float] = (2.0, 1.0),
        parked: float = 0.3,
        margin: int = 400,
        roads: bool = False,
        trees: float = 0.0,
        altitude_change: float = 0.0,
        roll_degrees: float = 0.0,
        frames_hint: int = 300,
    ) -> None:
        rng = np.random.default_rng(seed)
        self.width, self.height = width, height
        extra = (abs(pan[0]) * frames_hint, abs(pan[1]) * frames_hint) if roads else (0, 0)
        grow = 1 / (1 - altitude_change) if altitude_change < 1 else 2
        ww = int(width * grow + extra[0]) + 2 * margin
        wh = int(height * grow + extra[1]) + 2 * margin
        self.world = ground_texture(ww, wh, rng)
        start = (margin + width * grow / 2 + (extra[0] if pan[0] < 0 else 0),
                 margin + height * grow / 2 + (extra[1] if pan[1] < 0 else 0))
        drift = 0.03 * min(width, height) if roads else 0.0  # a hand-flown drone wanders a little
        self.camera = Camera(width, height, start, pan, 1.0, altitude_change, roll_degrees, drift, max(frames_hint, 60))
        if not roads:  # the simple world: the camera pans at integer steps and stays inside
            self.camera.start = (margin + width / 2, margin + height / 2)
        self.sprites, self.pos, self.vel, self.category = [], [], [], []
        lo, hi = size_range
        # the world region the camera sweeps: roads and traffic go where the drone looks
        sx, sy = self.camera.start
        seen = (sx - width * grow / 2 + min(0, pan[0] * frames_hint), sy - height * grow / 2 + min(0, pan[1] * frames_hint),
                sx + width * grow / 2 + max(0, pan[0] * frames_hint), sy + height * grow / 2 + max(0, pan[1] * frames_hint))
        lanes = self._draw_roads(rng, lo, hi, seen) if roads else []
        for _ in range(n_objects):
            length = int(rng.integers(lo, hi))
            breadth = max(6, int(length * rng.uniform(0.4, 0.55)))
            big = length > lo + 0.8 * (hi - lo)
            self.category.append("truck" if big and rng.random() < 0.5 else "van" if big else "car")
            sprite = vehicle_sprite(length, breadth, rng)
            moving = rng.random() >= parked
            if lanes:
                x, y, horizontal, direction = lanes[rng.integers(len(lanes))]
                along = rng.uniform(seen[0], seen[2]) if horizontal else rng.uniform(seen[1], seen[3])
                offset = 0 if moving else (1.6 * hi) * (1 if rng.random() < 0.5 else -1)
                v = direction * rng.uniform(0.4, 1.0) * speed * moving
                pos = (along, y + offset - breadth / 2) if horizontal else (x + offset - breadth / 2, along)
                vel = (v, 0.0) if horizontal else (0.0, v)
                if not horizontal:
                    sprite = np.ascontiguousarray(sprite.transpose(1, 0, 2)[::-1] if direction < 0 else sprite.transpose(1, 0, 2))
            else:
                if rng.random() < 0.5:
                    sprite = np.ascontiguousarray(sprite.transpose(1, 0, 2))
                pos = tuple(rng.uniform([margin, margin], [margin + width - 60, margin + height - 60]))
                vel = tuple(rng.uniform(-speed, speed, 2) * moving)
            self.sprites.append(sprite)
            self.pos.append(pos)
            self.vel.append(vel)
        self.pos, self.vel = np.array(self.pos, np.float64).reshape(-1, 2), np.array(self.vel, np.float64).reshape(-1, 2)
        self.tree_mask = self._plant_trees(rng, trees)
        self.index = 0

    def _draw_roads(self, rng: np.random.Generator, lo: int, hi: int,
                    seen: tuple[float, float, float, float]) -> list[tuple[float, float, bool, int]]:
        """Asphalt bands with lane marks; returns lanes (x, y, horizontal, direction)."""
        wh, ww = self.world.shape[:2]
        lane = 1.3 * hi
        lanes = []
        for horizontal, extent in ((True, ww), (False, wh)):
            a, b = (seen[1], seen[3]) if horizontal else (seen[0], seen[2])
            for centre in a + rng.uniform(0.15, 0.85, max(1, int((b - a) / 700))) * (b - a):
                half = int(lane)
                asphalt = (np.full(3, 85) + rng.integers(-8, 8, 3)).astype(np.uint8)
                lo_, hi_ = int(centre - half), int(centre + half)
                noise = rng.integers(-6, 6, (hi_ - lo_, extent, 1), dtype=np.int16)
                band = np.clip(asphalt.astype(np.int16) + noise, 0, 255).astype(np.uint8)
                band[half - 1 : half + 1, ::40] = 230  # dashed centre line
                for dash in range(0, extent, 40):
                    band[half - 1 : half + 1, dash : dash + 20] = 230
                if horizontal:
                    self.world[lo_:hi_] = band
                else:
                    self.world[:, lo_:hi_] = band.transpose(1, 0, 2)
                c = float(centre)
                lanes += [(0.0, c - lane / 2, True, 1), (0.0, c + lane / 2, True, -1)] if horizontal else \
                         [(c - lane / 2, 0.0, False, 1), (c + lane / 2, 0.0, False, -1)]
        return lanes

    def _plant_trees(self, rng: np.random.Generator, per_megapixel: float) -> np.ndarray | None:
        wh, ww = self.world.shape[:2]
        count = int(per_megapixel * ww * wh / 1e6)
        if not count:
            return None
        mask = np.zeros((wh, ww), np.uint8)
        for _ in range(count):
            centre = (int(rng.uniform(0, ww)), int(rng.uniform(0, wh)))
            cv2.circle(mask, centre, int(rng.uniform(20, 55)), 255, -1)
        canopy = cv2.GaussianBlur(rng.integers(0, 60, (wh, ww), dtype=np.uint8), (0, 0), 2)[..., None]
        self.trees = np.clip(np.array([40, 90, 45], np.int16) + canopy, 0, 255).astype(np.uint8)
        np.copyto(self.world, self.trees, where=mask[..., None] > 0)
        return mask > 0

    @property
    def world_boxes(self) -> np.ndarray:
        sizes = np.array([(s.shape[1], s.shape[0]) for s in self.sprites], np.float64).reshape(-1, 2)
        return np.concatenate([self.pos, self.pos + sizes], 1)

    def frames(self, count: int) -> Iterator[Labelled]:
        for _ in range(count):
            yield self.step()

    def step(self) -> Labelled:
        wh, ww = self.world.shape[:2]
        self.pos[:, 0] %= ww  # traffic leaving the world re-enters on the other side
        self.pos[:, 1] %= wh
        saved = []
        boxes = self.world_boxes
        for k, sprite in enumerate(self.sprites):
            x, y = np.round(self.pos[k]).astype(int)
            sh, sw = sprite.shape[:2]
            x0, y0, x1, y1 = max(x, 0), max(y, 0), min(x + sw, ww), min(y + sh, wh)
            if x1 <= x0 or y1 <= y0:
                continue
            saved.append((y0, y1, x0, x1, self.world[y0:y1, x0:x1].copy()))
            patch = sprite[y0 - y : y1 - y, x0 - x : x1 - x]
            if self.tree_mask is not None:
                hidden = self.tree_mask[y0:y1, x0:x1, None]
                patch = np.where(hidden, self.world[y0:y1, x0:x1], patch)
            self.world[y0:y1, x0:x1] = patch
        image, m = self.camera.view(self.world, self.index)
        for y0, y1, x0, x1, patch in reversed(saved):
            self.world[y0:y1, x0:x1] = patch
        xyxy, truncation, keep = project(boxes, m, self.width, self.height)
        occlusion = np.zeros(len(boxes), np.int64)
        if self.tree_mask is not None:
            for k, (x0, y0, x1, y1) in enumerate(np.round(boxes).astype(int)):
                under = self.tree_mask[max(y0, 0):max(y1, 0), max(x0, 0):max(x1, 0)]
                share = under.mean() if under.size else 0.0
                occlusion[k] = 0 if share == 0 else 1 if share <= 0.5 else 2
        self.pos += self.vel
        self.index += 1
        ids = np.flatnonzero(keep).astype(np.int64) + 1
        return Labelled(image, FrameTruth(xyxy, ids, np.array(self.category, dtype=object)[keep], occlusion=occlusion[keep],
                                          truncation=truncation))


class FlyOver:
    """A camera flying over a real photo; `world_xyxy` its labelled boxes, in photo pixels."""

    def __init__(self, background: np.ndarray, world_xyxy: np.ndarray, category: list[str], width: int = 1920,
                 height: int = 1080, seed: int = 0, frames_hint: int = 300, altitude_change: float = 0.15,
                 roll_degrees: float = 2.0) -> None:
        rng = np.random.default_rng(seed)
        self.world, self.boxes = background, world_xyxy.astype(np.float64)
        self.category = np.array(category, dtype=object)
        self.width, self.height = width, height
        wh, ww = background.shape[:2]
        zoom = min(1.0, 0.6 * ww / width)
        while True:  # the whole view, at the lowest altitude and widest roll, stays on the photo
            half_x, half_y = self._half_extent(width / zoom / (1 - altitude_change), height / zoom / (1 - altitude_change),
                                               roll_degrees)
            if 2 * half_x <= ww and 2 * half_y <= wh:
                break
            zoom *= 1.1
        span_x, span_y = ww - 2 * half_x, wh - 2 * half_y
        sx, sy = rng.choice([-1, 1], 2)
        start = (ww / 2 - sx * span_x / 2, wh / 2 - sy * span_y / 2)
        pan = (sx * span_x / frames_hint, sy * span_y / frames_hint * rng.uniform(0.3, 1.0))
        self.camera = Camera(width, height, start, pan, zoom, altitude_change, roll_degrees, 0.0, frames_hint)
        self.index = 0

    @staticmethod
    def _half_extent(view_w: float, view_h: float, roll_degrees: float) -> tuple[float, float]:
        a = math.radians(roll_degrees)
        return (view_w * math.cos(a) + view_h * math.sin(a)) / 2, (view_w * math.sin(a) + view_h * math.cos(a)) / 2

    def frames(self, count: int) -> Iterator[Labelled]:
        for _ in range(count):
            yield self.step()

    def step(self) -> Labelled:
        image, m = self.camera.view(self.world, self.index)
        xyxy, truncation, keep = project(self.boxes, m, self.width, self.height)
        self.index += 1
        ids = np.flatnonzero(keep).astype(np.int64) + 1
        return Labelled(image, FrameTruth(xyxy, ids, self.category[keep], occlusion=np.zeros(len(xyxy), np.int64),
                                          truncation=truncation))


def write_video(path: str, scene: ProceduralScene | FlyOver, count: int, fps: float = 30.0,
                encoding: Encoding = Encoding()) -> list[FrameTruth]:
    """Render `count` frames to an mp4 and return their ground truth."""
    writer = Mp4Encoder(Path(path), fps, scene.width, scene.height, encoding)
    truth = []
    try:
        for frame in scene.frames(count):
            writer.write(frame.image)
            truth.append(frame.truth)
    except BaseException:
        writer.abort()
        raise
    writer.close()
    return truth


def write_visdrone(root: Path, name: str, scene: ProceduralScene | FlyOver | TimeLapse, count: int, fps: float = 30.0,
                   video: bool = True, quality: int = 95, encoding: Encoding = Encoding()) -> Path:
    """Save `count` frames as VisDrone-VID `sequences/<name>/0000001.jpg` plus
    `annotations/<name>.txt` (and `<name>.mp4`, encoded as `encoding` says). Written under
    temporary names and renamed when complete."""
    seq_dir, ann = root / "sequences" / name, root / "annotations" / f"{name}.txt"
    for d in (seq_dir.parent, ann.parent):
        d.mkdir(parents=True, exist_ok=True)
    tmp_dir = seq_dir.with_name(f".{name}.partial-{os.getpid()}")
    tmp_ann, tmp_video = temporary_name(ann), temporary_name(root / f"{name}.mp4")
    shutil.rmtree(tmp_dir, ignore_errors=True)
    tmp_dir.mkdir()
    writer = Mp4Encoder(tmp_video, fps, scene.width, scene.height, encoding) if video else None
    try:
        with open(tmp_ann, "w") as out:
            for i, frame in enumerate(scene.frames(count), 1):
                cv2.imwrite(str(tmp_dir / f"{i:07d}.jpg"), frame.image, [cv2.IMWRITE_JPEG_QUALITY, quality])
                if writer is not None:
                    writer.write(frame.image)
                t = frame.truth
                for (x0, y0, x1, y1), tid, cat, occ, trunc in zip(t.xyxy, t.ids, t.category, t.data["occlusion"],
                                                                  t.data["truncation"]):
                    category = VISDRONE_CATEGORIES.get(str(cat).lower(), VISDRONE_OTHERS)
                    out.write(f"{i},{tid},{x0:.2f},{y0:.2f},{x1 - x0:.2f},{y1 - y0:.2f},1,{category},{trunc},{occ}\n")
        if writer is not None:
            writer.close()
        if seq_dir.exists():
            shutil.rmtree(seq_dir)
        publish([*([(tmp_video, root / f"{name}.mp4")] if writer is not None else []), (tmp_dir, seq_dir), (tmp_ann, ann)])
    except BaseException:
        if writer is not None:
            writer.abort()
        shutil.rmtree(tmp_dir, ignore_errors=True)
        tmp_ann.unlink(missing_ok=True)
        tmp_video.unlink(missing_ok=True)
        raise
    return seq_dir


def roads(width: int, height: int, objects: int, seed: int, frames: int, speed: float = 3.0,
          altitude_change: float = 0.15, roll: float = 2.0, pan: tuple[float, float] = (2.0, 1.0)) -> ProceduralScene:
    """The procedural scene `scope synth` renders: vehicles of 24-56 px on roads between trees,
    the camera panning and swinging in altitude and roll."""
    return ProceduralScene(width, height, objects, seed, size_range=(24, 56), speed=speed, pan=pan, roads=True,
                           trees=4.0, altitude_change=altitude_change, roll_degrees=roll, frames_hint=frames)


class TimeLapse:
    """Every `every`-th frame of a scene, from its first: frames seconds apart (a time-lapse, a
    video sampled sparsely), where each vehicle and the camera move `every` times as far from
    one frame to the next as in the scene."""

    def __init__(self, scene: ProceduralScene | FlyOver, every: int) -> None:
        self.scene, self.every = scene, every
        self.width, self.height = scene.width, scene.height

    @staticmethod
    def span(count: int, every: int) -> int:
        """The scene's own frames that `count` frames, one in `every`, cover."""
        return (count - 1) * every + 1

    def frames(self, count: int) -> Iterator[Labelled]:
        for i, frame in enumerate(self.scene.frames(self.span(count, self.every))):
            if i % self.every == 0:
                yield frame


def fly_over_photo(background: Path, labels: Path | None, names: Path | None, width: int, height: int, seed: int,
                   frames: int, altitude_change: float, roll: float) -> FlyOver:
    """A fly-over of an aerial photo: its YOLO labels, their class names from `names` or a
    names file beside them. Without labels the frames have no true boxes: a clip to look at
    or to run `scope detect` on, not one to score."""
    from scopecli.data.datasets import find_names, read_labels_file

    image = read_image(background)
    if labels is None:
        return FlyOver(image, np.zeros((0, 4)), [], width, height, seed, frames, altitude_change, roll)
    class_names = [n.strip() for n in names.read_text().splitlines() if n.strip()] if names else find_names(labels.parent)
    xyxy, category = read_labels_file(labels, image.shape[1], image.shape[0], class_names)
    return FlyOver(image, xyxy, list(category), width, height, seed, frames, altitude_change, roll)

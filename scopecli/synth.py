"""Procedural aerial scenes with exact ground truth.

A large textured ground plane, textured vehicles that move at their own velocities (some
parked), and a camera window that pans over it. Every frame comes with the true box and id of
each vehicle in view. Seeded and reproducible: the same arguments give the same pixels.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np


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


def vehicle_sprite(w: int, h: int, rng: np.random.Generator) -> np.ndarray:
    """A car seen from above: a coloured body, a dark windscreen and rear window, a light roof."""
    colour = rng.integers(30, 240, 3)
    body = np.empty((h, w, 3), dtype=np.uint8)
    body[:] = colour
    body = np.clip(body.astype(np.int16) + rng.integers(-12, 12, (h, w, 1)), 0, 255).astype(np.uint8)
    long_axis_x = w >= h
    length = w if long_axis_x else h
    a, b = int(length * 0.22), int(length * 0.32)
    c, d = int(length * 0.72), int(length * 0.8)
    if long_axis_x:
        body[1:-1, a:b] = (35, 35, 40)
        body[1:-1, c:d] = (50, 50, 55)
        body[h // 3 : h - h // 3, b:c] = np.clip(colour.astype(np.int16) + 60, 0, 255)
    else:
        body[a:b, 1:-1] = (35, 35, 40)
        body[c:d, 1:-1] = (50, 50, 55)
        body[b:c, w // 3 : w - w // 3] = np.clip(colour.astype(np.int16) + 60, 0, 255)
    cv2.rectangle(body, (0, 0), (w - 1, h - 1), (20, 20, 20), 1)
    return body


@dataclass
class Frame:
    image: np.ndarray
    xyxy: np.ndarray  # (N, 4) float32, boxes of vehicles in view, clipped to the frame
    ids: np.ndarray  # (N,) int64, stable vehicle ids (1-based)


class ProceduralScene:
    """Vehicles on a textured plane under a panning camera.

    `speed` is the vehicles' top speed and `pan` the camera's velocity, both in pixels per
    frame; a fraction `parked` of the vehicles stands still.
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
    ) -> None:
        rng = np.random.default_rng(seed)
        self.width, self.height, self.pan = width, height, np.asarray(pan, dtype=np.float64)
        self.world = ground_texture(width + 2 * margin, height + 2 * margin, rng)
        self.margin = margin
        self.sprites: list[np.ndarray] = []
        for _ in range(n_objects):
            length = int(rng.integers(*size_range))
            breadth = max(6, int(length * rng.uniform(0.4, 0.55)))
            horizontal = rng.random() < 0.5
            self.sprites.append(vehicle_sprite(length, breadth, rng) if horizontal else vehicle_sprite(breadth, length, rng))
        self.pos = rng.uniform([margin, margin], [margin + width - 60, margin + height - 60], (n_objects, 2))
        self.vel = rng.uniform(-speed, speed, (n_objects, 2)) * (rng.random((n_objects, 1)) >= parked)
        self.index = 0

    def frames(self, count: int) -> Iterator[Frame]:
        for _ in range(count):
            yield self.step()

    def step(self) -> Frame:
        wh, ww = self.world.shape[:2]
        cam = np.round(self.pan * self.index).astype(int)
        cam = np.clip(cam + self.margin, 0, [ww - self.width, wh - self.height])
        image = self.world[cam[1] : cam[1] + self.height, cam[0] : cam[0] + self.width].copy()
        boxes, ids = [], []
        for k, sprite in enumerate(self.sprites):
            sh, sw = sprite.shape[:2]
            x, y = np.round(self.pos[k]).astype(int) - cam
            x0, y0, x1, y1 = max(x, 0), max(y, 0), min(x + sw, self.width), min(y + sh, self.height)
            if x1 - x0 < sw / 2 or y1 - y0 < sh / 2:
                continue
            image[y0:y1, x0:x1] = sprite[y0 - y : y1 - y, x0 - x : x1 - x]
            boxes.append((x0, y0, x1, y1))
            ids.append(k + 1)
        self.pos += self.vel
        self.index += 1
        return Frame(image, np.asarray(boxes, dtype=np.float32).reshape(-1, 4), np.asarray(ids, dtype=np.int64))


def write_video(path: str, scene: ProceduralScene, count: int, fps: float = 30.0) -> list[Frame]:
    """Render `count` frames to an mp4 and return their ground truth (images dropped)."""
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), fps, (scene.width, scene.height))
    truth = []
    for frame in scene.frames(count):
        writer.write(frame.image)
        truth.append(Frame(np.zeros(0, np.uint8), frame.xyxy, frame.ids))
    writer.release()
    return truth

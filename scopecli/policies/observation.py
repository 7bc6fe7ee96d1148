"""What the policy sees: the frame downsampled whole, with a mark on every tracked object;
or, for a policy that reads the tracker, the tracker and the frame's grey, a few points a
vehicle (`Glance`).

`scope detect`, `scope eval` and the training environment all build it from `downsample`
and `draw_marks` (`render` is the two in one) or from `grey`, and `scope detect` makes
the frame-only part (`downsample`, `grey`) on its decode thread, so a policy sees in
deployment exactly what it saw in training.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import cv2
import numpy as np

from scopecli.core.defaults import OBS_SIZE

if TYPE_CHECKING:
    from scopecli.tracking.tracker import Tracker

MARK_COLOR = (255, 0, 255)  # BGR magenta: rare in aerial scenes, so marks read as marks
MARK_SIZE_AT_640 = 4  # the thesis's 4x4 px mark at 640x360
CELLS_ACROSS = 32  # a tracker-reading policy's cells: 1/32 of the frame's width
# The grey a tracker-reading policy reads, in points across the frame (4 px each at 1080p, 8
# at 4K): a vehicle is a few points, so its motion stands out (averaged into a whole cell, 1/32
# of the frame's width, a car moves the grey by a level or two, below the noise). Half the flow
# tracker's 960 px work image, an exact reduction and a cheap one. Chosen on the scout's
# validation sequences as the share of the untracked count its features explain: on the 4K
# scene 0.27 at 32 points across (the change map empty), 0.40 at 120, 0.57 at 240, 0.68 at 480
# (README, "Scout").
GREY_ACROSS = 480


@dataclass(frozen=True)
class Letterbox:
    """Maps frame pixels to observation pixels: scale, then offset (centred padding)."""

    scale: float
    pad_x: int
    pad_y: int
    size: tuple[int, int]  # observation width, height

    @classmethod
    def fit(cls, frame_w: int, frame_h: int, size: tuple[int, int]) -> Letterbox:
        ow, oh = size
        scale = min(ow / frame_w, oh / frame_h)
        nw, nh = round(frame_w * scale), round(frame_h * scale)
        return cls(scale, (ow - nw) // 2, (oh - nh) // 2, size)

    def points(self, xy: np.ndarray) -> np.ndarray:
        return xy * self.scale + np.array([self.pad_x, self.pad_y], dtype=np.float32)


CELL = 8  # px of observation per cell of a policy's per-cell map (model D's stride)


def cell_span(rect: tuple[float, float, float, float], cell: int = CELL) -> tuple[int, int, int, int]:
    """The cells (y0, y1, x0, x1) whose centre lies inside `rect` (x0, y0, x1, y1 in
    observation px), at least one: where an object whose centre is in the rect is scored."""
    def span(a: float, b: float) -> tuple[int, int]:  # cells i with a <= (i + 0.5) * cell < b
        first = max(0, int(np.ceil(a / cell - 0.5)))
        return first, max(first + 1, int(np.ceil(b / cell - 0.5)))

    return (*span(rect[1], rect[3]), *span(rect[0], rect[2]))


def mark_size(obs_width: int) -> int:
    return max(1, round(MARK_SIZE_AT_640 * obs_width / 640))


def downsample(frame: np.ndarray, size: tuple[int, int] = OBS_SIZE) -> tuple[np.ndarray, Letterbox]:
    """The frame letterboxed into `size` (width, height), no marks yet, and the mapping used.

    Bilinear resampling: at 640x360 it costs a fifth of area averaging and the policy only
    needs the coarse layout. Training caches this image once per frame.
    """
    h, w = frame.shape[:2]
    box = Letterbox.fit(w, h, size)
    nw, nh = round(w * box.scale), round(h * box.scale)
    small = cv2.resize(frame, (nw, nh), interpolation=cv2.INTER_LINEAR)
    if (nw, nh) == size:
        return small, box
    obs = np.zeros((size[1], size[0], 3), dtype=np.uint8)
    obs[box.pad_y : box.pad_y + nh, box.pad_x : box.pad_x + nw] = small
    return obs, box


def draw_marks(obs: np.ndarray, tracked_xyxy: np.ndarray, box: Letterbox) -> np.ndarray:
    """Mark the centre of each tracked box (frame pixels) on the observation, in place."""
    if not len(tracked_xyxy):
        return obs
    size = box.size
    centres = np.stack([(tracked_xyxy[:, 0] + tracked_xyxy[:, 2]) / 2, (tracked_xyxy[:, 1] + tracked_xyxy[:, 3]) / 2], 1)
    m = mark_size(size[0])
    top_left = np.floor(box.points(centres) - m / 2).astype(np.int64)
    top_left[:, 0] = np.clip(top_left[:, 0], 0, size[0] - m)
    top_left[:, 1] = np.clip(top_left[:, 1], 0, size[1] - m)
    offsets = np.arange(m)
    ys = (top_left[:, 1, None, None] + offsets[None, :, None]).repeat(m, axis=2)
    xs = (top_left[:, 0, None, None] + offsets[None, None, :]).repeat(m, axis=1)
    obs[ys, xs] = MARK_COLOR
    return obs


def render(frame: np.ndarray, tracked_xyxy: np.ndarray, size: tuple[int, int] = OBS_SIZE) -> np.ndarray:
    """What the policy sees: `frame` downsampled into `size`, with tracked box centres marked.

    Returns a uint8 BGR image of shape (height, width, 3).
    """
    obs, box = downsample(frame, size)
    return draw_marks(obs, tracked_xyxy, box)


def cell_shape(width: int, height: int) -> tuple[int, int]:
    """Rows and columns of a tracker-reading policy's cells for a frame of this size: square-ish
    cells, `CELLS_ACROSS` across."""
    return max(1, round(CELLS_ACROSS * height / width)), CELLS_ACROSS


def grey(frame: np.ndarray, work: np.ndarray | None = None) -> np.ndarray:
    """The frame's grey averaged into `GREY_ACROSS` points across (float32, 480x270 at 16:9).
    `work`: the flow tracker's grey work image of this frame (the same picture, smaller to
    average), if it has one."""
    if work is None:
        work = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if frame.ndim == 3 else frame
    size = (GREY_ACROSS, max(1, round(GREY_ACROSS * frame.shape[0] / frame.shape[1])))
    return cv2.resize(work, size, interpolation=cv2.INTER_AREA).astype(np.float32)


class Glance(NamedTuple):
    """The observation of a policy that reads the tracker (`Policy.reads_tracker`): the
    run's tracker after it moved to this frame (tracks, lost counts, camera motion) and the
    frame's `grey`."""

    tracker: Tracker
    grey: np.ndarray

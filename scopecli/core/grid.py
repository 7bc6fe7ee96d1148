"""The zoom grid: which full-resolution rectangles the policy can send to the detector.

Action k (1-based) zooms into tile k-1, tiles numbered row by row from the top left.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from scopecli.core.defaults import GRID

Rect = tuple[int, int, int, int]  # x0, y0, x1, y1 in frame pixels, x1/y1 exclusive


AUTO = (0, 0)  # a grid of (0, 0) rows x cols: sized by `grid_for` from each frame


def grid_for(width: int, height: int, tile: tuple[int, int]) -> tuple[int, int]:
    """Rows and columns of native-resolution tiles about the detector's input size (`tile`,
    width x height): 2x3 on 1080p and 4x6 on 4K for a 640 input, 1x2 on 1024x540, the whole
    frame on 684x547. A frame up to 1.25 inputs across gets one tile there (shrunk to no less
    than 0.8x) rather than two that overlap by three quarters; smaller tiles would be upscaled
    and their vehicles grow out of the sizes the detector learned. Larger ones, under a low
    budget too, lose more vehicles than their faster turn finds on long clips of real ground
    (README, Budgets)."""
    return (max(1, math.ceil(height / tile[1] - 0.25)), max(1, math.ceil(width / tile[0] - 0.25)))


def input_scale(width: float, height: float, input_size: tuple[int, int]) -> float:
    """How much the detector's letterbox resizes a `width` x `height` crop into its input:
    what turns a vehicle's size in the frame into its size at the detector."""
    return min(input_size[0] / width, input_size[1] / height)


def parse_grid(text: str) -> tuple[int, int]:
    """'2x3' -> (rows, cols); 'auto' -> AUTO."""
    if text.strip().lower() == "auto":
        return AUTO
    try:
        rows, cols = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"grid {text!r} is not ROWSxCOLS, e.g. 2x3") from None
    if rows < 1 or cols < 1:
        raise ValueError(f"grid {text!r} needs at least one row and one column")
    return rows, cols


def parse_size(text: str) -> tuple[int, int]:
    """'640x360' -> (width, height)."""
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"size {text!r} is not WIDTHxHEIGHT, e.g. 640x360") from None
    return width, height


def _starts(length: int, tile: int, count: int) -> list[int]:
    if count == 1:
        return [(length - tile) // 2]
    return [round(i * (length - tile) / (count - 1)) for i in range(count)]


@dataclass(frozen=True)
class TileGrid:
    """A rows x cols grid of tiles over a width x height frame.

    Tiles are first sized so neighbours share `overlap` of their extent, then grown towards
    square as far as the frame allows (detectors see square inputs; a stretched crop is
    letterboxed into few pixels). Tiles stay evenly spread, first and last flush with the
    frame borders, so every pixel is in at least one tile.
    """

    width: int
    height: int
    rows: int = GRID[0]
    cols: int = GRID[1]
    overlap: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.overlap < 1.0:
            raise ValueError(f"tile overlap {self.overlap} must be in [0, 1)")

    @property
    def tile_size(self) -> tuple[int, int]:
        tw = self.width / (self.cols - (self.cols - 1) * self.overlap)
        th = self.height / (self.rows - (self.rows - 1) * self.overlap)
        side = max(tw, th)
        return min(self.width, round(side)), min(self.height, round(side))

    @property
    def tiles(self) -> list[Rect]:
        tw, th = self.tile_size
        xs = _starts(self.width, tw, self.cols)
        ys = _starts(self.height, th, self.rows)
        return [(x, y, x + tw, y + th) for y in ys for x in xs]

    def __len__(self) -> int:
        return self.rows * self.cols

    def crop(self, frame: np.ndarray, index: int) -> np.ndarray:
        x0, y0, x1, y1 = self.tiles[index]
        return frame[y0:y1, x0:x1]


FULL_FRAME = -1  # a plan entry meaning "the whole frame, downsampled to the detector input"


def region(grid: TileGrid, index: int) -> Rect:
    """The frame rectangle of a plan entry: a tile index or FULL_FRAME."""
    if index == FULL_FRAME:
        return (0, 0, grid.width, grid.height)
    return grid.tiles[index]

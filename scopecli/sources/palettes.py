"""Thermal palettes: a thermal camera's false-colour or black-hot video turned back into the
white-hot grey the shipped detector learned thermal vehicles from (HIT-UAV), before anything
looks at the frames.

A thermal camera measures one value per pixel and shows it through a palette. Seen in colour,
the detector loses 0.1-0.4 AP@0.5 (`benchmarks/bench_detector.py`, held-out thermal frames);
read back as grey, it sees what it was trained on. Each reading is generic, not one camera's
table, so it holds for palettes of its kind it has never met:

- ironbow (also inferno, hot iron, lava, fulgurite): brightness rises with heat, so grey is
  the frame's luma (on the detector's validation frames luma beat CIELAB lightness: 0.745
  against 0.735 in inferno, 0.747 against 0.617 in OpenCV's "hot");
- rainbow (also jet, turbo, rainbow HC): hue runs from blue (cold) to red (hot), so grey is
  the hue's place on that run; where there is little colour (the black and white ends some
  rainbows have, where hue means nothing), luma. A blend by saturation scored lower on
  validation (jet 0.627 against 0.648): jet's greens are only half saturated;
- black-hot: luma, inverted.
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

from scopecli.core.errors import ScopeError

NONE = "none"  # the frames as they are: colour video, or white-hot thermal
COLD_HUE, WRAP_HUE = 240.0, 330.0  # degrees: blue is the cold end; hues past WRAP_HUE are reds, the hot end
COLOURED = 64  # saturation (of 255) from which a rainbow pixel's hue is read, below it its luma


def _hue_heat() -> np.ndarray:
    """Heat 0-255 of each OpenCV full-range hue (0-255 for 0-360 degrees), blue 0 to red 255."""
    hue = np.arange(256) * (360.0 / 256.0)
    hue = np.where(hue > WRAP_HUE, hue - 360.0, hue)  # magenta-reds next to red, violets next to blue
    return (np.clip((COLD_HUE - hue) / COLD_HUE, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


HUE_HEAT = _hue_heat()


def _luma(frame: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)


def _bgr(grey: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)


def black_hot(frame: np.ndarray) -> np.ndarray:
    return _bgr(255 - _luma(frame))


def ironbow(frame: np.ndarray) -> np.ndarray:
    return _bgr(_luma(frame))


def rainbow(frame: np.ndarray) -> np.ndarray:
    hsv = cv2.cvtColor(frame, cv2.COLOR_BGR2HSV_FULL)
    return _bgr(np.where(hsv[..., 1] >= COLOURED, cv2.LUT(hsv[..., 0], HUE_HEAT), _luma(frame)))


PALETTES: dict[str, Callable[[np.ndarray], np.ndarray] | None] = {
    NONE: None, "black-hot": black_hot, "ironbow": ironbow, "rainbow": rainbow}


def reader(palette: str) -> Callable[[np.ndarray], np.ndarray] | None:
    """The function that turns a frame recorded in `palette` into white-hot grey (None: none)."""
    if palette not in PALETTES:
        raise ScopeError(f"palette {palette!r}: not one of {', '.join(PALETTES)}")
    return PALETTES[palette]

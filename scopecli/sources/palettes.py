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
  the hue's place on that run, carried on by darkness at its ends (dark blue is colder than
  blue, dark red hotter than red); where there is little colour (the black and white ends
  some rainbows have, where hue means nothing), luma. A blend by saturation scored lower on
  validation (jet 0.627 against 0.648): jet's greens are only half saturated;
- black-hot: luma, inverted.

The palette is not applied by a guess unless asked (`auto`, for a batch of mixed footage): a
colour frame read as grey loses its colour, and a wrong guess would cost a user's day video
that without a word. Without it, a frame that looks like a false-colour palette is named in a
warning (`guess`).
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

from scopecli.core.errors import ScopeError

NONE = "none"  # the frames as they are: colour video, or white-hot thermal
AUTO = "auto"  # each input read as the palette its first frame looks recorded in (`guess`), else as it is
COLD_HUE, WRAP_HUE = 240.0, 330.0  # degrees: blue is the cold end; hues past WRAP_HUE are reds, the hot end
COLOURED = 64  # saturation (of 255) from which a rainbow pixel's hue is read, below it its luma
# a rainbow's ends run on in darkness: in the last tenth of the hue run, full darkness adds a
# third of the run (chosen on the detector's validation frames saved as JPEG: jet 0.648, 0.704,
# 0.717 and 0.716, turbo 0.664, 0.691, 0.690 and 0.652 for none, 0.15, a third and 0.6)
END, DARK_END = 0.1, 1.0 / 3.0


def _rainbow_heat() -> np.ndarray:
    """Heat 0-255 of each OpenCV full-range hue (0-255 for 0-360 degrees) and value: the hue's
    place on the run from blue to red, carried on by darkness in the run's last tenth at either
    end (jet runs from dark blue, colder than blue, to dark red, hotter than red)."""
    hue = np.arange(256) * (360.0 / 256.0)
    hue = np.where(hue > WRAP_HUE, hue - 360.0, hue)  # magenta-reds next to red, violets next to blue
    heat = np.clip((COLD_HUE - hue) / COLD_HUE, 0.0, 1.0)[:, None]
    dark = 1.0 - np.arange(256)[None, :] / 255.0
    ends = np.clip((heat - (1.0 - END)) / END, 0.0, 1.0) - np.clip((END - heat) / END, 0.0, 1.0)
    heat = (heat + DARK_END * dark * ends + DARK_END) / (1.0 + 2.0 * DARK_END)
    return (heat * 255.0 + 0.5).astype(np.uint8)


RAINBOW_HEAT = _rainbow_heat()  # [hue, value]


def _luma(frame: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)


def black_hot(frame: np.ndarray) -> np.ndarray:
    return 255 - _luma(frame)


def ironbow(frame: np.ndarray) -> np.ndarray:
    return _luma(frame)


def rainbow(frame: np.ndarray) -> np.ndarray:
    hue, saturation, value = cv2.split(cv2.cvtColor(frame, cv2.COLOR_BGR2HSV_FULL))
    # the table at each pixel's (value, hue): remap is a 2-D lookup, 4x faster than numpy's indexing
    heat = cv2.remap(RAINBOW_HEAT, value.astype(np.float32), hue.astype(np.float32), cv2.INTER_NEAREST)
    return np.where(saturation >= COLOURED, heat, _luma(frame))


PALETTES: dict[str, Callable[[np.ndarray], np.ndarray] | None] = {
    NONE: None, "black-hot": black_hot, "ironbow": ironbow, "rainbow": rainbow}


# a false-colour palette is vivid and one-dimensional: its colour follows from one number. Day
# video (real frames of every shared set: mean chroma 4-10, even under a street-light tint 6-19)
# keeps most of its colour's variance at any one lightness or hue (0.25-0.95 of it); OpenCV's
# ironbow-like maps keep 0.004-0.035 at one lightness, jet and turbo 0.014-0.086 of lightness at one hue. One
# colour in many strengths (a field of grass, a sodium-lit street, sand) is one-dimensional too,
# but keeps its hue: from dark to bright its colour turns 2-11 degrees, an ironbow-like map's
# 25 or more (held-out thermal frames: medians 64-114, the least 25, OpenCV's "hot")
VIVID, ONE_DIMENSIONAL, TURN = 30.0, (0.05, 0.15), 20.0  # mean CIELAB chroma; variance left; degrees


def _left(values: np.ndarray, key: np.ndarray, bins: int) -> float:
    """The share of `values`' variance left once `key` (0-255) is known to 1/`bins` of its range."""
    groups = (key.astype(np.int32) * bins) >> 8
    total = float(values.var(axis=0).sum()) * len(values)
    left = sum(float(values[groups == g].var(axis=0).sum()) * int((groups == g).sum()) for g in np.unique(groups))
    return left / max(total, 1e-9)


def _turn(lab: np.ndarray, bins: int = 32) -> float:
    """Degrees the colour's hue turns from the darkest to the brightest of `lab`'s pixels
    (CIELAB, 8-bit): of the mean colour at each lightness, where it is a colour."""
    groups = (lab[:, 0].astype(np.int32) * bins) >> 8
    angles = []
    for g in np.unique(groups):
        here = groups == g
        a, b = lab[here, 1].mean() - 128, lab[here, 2].mean() - 128
        if here.sum() >= len(lab) // 100 and np.hypot(a, b) >= 10:
            angles.append(np.arctan2(b, a))
    turned = np.unwrap(np.array(angles)) if len(angles) > 1 else np.zeros(1)
    return float(np.degrees(turned.max() - turned.min()))


def guess(frame: np.ndarray) -> str | None:
    """The palette a frame looks recorded in (ironbow, rainbow), or None: colour video, grey
    (white-hot or black-hot look alike) or anything else."""
    small = cv2.resize(frame, (160, max(1, round(160 * frame.shape[0] / frame.shape[1]))), interpolation=cv2.INTER_AREA)
    lab = cv2.cvtColor(small, cv2.COLOR_BGR2Lab).reshape(-1, 3).astype(np.float32)
    if np.hypot(lab[:, 1] - 128, lab[:, 2] - 128).mean() < VIVID:
        return None
    if _left(lab[:, 1:], lab[:, 0], 32) <= ONE_DIMENSIONAL[0]:
        return "ironbow" if _turn(lab) >= TURN else None
    hsv = cv2.cvtColor(small, cv2.COLOR_BGR2HSV_FULL).reshape(-1, 3)
    coloured = hsv[:, 1] >= COLOURED
    if coloured.sum() > len(hsv) // 2 and _left(lab[coloured, :1], hsv[coloured, 0], 36) <= ONE_DIMENSIONAL[1]:
        return "rainbow"
    return None


NAMES = (*PALETTES, AUTO)


def check(palette: str) -> str:
    if palette not in NAMES:
        raise ScopeError(f"palette {palette!r}: not one of {', '.join(NAMES)}")
    return palette


def reader(palette: str) -> Callable[[np.ndarray], np.ndarray] | None:
    """The function that turns a BGR frame recorded in `palette` into white-hot grey, one
    channel (None: none; `sources.frames.as_bgr` makes it BGR again)."""
    return PALETTES[check(palette)] if palette != AUTO else None

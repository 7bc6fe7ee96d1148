"""The ideal world: ground truth as both detector and tracker, the one place where a zoom's
outcome is decided for training the policy (`env`) and for scoring it alone (`evaluate`).

Rules, identical in both:
- A zoom into a tile catches every object with at least `containment` of its box inside it;
  a caught object stays tracked while it is in view (its id is in the frame's truth), and
  is marked on the policy's observation.
- Ignore regions (VisDrone's ignored regions and "others": parked cars, crowds the
  annotators left out) hold vehicles a real detector finds and a real tracker carries, but
  nobody scores. So a zoom that covers one (at `containment`) catches it as if it were an
  object: it is marked from then on, while a region of the next frame overlaps it (IoU >=
  0.5), and the zoom counts neither as a catch nor as a miss. Objects inside ignore regions
  never reach the truth (the dataset readers drop them), so no policy is charged for them.
- The oracle zooms into the tile holding the most untracked objects, by the same
  containment (`busiest_tile` over `untracked`); it skips when none holds one.
- Zooms that fail (training only, `SizeRecall`): a real detector misses some of what a zoom
  covers, no mark appears, and a policy trained on perfect zooms never learns that looking
  again is worth it. With a detector's recall by object size, measured on the training
  sequences' own frames, each covered object is found with that probability on each zoom.
  Scoring stays ideal: `scope eval` measures the policy alone, and the real detector separately.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from scopecli.core import boxes
from scopecli.core.grid import Rect, input_scale
from scopecli.core.truth import FrameTruth

REGION_IOU = 0.5  # a caught ignore region carries to the next frame's region it overlaps this much



def tile_counts(xyxy: np.ndarray, tiles: list[Rect], containment: float) -> np.ndarray:
    """Per tile, how many of these boxes it contains (each at least `containment` inside)."""
    if not len(xyxy):
        return np.zeros(len(tiles), np.int64)
    return np.array([int((boxes.containment(xyxy, rect) >= containment - 1e-6).sum()) for rect in tiles])


def busiest_tile(xyxy: np.ndarray, tiles: list[Rect], containment: float) -> int | None:
    """The tile containing the most of these boxes, or None when it contains none."""
    counts = tile_counts(xyxy, tiles, containment)
    best = int(np.argmax(counts))
    return best if counts[best] else None


@dataclass
class Zoom:
    """What one zoom did: objects newly tracked, ignore regions newly covered."""

    new: int
    regions: int

    @property
    def missed(self) -> bool:
        return not self.new and not self.regions


class IdealTracker:
    """Tracked ids and covered ignore regions over one clip; `see` each frame, then `zoom`."""

    def __init__(self, containment: float = 0.5) -> None:
        self.containment = containment
        self.reset()

    def reset(self) -> None:
        self.ids: set[int] = set()
        self.regions = np.zeros((0, 4), np.float32)
        self.truth = FrameTruth.empty()
        self.held = np.zeros(0, bool)

    def see(self, truth: FrameTruth) -> None:
        """A new frame: objects that left the view and regions no longer there are dropped."""
        self.truth = truth
        self.ids &= set(truth.ids.tolist())
        if len(self.regions) and len(truth.ignore):
            self.regions = truth.ignore[boxes.iou(truth.ignore, self.regions).max(1) >= REGION_IOU]
        else:
            self.regions = np.zeros((0, 4), np.float32)
        self.held = np.isin(truth.ids, list(self.ids))

    @property
    def marks(self) -> np.ndarray:
        """Boxes the policy sees marked: tracked objects and covered ignore regions."""
        return np.concatenate([self.truth.xyxy[self.held], self.regions]).astype(np.float32)

    @property
    def untracked(self) -> np.ndarray:
        return self.truth.xyxy[~self.held]

    def untracked_at(self, frame_index: int) -> np.ndarray:
        """The oracle's view (`policies.baselines.OraclePolicy`): untracked objects of the frame last seen."""
        return self.untracked

    @property
    def all_tracked(self) -> bool:
        return bool(self.held.all())

    def counts(self, tiles: list[Rect]) -> np.ndarray:
        """Per tile, the untracked objects a zoom there would catch."""
        return tile_counts(self.untracked, tiles, self.containment)

    def zoom(self, rect: Rect, finds: Callable[[np.ndarray], np.ndarray] | None = None) -> Zoom:
        """Look into `rect`; `finds(xyxy)` says which covered boxes the detector finds (all
        when None)."""
        covered = self._inside(self.truth.xyxy, rect)
        if finds is not None and covered.any():
            covered[covered] = finds(self.truth.xyxy[covered])
        caught = set(self.truth.ids[covered].tolist())
        new = caught - self.ids
        self.ids |= new
        self.held = np.isin(self.truth.ids, list(self.ids))
        regions = self.truth.ignore[self._inside(self.truth.ignore, rect)]
        if len(self.regions) and len(regions):
            regions = regions[boxes.iou(regions, self.regions).max(1) < REGION_IOU]
        self.regions = np.concatenate([self.regions, regions]).astype(np.float32)
        return Zoom(len(new), len(regions))

    def _inside(self, xyxy: np.ndarray, rect: Rect) -> np.ndarray:
        if not len(xyxy):
            return np.zeros(0, bool)
        return boxes.containment(xyxy, rect) >= self.containment - 1e-6


class SizeRecall:
    """A detector's recall by object size, as `evaluate.metrics.recall_by_size` measures it: px
    (longest side at the detector's input) -> probability of being found. Bins with fewer
    than `least` boxes are not trusted; sizes without a trusted bin take the nearest one's."""

    def __init__(self, edges_px: list[float], recall: list[float | None], input_px: int = 640,
                 boxes: list[int] | None = None, least: int = 20) -> None:
        counts = boxes if boxes is not None else [least] * len(recall)
        known = [(e, r) for e, r, n in zip(edges_px, recall, counts) if r is not None and n >= least]
        if not known:
            raise ValueError(f"no size bin holds {least} measured boxes")
        self.edges = np.array([e for e, _ in known], np.float64)
        self.recall = np.array([r for _, r in known], np.float64)
        self.input_px = input_px

    def table(self) -> dict[str, list[float]]:
        return {"edges_px": self.edges.tolist(), "recall": self.recall.tolist(), "input_px": self.input_px}

    def __call__(self, px: np.ndarray) -> np.ndarray:
        return self.recall[np.clip(np.searchsorted(self.edges, px, side="right") - 1, 0, len(self.edges) - 1)]

    def finds(self, rect: Rect, rng: np.random.Generator) -> Callable[[np.ndarray], np.ndarray]:
        """For a zoom into `rect` (frame px): which boxes the detector finds, drawn at random
        by their size at its input (the tile letterboxed into it)."""
        scale = input_scale(rect[2] - rect[0], rect[3] - rect[1], (self.input_px, self.input_px))

        def draw(xyxy: np.ndarray) -> np.ndarray:
            side = np.maximum(xyxy[:, 2] - xyxy[:, 0], xyxy[:, 3] - xyxy[:, 1]) * scale
            return rng.random(len(xyxy)) < self(side)

        return draw

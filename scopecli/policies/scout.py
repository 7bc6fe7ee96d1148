"""Scout: a learned policy that costs almost nothing, because it reads what the pipeline already
knows instead of looking at pixels.

Its observation (`observation.Glance`) is the run's tracker, with its tracks, how long each has
been lost and the camera's motion, and the frame's grey at 480 points across (made on the decode
thread). Scout keeps a few coarse maps of the ground in cells of 1/32 of the frame's width, moved
with the camera every frame (`cv2.warpAffine` on maps of about 32x18): how many frames since the
detector last saw each cell (cells the camera brings into view have never been seen), how much the
ground changed there, camera motion taken out, outside every tracked box (a vehicle nobody tracks
moves there; read on the grey's points, where a car is a few of them, and averaged into the cells),
and where new tracks were born (the roads and edges traffic comes from). Per tile it sums these and
counts its tracks, the tracks weighted by how long since a look re-anchored them (a track carried
by flow alone drifts off its vehicle), the tracks the flow lost, and the vehicles its ground that
no look has seen would hold at the density of the tracks on the ground seen: a tile never looked at
holds about what the looked-at ones did, and on 4K's 24 tiles most of the scene is unseen for a
while (`FEATURES`). A small network trained on ground truth (`scope train --target scout`) turns
them into the number of untracked vehicles a look at that tile would find.

It asks to look when a tile is worth at least `threshold` of them and ranks the tiles for the
floor's looks (`best`); the floor holds it to its budget (`floor.Floor`). It runs on any grid:
its maps are in frame cells, its tiles the run's.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from scopecli.core.errors import ScopeError
from scopecli.core.grid import FULL_FRAME, TileGrid
from scopecli.core.shipped import SCOUT, shipped_if_any
from scopecli.policies.base import SKIP, Plan, Policy
from scopecli.policies.observation import Glance, cell_shape

# scout/2: "change" read on the grey's points (`observation.GREY_ACROSS`); a scout/1 file was
# trained on a grey of one point a cell, where that feature stayed 0, and reads nonsense now
INTERFACE = "scout/2"
FEATURES = ("age", "never", "tracks", "stale", "lost", "change", "births", "unseen")
NEVER = 1e4  # the age of ground no look has seen
AGE_SCALE = 300.0  # frames: ages are read as min(age, AGE_SCALE) / AGE_SCALE
BIRTHS_KEEP = 0.995  # a frame's share of the birth map kept: births of the last ~200 frames count
CHANGE_STEP = 8.0  # grey levels of change (0-255) below which a cell is noise
STALE_UNITS = 10.0  # a track's staleness: 10 at AGE_SCALE frames since its ground was looked at


def shipped_scout() -> Path | None:
    return shipped_if_any(SCOUT)


class TileFeatures:
    """The per-tile features of `FEATURES` from the run's tracker, frame by frame."""

    def reset(self, grid: TileGrid) -> None:
        self.rows, self.cols = cell_shape(grid.width, grid.height)
        self.cell = (grid.width / self.cols, grid.height / self.rows)  # frame px per cell
        centres_x = (np.arange(self.cols) + 0.5) * self.cell[0]
        centres_y = (np.arange(self.rows) + 0.5) * self.cell[1]
        # membership[k, cell]: the cells whose centre is inside tile k (at least the nearest one)
        self.membership = np.zeros((len(grid), self.rows * self.cols), np.float32)
        for k, (x0, y0, x1, y1) in enumerate(grid.tiles):
            inside = ((centres_y[:, None] >= y0) & (centres_y[:, None] < y1)
                      & (centres_x[None, :] >= x0) & (centres_x[None, :] < x1))
            if not inside.any():
                inside[min(int((y0 + y1) / 2 / self.cell[1]), self.rows - 1),
                       min(int((x0 + x1) / 2 / self.cell[0]), self.cols - 1)] = True
            self.membership[k] = inside.ravel()
        self.share = self.membership / self.membership.sum(1, keepdims=True)
        self.age = np.full((self.rows, self.cols), NEVER, np.float32)
        self.change = np.zeros((self.rows, self.cols), np.float32)
        self.births = np.zeros((self.rows, self.cols), np.float32)
        self.small: np.ndarray | None = None
        self.next_id = 0

    def _cells(self, xyxy: np.ndarray) -> np.ndarray:
        """The flat cell index of each box's centre."""
        cx = np.clip(((xyxy[:, 0] + xyxy[:, 2]) / 2 / self.cell[0]).astype(np.int64), 0, self.cols - 1)
        cy = np.clip(((xyxy[:, 1] + xyxy[:, 3]) / 2 / self.cell[1]).astype(np.int64), 0, self.rows - 1)
        return cy * self.cols + cx

    @staticmethod
    def _covered(xyxy: np.ndarray, shape: tuple[int, int], point: tuple[float, float]) -> np.ndarray:
        """The grey's points (`shape`, `point` frame px wide and high) whose centre lies in any
        of these boxes (frame px) grown by a point each way (the ground a tracked vehicle just
        left changed too), by a summed-area table."""
        rows, cols = shape
        mark = np.zeros((rows + 1, cols + 1), np.float32)
        if len(xyxy):
            x0 = np.clip(np.ceil(xyxy[:, 0] / point[0] - 1.5), 0, cols).astype(np.int64)
            x1 = np.clip(np.ceil(xyxy[:, 2] / point[0] + 0.5), 0, cols).astype(np.int64)
            y0 = np.clip(np.ceil(xyxy[:, 1] / point[1] - 1.5), 0, rows).astype(np.int64)
            y1 = np.clip(np.ceil(xyxy[:, 3] / point[1] + 0.5), 0, rows).astype(np.int64)
            np.add.at(mark, (y0, x0), 1)
            np.add.at(mark, (y0, x1), -1)
            np.add.at(mark, (y1, x0), -1)
            np.add.at(mark, (y1, x1), 1)
        return cv2.integral(mark, sdepth=cv2.CV_32F)[1:-1, 1:-1] > 0.5

    def __call__(self, glance: Glance) -> np.ndarray:
        """(tiles, len(FEATURES)) for this frame: call once a frame, after the tracker advanced."""
        tracker, small = glance
        motion = tracker.motion
        # the camera's frame-to-frame motion in cells (the flow tracker's, in its work pixels;
        # the OpenCV trackers have none)
        camera = np.array(getattr(motion, "camera", np.eye(2, 3)), np.float64).copy()
        gray = getattr(motion, "prev", None)
        camera[:, 2] *= self.cols / (tracker.frame.shape[1] if gray is None else gray.shape[1])
        size = (self.cols, self.rows)
        # the three maps in one call: each OpenCV call lets the other threads take the GIL,
        # and on a busy run the main thread waits to get it back
        maps = cv2.warpAffine(np.dstack([self.age, self.change, self.births]), camera, size, flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=(NEVER, 0, 0))
        self.age, self.change, self.births = (np.ascontiguousarray(maps[..., c]) for c in range(3))
        self.age += 1
        self.births *= BIRTHS_KEEP
        tracks = tracker.tracks
        if self.small is not None and self.small.shape == small.shape:
            shift = camera.copy()
            shift[:, 2] *= small.shape[1] / self.cols  # cells to the grey's points
            before = cv2.warpAffine(self.small, shift, small.shape[::-1], flags=cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_REPLICATE)
            moved = np.maximum(np.abs(small - before) - CHANGE_STEP, 0) / CHANGE_STEP
            point = (tracker.frame.shape[1] / small.shape[1], tracker.frame.shape[0] / small.shape[0])
            moved[self._covered(tracks.xyxy, small.shape, point)] = 0
            # a cell's mean over the points inside it
            self.change += cv2.resize(moved, size, interpolation=cv2.INTER_AREA)
        self.small = small
        cells = self._cells(tracks.xyxy)
        n = self.rows * self.cols
        born = tracks.tracker_id >= self.next_id
        self.births += np.bincount(cells[born], minlength=n).reshape(self.rows, self.cols)
        self.next_id = max(self.next_id, int(tracks.tracker_id.max(initial=-1)) + 1)
        count = np.bincount(cells, minlength=n).astype(np.float32)
        lost = np.bincount(cells[tracker.lost > 0], minlength=n).astype(np.float32)
        age = np.minimum(self.age.ravel(), AGE_SCALE) / AGE_SCALE
        stale = np.bincount(cells, weights=age[cells] * STALE_UNITS, minlength=n).astype(np.float32)
        never = self.age.ravel() >= NEVER / 2
        density = count[~never].sum() / max(int((~never).sum()), 1)  # tracks a seen cell
        return np.stack([
            self.share @ age,
            self.share @ never,
            np.log1p(self.membership @ count),
            np.log1p(self.membership @ stale),
            np.log1p(self.membership @ lost),
            np.log1p(self.membership @ self.change.ravel()),
            np.log1p(self.membership @ self.births.ravel()),
            np.log1p(self.membership @ never * density),
        ], 1).astype(np.float32)

    def looked(self, plan: Plan) -> None:
        """The detector saw these tiles: their ground is fresh."""
        for k in plan:
            seen = np.ones(self.rows * self.cols, bool) if k == FULL_FRAME else self.membership[k] > 0
            self.age.ravel()[seen] = 0
            self.change.ravel()[seen] = 0


class ScoutModel:
    """The trained network: standardised features through a small ReLU MLP to the log of one
    plus the untracked vehicles a look would find, in plain numpy (microseconds a frame). It
    reads the `features` it was trained on, any of `FEATURES` in any order (a file trained
    before a feature was added reads the others)."""

    def __init__(self, mean: np.ndarray, std: np.ndarray, layers: list[tuple[np.ndarray, np.ndarray]],
                 threshold: float, meta: dict | None = None, features: tuple[str, ...] = FEATURES) -> None:
        self.mean, self.std, self.layers, self.threshold = mean, std, layers, threshold
        self.meta, self.features = meta or {}, features
        self.columns = [FEATURES.index(f) for f in features]

    @classmethod
    def load(cls, path: str | Path) -> ScoutModel:
        path = Path(path)
        try:
            d = json.loads(path.read_text(encoding="utf-8"))
            features = tuple(d["features"])
            if d.get("interface") == "scout/1":
                raise ValueError(f"made for interface scout/1, whose change feature this version reads on a finer "
                                 f"grey; retrain it (scope train --target scout) for {INTERFACE}")
            if d.get("interface") != INTERFACE or not set(features) <= set(FEATURES):
                raise ValueError(f"needs interface {INTERFACE} over features among {', '.join(FEATURES)}")
            layers = [(np.array(w, np.float32), np.array(b, np.float32)) for w, b in d["layers"]]
            model = cls(np.array(d["mean"], np.float32), np.array(d["std"], np.float32), layers,
                        float(d["threshold"]), d.get("meta"), features)
            model.predict(np.zeros((1, len(FEATURES)), np.float32))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ScopeError(f"{path}: not a scout model ({exc})") from None
        return model

    def to_json(self) -> str:
        return json.dumps({"interface": INTERFACE, "features": self.features, "mean": self.mean.tolist(),
                           "std": self.std.tolist(), "layers": [[w.tolist(), b.tolist()] for w, b in self.layers],
                           "threshold": self.threshold, "meta": self.meta}, indent=1)

    def predict(self, x: np.ndarray) -> np.ndarray:
        """Untracked vehicles expected in each row's tile, from its `FEATURES`."""
        h = (x[:, self.columns] - self.mean) / self.std
        for i, (w, b) in enumerate(self.layers):
            h = h @ w + b
            if i < len(self.layers) - 1:
                h = np.maximum(h, 0)
        return np.expm1(np.maximum(h[:, 0], 0))


class ScoutPolicy(Policy):
    """Looks at the tile worth most, when it is worth at least `threshold` vehicles (see the
    module's docstring); on a budget's floor (`floor.Floor`)."""

    name = "scout"
    reads_tracker = True
    any_grid = True  # its maps are in frame cells: the run's own tiles on any grid

    def __init__(self, model: str | Path | ScoutModel, threshold: float | None = None) -> None:
        self.path = None if isinstance(model, ScoutModel) else Path(model)
        self.model = model if isinstance(model, ScoutModel) else ScoutModel.load(self.path)
        self.threshold = self.model.threshold if threshold is None else threshold
        if threshold is not None:
            self.name = f"scout:{threshold:g}"
        self.features = TileFeatures()

    def reset(self, grid: TileGrid) -> None:
        super().reset(grid)
        self.features.reset(grid)
        self.ranking = np.zeros(len(grid), np.float32)

    def plan(self, frame_index: int, observation: Glance) -> Plan:
        return self.choose(self.features(observation))

    def choose(self, x: np.ndarray) -> Plan:
        """This frame's wish from its features: the tile worth most, if worth a look."""
        self.worth = self.model.predict(x)
        # ties (a scene with nothing worth a look) go to the tile unseen longest: round-robin
        self.ranking = self.worth + 1e-3 * x[:, FEATURES.index("age")]
        best = int(np.argmax(self.ranking))
        return (best,) if self.worth[best] >= self.threshold else SKIP

    def best(self) -> int:
        return int(np.argmax(self.ranking))

    def looked(self, frame_index: int, plan: Plan) -> None:
        self.features.looked(plan)

"""Eval-only baselines: the upper bound (an oracle that reads the ground truth) and chance."""

from __future__ import annotations

import numpy as np

from scopecli.core.grid import TileGrid
from scopecli.data.ideal import busiest_tile
from scopecli.policies.base import SKIP, Plan, Policy


class OraclePolicy(Policy):
    """Zooms into the tile holding the most untracked objects; skips when all are tracked.

    `view` says which true objects are untracked (`untracked_at(frame_index)`) and how much of
    a box a tile must contain (`containment`): the ideal tracker (`data.ideal.IdealTracker`), or
    the real one (`RealTracked`).
    """

    name = "oracle"

    def __init__(self, view) -> None:
        self.view = view

    def plan(self, frame_index: int, observation: np.ndarray | None) -> Plan:
        best = busiest_tile(self.view.untracked_at(frame_index), self.grid.tiles, self.view.containment)
        return SKIP if best is None else (best,)


class RandomPolicy(Policy):
    """Zooms into a uniformly random tile on a random `ratio` of the frames."""

    def __init__(self, ratio: float, seed: int = 0) -> None:
        self.ratio, self.seed = ratio, seed
        self.name = f"random:{ratio:.2f}"

    def reset(self, grid: TileGrid) -> None:
        super().reset(grid)
        self.rng = np.random.default_rng(self.seed)

    def plan(self, frame_index: int, observation: np.ndarray | None) -> Plan:
        return (int(self.rng.integers(len(self.grid))),) if self.rng.random() < self.ratio else SKIP

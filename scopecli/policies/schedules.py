"""Fixed schedules: the baselines a learned policy is measured against, and its floor."""

from __future__ import annotations

import numpy as np

from scopecli.core.grid import FULL_FRAME, TileGrid
from scopecli.policies.base import SKIP, Plan, Policy


class FullFrame(Policy):
    """The whole frame, downsampled to the detector input, every frame ("no scope")."""

    name = "full-frame"
    uses_tiles = False

    def plan(self, frame_index: int, observation: np.ndarray | None) -> Plan:
        return (FULL_FRAME,)


class Tiles(Policy):
    """Every tile of every `every`-th frame (SAHI; with every > 1, "SAHI + tracker")."""

    def __init__(self, every: int = 1, with_full_frame: bool = False) -> None:
        self.every, self.with_full_frame = every, with_full_frame
        self.name = ("tiles" if every == 1 else f"interval:{every}") + ("+full" if with_full_frame else "")

    def plan(self, frame_index: int, observation: np.ndarray | None) -> Plan:
        if frame_index % self.every:
            return SKIP
        tiles = tuple(range(len(self.grid)))
        return tiles + (FULL_FRAME,) if self.with_full_frame else tiles


class RoundRobin(Policy):
    """One tile per key-frame in turn; a key-frame every `every`-th frame."""

    def __init__(self, every: int = 1) -> None:
        self.every = every
        self.name = "round-robin" if every == 1 else f"round-robin:{every}"

    def plan(self, frame_index: int, observation: np.ndarray | None) -> Plan:
        if frame_index % self.every:
            return SKIP
        return ((frame_index // self.every) % len(self.grid),)


class LeastRecent(Policy):
    """Round-robin under a budget (`floor.Floor`): asks on every frame for the tile seen least
    recently, so the floor spends each call as soon as the account holds it, a look every
    1 / budget frames. A policy that asks for nothing keeps one call saved, waiting to be asked
    (`floor.BURST`), and so makes one look fewer in a run than its budget."""

    name = "round-robin"

    def reset(self, grid: TileGrid) -> None:
        super().reset(grid)
        self.last = np.arange(len(grid)) - len(grid)  # tile 0 the oldest, as the floor's clocks

    def plan(self, frame_index: int, observation: np.ndarray | None) -> Plan:
        return (int(np.argmin(self.last)),)

    def looked(self, frame_index: int, plan: Plan) -> None:
        for k in plan:
            if k >= 0:
                self.last[k] = frame_index

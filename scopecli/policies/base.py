"""What a policy is: on each frame, where (if anywhere) the detector looks.

A policy has `needs_observation`, `fit(grid)`, `reset(grid)`, `new_scene()` and
`__call__(frame_index, observation) -> plan`, where a plan is a tuple of tile indices
(`FULL_FRAME` for the whole frame downsampled); the empty tuple skips detection. Its
observation is the downsampled frame with marks (`needs_observation`), the run's `Tracker`
with the frame's grey in coarse cells (`reads_tracker`: `observation.Glance`, its tracks and
camera motion at no cost), or None. After the floor
has settled a frame's plan it tells the policy what was looked at (`looked`), and when it
must spend a look the policy did not ask for, asks for its `best` tile. A new policy is a
subclass with a `plan` method, in its own module, plus one entry in `registry.POLICIES`.
"""

from __future__ import annotations

import numpy as np

from scopecli.core.grid import TileGrid

Plan = tuple[int, ...]
SKIP: Plan = ()


class Policy:
    """Base: fixed schedules need no observation and no state."""

    name = "policy"
    needs_observation = False
    reads_tracker = False
    uses_tiles = True
    fallback: Policy | None = None  # the fixed schedule running in this policy's place, if any (`Floor`)

    def fit(self, grid: TileGrid) -> TileGrid:
        """The grid this policy plans on, given the run's grid for an input's frames (the
        same one, but for a learned policy that does not suit those frames: `Floor`)."""
        return grid

    def reset(self, grid: TileGrid) -> None:
        self.grid = grid

    def __call__(self, frame_index: int, observation: np.ndarray | None) -> Plan:
        return self.plan(frame_index, observation)

    def new_scene(self) -> None:
        """The frame about to be planned does not follow the last one (`Tracker.cut`): every
        track ended. Fixed schedules go on as they were; `Floor` looks everywhere."""

    def plan(self, frame_index: int, observation: np.ndarray | None) -> Plan:
        raise NotImplementedError

    def looked(self, frame_index: int, plan: Plan) -> None:
        """What was looked at on this frame, the floor's looks included."""

    def best(self) -> int | None:
        """The tile this policy would look at on the frame it last planned, had it to look (None:
        no preference; the floor then takes the tile it has looked at least recently)."""
        return None


class Recording(Policy):
    """Wraps a policy to remember the frame it last planned for and its plan: the detector is
    called right after, on the same thread, so this is the frame being detected (frames are
    decoded ahead on another thread, so counting them would run ahead)."""

    def __init__(self, inner: Policy, observe: bool = False) -> None:
        self.inner, self.name, self.observe = inner, inner.name + ("+obs" if observe else ""), observe
        self.needs_observation, self.uses_tiles = inner.needs_observation or observe, inner.uses_tiles
        self.reads_tracker = inner.reads_tracker
        self.last: Plan = SKIP
        self.index = -1

    def fit(self, grid: TileGrid) -> TileGrid:
        return self.inner.fit(grid)

    @property
    def fallback(self) -> Policy | None:
        return self.inner.fallback

    def reset(self, grid: TileGrid) -> None:
        super().reset(grid)
        self.inner.reset(grid)
        self.needs_observation = self.inner.needs_observation or self.observe

    def new_scene(self) -> None:
        self.inner.new_scene()

    def plan(self, frame_index: int, observation: np.ndarray | None) -> Plan:
        self.index, self.last = frame_index, self.inner(frame_index, observation)
        return self.last

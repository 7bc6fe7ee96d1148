"""The floor under a learned policy: never worse than the fixed schedule it replaces; and
the budget that holds a learned policy to a number of detector calls a frame."""

from __future__ import annotations

import logging
import math

import numpy as np

from scopecli.core.defaults import DETECTOR_INPUT
from scopecli.core.grid import FULL_FRAME, TileGrid, grid_for
from scopecli.policies.base import Plan, Policy
from scopecli.policies.observation import Letterbox
from scopecli.policies.schedules import LeastRecent, RoundRobin

log = logging.getLogger("scope")

# The default look gap, in frames per tile of the grid: a policy that never zooms then becomes
# round-robin:4, the fixed schedule it replaced. Chosen on validation sequences (2x3 grid) as
# the largest gap, 24 frames, that keeps the weakest one at round-robin:4's recall
# (benchmarks/bench_floor.py; README, "The floor").
LOOK_EVERY = 4
# The budget of a policy that runs on one unless given another (scout), in detector calls a
# frame: round-robin:4's.
DEFAULT_BUDGET = 0.25
# Under a budget of B calls a frame, round-robin at B looks at each of n tiles every n/B
# frames; the floor lets a tile wait BUDGET_SLACK times that before it is looked at whatever
# the policy wants, so that the policy can spend up to half of its looks where it chooses.
# Chosen on the shipped scout's validation sequences (AP@0.5 pooled at 0.05, 0.1 and 0.25
# calls a frame; round-robin 0.327, 0.417, 0.587): 2 gives 0.373, 0.475, 0.621; 3 gives
# 0.372, 0.470, 0.636, a mean 0.003 above, but lower on the 1080p scene at 0.25 (0.874
# against 0.887) and on the fly-over at 0.1 (0.950 against 0.968): a gain on the 4K scene
# paid for on the others, where no sequence should fall, so 2 stays.
BUDGET_SLACK = 2.0
# Looks the budget lets a policy save up and spend in a row: one saved look, so it can look
# on the frame something appears rather than on the schedule's, and no long run of calls.
# Measured as BUDGET_SLACK: 3 and 4 give 0.373, 0.474-0.475, 0.629 (4 spends 0.242 calls a
# frame at 0.25): the same at the low budgets, where scout asks often enough that the
# account never fills, and at 0.25 less than a validation gain foretells of held-out
# sequences (about 0.01; README, "Train a policy"), at the price of longer runs of calls.
BURST = 2.0
# Where round-robin at the budget comes back to every tile within this many frames (about a
# second of 30 fps video), the floor runs round-robin in a learned policy's place: each tile
# is seen so often that a policy's choice of where to look gains less than the waits it
# imposes lose. Chosen for scout (AP@0.5, `scope eval --budgets`) on its 1080p validation
# sequences with six more 1080p scenes (procedural seeds 31-36): on 2x3 at 0.25, a turn of 24
# frames, round-robin leads on 6 of the 8 (mean 0.897 against 0.887); at 0.1, a turn of 60,
# scout is at or above it on 4 of 8 (mean 0.819 against 0.815); on the 2.7K validation
# scene's 3x4 at 0.25, a turn of 48, scout leads (0.733 against 0.700). So the line lies
# between 24 and 48 frames. An explicit look gap (`--max-look-gap`) runs the policy anyway.
SHORT_TURN = 30


def parse_budgets(text: str) -> list[float]:
    """`0.05,0.1,0.25` as budgets; anything else (empty, a word, outside (0, 1]) is a ValueError."""
    try:
        values = [float(b) for b in text.split(",") if b.strip()]
    except ValueError:
        values = []
    if not values or not all(0 < b <= 1 for b in values):
        raise ValueError(f"{text!r}: comma-separated detector calls a frame, each in (0, 1], e.g. 0.05,0.1,0.25")
    return values


class Floor(Policy):
    """The floor under a learned policy, so that on any footage it does at least what the
    fixed schedule it replaces (round-robin:4) does.

    1. **Frames it was not made for.** A policy trained on 640x360 views of 1080p footage
       picks among fixed regions of its observation. On a frame whose tiles on its grid
       would be upscaled into the detector (1024x540: 341x341 tiles, 1.9x), or whose aspect
       leaves more than a fifth of the observation as letterbox bars (4:1 strips, portrait),
       its picks are worse than a fixed schedule on native tiles (measured: README, "The
       floor"). There it gives way, with a warning, to round-robin:4 on the auto grid
       (`core.grid.grid_for`).
    2. **Looking nowhere.** A learned policy fails silently on footage unlike its training
       data: it sees nothing worth a look and stops zooming, or keeps zooming into one tile
       where the detector finds nothing. Whenever some tile has not been looked at for `gap`
       frames, the floor looks there on this frame too: in place of a skip, or
       beside the policy's own zoom (two tiles on that frame). It never defers a look the
       policy asked for: measured, a floor that replaced the policy's zoom lost recall where
       the policy works. Tiles start staggered, so a policy that never zooms becomes
       round-robin with a key-frame every gap/tiles frames; one that looks around by itself
       is never overruled. The gap is at least the number of tiles. By default it is
       `LOOK_EVERY` frames per tile of the run's grid (24 on 2x3, 96 on 4K's 4x6, 8 on
       1x2), so on every grid a policy that stops zooming becomes round-robin:4, not a
       schedule that grows with the tile count (24 frames on 24 tiles would be a look on
       every frame).
    3. **A new scene.** When a frame does not follow the one before (a cut in an edited
       video, a folder of unrelated stills: the tracker found almost none of the last
       frame's background in it; or frames seconds apart, where it could follow the ground
       but not most of the tracks, or looks found the tracks' boxes empty, `Tracker.stale`;
       either way it ended every track, `Tracker.cut`), nothing tracked
       carries over and the learned policy's memory is of another scene. The floor then
       looks at every tile of that frame and starts the policy afresh (`new_scene`); the
       tiles then fall due in turn again.
       Measured on HIT-UAV's validation images (independent thermal stills), with the
       tracker ending its tracks at each cut: 0.104 AP@0.5 without this look, 0.269 with
       it, against 0.274 for full-frame.

    4. **A budget** (`budget`, detector calls a frame). Every look is paid for from an account
       that gains `budget` a frame; there is no look without a whole call in it, so a run's
       calls a frame stay at the budget on any footage and grid (the floor's looks and the tile
       looks at a cut are paid for too: at a cut every tile falls due at once, and they come in
       turn). A paid look goes to the tile longest overdue (unvisited for the gap, by default
       `BUDGET_SLACK` times the n/budget frames of round-robin at that budget), else where the
       policy asks; when the account holds `BURST` calls and the policy asks for nothing, it
       goes to the policy's `best` tile, or without one to the tile looked at least recently.
       Frames the policy was not made for (1.) get round-robin at the budget's interval. A
       policy that sees nothing thus becomes round-robin at the budget, one call held back; one
       that looks where things are spends its calls there, in its own time. The account starts
       with one call: the first frame, where nothing is tracked yet, gets the tile look it pays
       for and a look at the whole frame, downsampled, which it owes (the account is a call
       short until it has earned it back). N frames make at most max(2, 1 + budget x (N - 1))
       calls: past the first frame's two, never more than round-robin at the budget
       (ceil(budget x N)). Started full, the account lets a run spend one call more
       (0.053-0.055 calls a frame at 0.05 over 200-300 frames) for AP@0.5 as high on average:
       scout's on the validation sequences, pooled at 0.05, 0.1 and 0.25, is 0.342, 0.453 and
       0.621 starting with one call, 0.336, 0.470 and 0.611 starting full. There (started full)
       a whole look at the first frame raised AP@0.5 (pooled) by 0.034, 0.041 and 0.001 for
       scout and by 0.050, 0.019 and 0.015 for round-robin, against a second tile look. The
       frame after a cut is also looked at whole, one call outside the budget: a scene's tiles
       take n / budget frames to come round, and on footage that is all cuts (a folder of
       unrelated stills) they never would; the whole look shows each scene's larger vehicles at
       once, as `full-frame` does (HIT-UAV's validation stills: README, "Budgets"). The learned
       policy is not told of either: at a third of the tile's resolution or less, the ground is
       not seen as a tile look sees it. On a grid of one tile that tile is the whole frame, so
       the whole look is the tile's. On two tiles (720p, 1024x540: 1x2) a frame whose paid look
       took one tile spends its extra call on the other: the same two calls then see all of the
       frame at the tiles' resolution, not half of it twice as coarse. Measured (AP@0.5, the
       default at 0.25): on six 20-frame 720p validation scenes +0.017 on average (+0.045 to
       -0.011); on KIT MunichStreet02 (1284x377, 20 frames, held out) 0.771 against 0.654 with
       the whole look, round-robin:4 0.675.
    5. **Short turns** (`short_turn`, frames). Where round-robin at the budget comes back to
       every tile within `short_turn` frames (`SHORT_TURN` by default: 0.25 on 1080p's 2x3 is
       24), the floor asks round-robin (`LeastRecent`) in the learned policy's place, under the
       same budget, cuts and first look: there a tile is seen so often that the policy's picks
       gain less than its waits lose (measured: `SHORT_TURN`). The policy is not run at all.

    The learned policy's own attributes (model path, grid, observation size) read through.
    """

    def __init__(self, inner: Policy, gap: int | None, tile: tuple[int, int] = DETECTOR_INPUT,
                 budget: float | None = None, short_turn: float = 0) -> None:
        self.inner, self.gap, self.name, self.tile = inner, gap, inner.name, tile
        self.budget, self.short_turn = budget, short_turn
        self.asked: Policy = inner  # the policy the floor asks each frame (5.)
        self.schedule: Policy | None = None  # the fixed schedule in its place (1.)
        self.needs_observation, self.uses_tiles = inner.needs_observation, inner.uses_tiles
        self.reads_tracker = inner.reads_tracker

    def __getattr__(self, name: str) -> object:
        if name == "inner":  # not set yet: no recursion
            raise AttributeError(name)
        return getattr(self.inner, name)

    def misfit(self, grid: TileGrid) -> str | None:
        """Why the learned policy does not suit frames of this grid, or None (always None for
        one that pools its cell map over any grid: it runs on the auto grid's native tiles)."""
        if getattr(self.inner, "any_grid", False):
            return None
        tw, th = grid.tile_size
        side = max(self.tile)
        if max(tw, th) < 0.8 * side:
            return f"its {grid.rows}x{grid.cols} tiles would be {tw}x{th}, upscaled {side / max(tw, th):.1f}x into the detector"
        ow, oh = getattr(self.inner, "obs_size", (grid.width, grid.height))
        box = Letterbox.fit(grid.width, grid.height, (ow, oh))
        filled = (ow - 2 * box.pad_x) * (oh - 2 * box.pad_y) / (ow * oh)
        if filled < 0.8:
            return f"{grid.width}x{grid.height} frames fill {filled:.0%} of its {ow}x{oh} observation"
        return None

    @property
    def fallback(self) -> Policy | None:
        """The fixed schedule running in the learned policy's place, if any (1. or 5.)."""
        if self.schedule is not None:
            return self.schedule
        return None if self.asked is self.inner else self.asked

    def fit(self, grid: TileGrid) -> TileGrid:
        reason = self.misfit(grid)
        self.asked, self.schedule = self.inner, None
        if reason is None:
            turn = len(grid) / self.budget if self.budget is not None else math.inf
            if turn <= self.short_turn:
                self.asked = LeastRecent()
                log.info(f"round-robin at {self.budget:g} calls a frame sees each of the {grid.rows}x{grid.cols} tiles "
                         f"every {turn:.0f} frames: round-robin in the {self.name} policy's place "
                         "(--max-look-gap runs it anyway)")
            return grid
        rows, cols = grid_for(grid.width, grid.height, self.tile)
        auto = TileGrid(grid.width, grid.height, rows, cols)
        self.schedule = RoundRobin(4 if self.budget is None else max(1, round(1 / self.budget)))
        log.warning(f"the {self.name} policy does not suit these frames ({reason}): "
                    f"{self.schedule.name} on a {rows}x{cols} grid instead")
        return auto

    def reset(self, grid: TileGrid) -> None:
        super().reset(grid)
        self.scene_look = False
        self.first_look = self.budget is not None  # the run's first frame is seen whole too (4.)
        self.needs_observation = self.asked.needs_observation and self.schedule is None
        self.reads_tracker = self.asked.reads_tracker and self.schedule is None
        if self.schedule is not None:
            self.schedule.reset(grid)
            return
        self.asked.reset(grid)
        n = len(grid)
        if self.budget is None:
            self.effective_gap = max(self.gap or LOOK_EVERY * n, n)
        else:  # gap 0: the budget alone, no tile's look forced (but the whole look at a cut)
            self.effective_gap = math.inf if self.gap == 0 else self.gap or math.ceil(BUDGET_SLACK * n / self.budget)
            # one call at the first frame, which also owes its whole look (4.): a run of N
            # frames makes at most max(2, 1 + budget x (N - 1)) calls
            self.account = 1.0 - self.budget
        # tile k is first due at frame k * gap / n (under a budget, tile 0 is the oldest)
        period = self.effective_gap if self.budget is None else n / self.budget
        self.last_look = np.array([k * period // n - period for k in range(n)])

    def new_scene(self) -> None:
        self.scene_look = True
        if self.schedule is None:
            self.asked.reset(self.grid)

    def plan(self, frame_index: int, observation: np.ndarray | None) -> Plan:
        everywhere, self.scene_look = self.scene_look, False
        first, self.first_look = self.first_look, False
        if self.schedule is not None:
            plan = self.schedule(frame_index, observation)
            return tuple(range(len(self.grid))) if everywhere else plan
        plan = self.asked(frame_index, observation)  # it sees the new scene's first frame too
        n = len(self.grid)
        first = first and n > 1  # on one tile that tile is the whole look
        if self.budget is not None and everywhere and n == 1:
            # the one tile is the whole frame: the cut's free look is the tile's (4.)
            self._earn()
            self.account = min(self.account, BURST)  # nothing spent: saved as any frame's
            plan, everywhere = (0,), False
        elif self.budget is not None:
            plan = self._paid(frame_index, plan, everywhere)
            if first:  # the first frame's whole look, owed: the account goes a call short (4.)
                self.account -= 1.0
        elif everywhere:
            # every tile seen; their clocks staggered again, tile k due (k + 1) * gap / n frames
            # on, so that a policy that never zooms goes on as round-robin, each tile within the
            # gap (all clocks at this frame would bunch the looks a gap later, and the floor's
            # one look a frame would keep the last tiles waiting longer than the gap)
            plan = tuple(range(n))
        else:
            stale = frame_index - self.last_look
            oldest = int(np.argmax(stale))
            if stale[oldest] >= self.effective_gap and oldest not in plan:
                plan = (*plan, oldest)
        whole = False
        if self.budget is not None and (everywhere or first):
            # the first frame's and a cut's extra call (4.): the whole frame, downsampled; where
            # the frame's look left one tile, that tile, the same call at full resolution. On
            # one tile (no `first`, no `everywhere` left) that tile was the whole look
            left = [k for k in range(n) if k not in plan]
            whole = len(left) != 1
            plan = plan if whole else (*plan, *left)
        for k in plan:
            if k >= 0:
                self.last_look[k] = frame_index
        if everywhere and self.budget is None:
            self.last_look = frame_index + (np.arange(n) + 1) * self.effective_gap // n - self.effective_gap
        self.asked.looked(frame_index, plan)  # not told of a whole look (4.)
        return (FULL_FRAME, *plan) if whole else plan

    def _paid(self, frame_index: int, wanted: Plan, everywhere: bool) -> Plan:
        """This frame's look under the budget (see 4. above): at most one, paid for."""
        if everywhere and math.isfinite(self.effective_gap):  # every tile overdue, tile 0 the oldest
            self.last_look = frame_index - self.effective_gap - len(self.grid) + np.arange(len(self.grid))
        self._earn()  # never above BURST + budget: a full account is spent below
        if self.account < 1.0:
            return ()
        stale = frame_index - self.last_look
        oldest = int(np.argmax(stale))
        if stale[oldest] >= self.effective_gap:
            chosen = oldest
        elif wanted:
            chosen = wanted[0]
        elif self.account >= BURST:
            best = self.asked.best()
            chosen = oldest if best is None else best
        else:
            return ()
        self.account -= 1.0
        return (chosen,)

    def _earn(self) -> None:
        """A frame's budget into the account; rounded, so that 0.2 a frame makes a whole call in
        exactly 5 frames, not 6."""
        self.account = round(self.account + self.budget, 9)

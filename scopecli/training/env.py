"""ScopeNet's training environment (gymnasium API): annotated video seen as the policy sees it.

An episode plays every stage (a sequence, or with augmentation one of its four quadrants,
each downsampled to the observation size) in a fresh random order. On each frame the agent
skips (action 0) or zooms into tile k (action k); what a zoom catches and what stays
tracked is the ideal world's rule (`data.ideal.IdealTracker`, the same one `scope eval` scores
policies with): ground truth is the tracker here, the detector is no part of training.

Rewards (`reward`):
- "model-c" (the thesis's second function, default): skip +1 if every object in view is
  tracked, else -1; zoom: the number of objects it newly catches, or -zoom_cost (2) if none
  (a zoom onto an ignore region, which a real detector would answer, costs nothing).
- "thesis-1" (its first): zoom 2k - zoom_cost (1) for k new objects; skip 0.
The zoom cost is the knob between compute and recall. With `recall` (a detector's measured
recall by object size), zooms fail the way that detector does (`data.ideal.SizeRecall`).

`info` holds the true number of objects and of tracked objects in the returned observation
(the targets of ScopeNet's auxiliary heads), `untracked_tiles`: per tile, the untracked
objects a zoom there would catch, and `oracle`: the action of the greedy oracle (the tile
holding the most untracked objects, or skip when none), for imitation.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from scopecli.core.defaults import GRID
from scopecli.core.files import replacing
from scopecli.core.grid import TileGrid
from scopecli.core.truth import FrameTruth
from scopecli.data.datasets import Sequence
from scopecli.data.ideal import IdealTracker, SizeRecall, busiest_tile
from scopecli.policies import observation
from scopecli.training.hyperparameters import REWARDS


@dataclass
class Stage:
    """One playable clip: cached observations without marks (T, H, W, 3) and its truth."""

    name: str
    frames: np.ndarray
    truth: list[FrameTruth]
    grid: TileGrid
    letterbox: observation.Letterbox


def build_stages(seqs: list[Sequence], obs_size: tuple[int, int], rows: int = GRID[0], cols: int = GRID[1], overlap: float = 0.0,
                 quadrants: bool = True, cache: Path | None = None) -> list[Stage]:
    """Decode every frame once and downsample it (and its quadrants) to the observation size.

    With `cache`, the arrays are saved there (`<stage>.npy`) and memory-mapped, so parallel
    environment processes share one copy through the page cache, and a rerun skips decoding.
    """
    stages = []
    for seq in seqs:
        w, h = seq.frames.width, seq.frames.height
        views = [("", (0, 0, w, h))]
        if quadrants:
            hw, hh = w // 2, h // 2
            views += [(f"-q{i}", r) for i, r in enumerate([(0, 0, hw, hh), (hw, 0, w, hh), (0, hh, hw, h), (hw, hh, w, h)])]
        paths = {suffix: cache / f"{seq.name}{suffix}-{obs_size[0]}x{obs_size[1]}.npy" if cache else None for suffix, _ in views}
        arrays = {s: np.load(p, mmap_mode="r") for s, p in paths.items() if p is not None and p.exists()}
        if len(arrays) < len(views):
            buffers = {s: np.zeros((len(seq.truth), obs_size[1], obs_size[0], 3), np.uint8) for s, _ in views}
            for i, frame in enumerate(seq.frames):
                for suffix, (x0, y0, x1, y1) in views:
                    buffers[suffix][i] = observation.downsample(frame[y0:y1, x0:x1], obs_size)[0]
            for suffix, path in paths.items():
                if path is not None:
                    path.parent.mkdir(parents=True, exist_ok=True)
                    with replacing(path) as tmp:
                        np.save(tmp, buffers[suffix])
                    buffers[suffix] = np.load(path, mmap_mode="r")
            arrays = buffers
        for suffix, rect in views:
            vw, vh = rect[2] - rect[0], rect[3] - rect[1]
            truth = seq.truth if suffix == "" else [t.crop(rect) for t in seq.truth]
            stages.append(Stage(seq.name + suffix, arrays[suffix], truth, TileGrid(vw, vh, rows, cols, overlap),
                                observation.Letterbox.fit(vw, vh, obs_size)))
    return stages


class ScopeEnv(gym.Env):
    """Skip or zoom, frame by frame, over shuffled stages; ideal (ground-truth) tracking."""

    metadata = {"render_modes": []}

    def __init__(self, stages: list[Stage], reward: str = "model-c", zoom_cost: float | None = None,
                 containment: float = 0.5, recall: SizeRecall | None = None) -> None:
        if reward not in REWARDS:
            raise ValueError(f"unknown reward {reward!r}; choose one of {', '.join(REWARDS)}")
        self.stages, self.reward_name = stages, reward
        self.zoom_cost = REWARDS[reward] if zoom_cost is None else zoom_cost
        self.world, self.recall = IdealTracker(containment), recall
        h, w = stages[0].frames.shape[1:3]
        self.observation_space = spaces.Box(0, 255, (h, w, 3), np.uint8)
        self.action_space = spaces.Discrete(1 + len(stages[0].grid))

    def _observe(self) -> tuple[np.ndarray, dict[str, int]]:
        stage, t = self.stages[self.order[self.stage]], self.frame
        w = self.world
        w.see(stage.truth[t])
        obs = observation.draw_marks(np.array(stage.frames[t]), w.marks, stage.letterbox)
        best = busiest_tile(w.untracked, stage.grid.tiles, w.containment)
        return obs, {"objects": len(w.truth.ids), "tracked": int(w.held.sum()), "oracle": 0 if best is None else 1 + best,
                     "stage": stage.name, "untracked_tiles": w.counts(stage.grid.tiles).astype(np.float32)}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.order = self.np_random.permutation(len(self.stages))
        self.stage, self.frame = 0, 0
        self.world.reset()
        return self._observe()

    def step(self, action: int):
        stage = self.stages[self.order[self.stage]]
        if action == 0:
            reward = (1.0 if self.world.all_tracked else -1.0) if self.reward_name == "model-c" else 0.0
        else:
            rect = stage.grid.tiles[action - 1]
            zoom = self.world.zoom(rect, self.recall and self.recall.finds(rect, self.np_random))
            if self.reward_name == "model-c":
                reward = float(zoom.new) if zoom.new else -self.zoom_cost if zoom.missed else 0.0
            else:  # an ignore region answered: no catch, no cost
                reward = 2.0 * zoom.new - self.zoom_cost if zoom.new or zoom.missed else 0.0
        self.frame += 1
        terminated = False
        if self.frame == len(stage.truth):
            self.stage, self.frame = self.stage + 1, 0
            self.world.reset()
            terminated = self.stage == len(self.stages)
        if terminated:
            obs = np.zeros(self.observation_space.shape, np.uint8)
            return obs, reward, True, False, {"objects": 0, "tracked": 0, "oracle": 0, "stage": "",
                                              "untracked_tiles": np.zeros(len(stage.grid), np.float32)}
        obs, info = self._observe()
        return obs, reward, False, False, info

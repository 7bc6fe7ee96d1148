"""The ideal detector: the ground truth inside each crop, for measuring a policy alone."""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np

from scopecli.core.detections import Detections
from scopecli.core.grid import FULL_FRAME, TileGrid, region
from scopecli.core.truth import FrameTruth


class LastPlan(Protocol):
    """Where the detector is being sent: the frame and plan a policy last made on its grid
    (`policies.base.Recording`)."""

    index: int
    last: tuple[int, ...]
    grid: TileGrid


class IdealDetector:
    """Answers each crop with the true boxes inside it (containment >= 0.5, clipped to it), and
    with the ignore regions inside it: a real detector finds the vehicles there too, and the
    tracker then carries them (marked, unscored), as in the ideal world (`data.ideal`).

    With `cost`, a real detector also runs on every crop, its answer discarded: the compute of
    that detector with a perfect answer, for speed measurements at a known object count. With
    `recall` (a `data.ideal.SizeRecall`), each true box is found only with a real detector's
    recall at its size: zooms fail as they would with that detector.

    With `whole_frame=False` a whole-frame look (`FULL_FRAME`) finds nothing: what a budget
    comparison and scout's training measure, where the whole looks are the floor's (a budget's
    first frame, cuts), the same for every policy. The frame shrunk to the detector's input
    shows vehicles at a third of their tile size or less, below the sizes any measured recall
    covers; answered with every true box, it would track the whole scene at the first frame
    for every policy alike and hide what the policy's own looks do.
    """

    def __init__(self, truth: list[FrameTruth], policy: LastPlan, cost: Callable | None = None,
                 recall=None, seed: int = 0, whole_frame: bool = True) -> None:
        self.truth, self.policy, self.cost, self.recall = truth, policy, cost, recall
        self.whole_frame = whole_frame
        self.rng = np.random.default_rng(seed)

    def __call__(self, crops: list[np.ndarray]) -> list[Detections]:
        if self.cost is not None:
            self.cost(crops)
        t = self.truth[self.policy.index]
        out = []
        for k in self.policy.last:
            if k == FULL_FRAME and not self.whole_frame:
                out.append(Detections.empty())
                continue
            rect = region(self.policy.grid, k)
            f = t.crop(rect)
            if self.recall is not None:
                f = f[self.recall.finds(rect, self.rng)(f.xyxy)]
            out.append(Detections(np.concatenate([f.xyxy, f.ignore]), np.ones(len(f.xyxy) + len(f.ignore)),
                                  np.zeros(len(f.xyxy) + len(f.ignore))))
        return out

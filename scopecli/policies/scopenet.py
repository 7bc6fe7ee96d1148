"""ScopeNet as a policy: an ONNX actor-critic with LSTM state (interface: docs/scopenet-onnx.md)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from scopecli.core.defaults import GRID_TEXT, OBS_SIZE_TEXT
from scopecli.core.errors import ScopeError
from scopecli.core.grid import TileGrid, parse_grid, parse_size
from scopecli.core.shipped import POLICY, shipped_if_any
from scopecli.detectors.session import open_session
from scopecli.policies.base import SKIP, Plan, Policy
from scopecli.policies.observation import CELL, Letterbox, cell_span

INTERFACE = "scopenet/1"


def shipped_policy() -> Path | None:
    return shipped_if_any(POLICY)


SKIP_THRESHOLD = 0.5  # the default of `decide`, and of `scopenet:P`
# The policy runs on every frame, on the main thread. Beside a video being encoded, the decode
# and writer threads keep the other cores busy: a pool of its own would only wait for them.
# Measured on 2 cores (1080p, 100 vehicles): 1 thread 44 fps, 2 threads 39-42
# (benchmarks/bench_detect.py). Without a video the writer thread idles, and 2 threads pay:
# `scope detect --no-video` 31.8 fps against 29.9, every one of 4 interleaved pairs faster.
POLICY_THREADS = 1
POLICY_THREADS_NO_VIDEO = 2  # more were not measured


def policy_threads(video: bool) -> int:
    """The policy's onnxruntime threads where none are asked for: one beside a video encoding."""
    return POLICY_THREADS if video else min(POLICY_THREADS_NO_VIDEO, os.cpu_count() or 1)


def decide(logits: np.ndarray, threshold: float = SKIP_THRESHOLD) -> Plan:
    """Skip when the policy gives skipping at least `threshold` of its probability, else the
    most probable tile. A plain argmax over all actions under-zooms: when the policy is sure
    a zoom is due but unsure where, the tiles split the zoom probability and skip wins. The
    threshold is the run-time compute knob: above 0.5 the policy looks unless it is surer
    that nothing is due, below it looks only when it is surer that something is."""
    p = np.exp(logits - logits.max())
    p /= p.sum()
    return SKIP if p[0] >= threshold else (int(np.argmax(p[1:])),)


class ScopeNetPolicy(Policy):
    """Greedy actions of a trained ScopeNet (see `decide`); LSTM state carried across frames.

    On the grid it was trained for, over frames of its observation's aspect, its own tile
    choice. A model that also outputs its per-cell map (`cells`, model D) runs on any grid and
    aspect: when it zooms, it takes the run's tile holding its best cell (the map pooled over
    each tile's cells in the letterboxed observation, the same max-over-cells rule its own
    tile logits are), so the tiles are the run's native ones, not upscaled fixed regions.
    """

    name = "scopenet"
    needs_observation = True

    def __init__(self, path: str | Path, providers: list[str] | None = None, threshold: float = SKIP_THRESHOLD,
                 threads: int = 0) -> None:
        path = Path(path)
        self.threshold = threshold
        if threshold != SKIP_THRESHOLD:
            self.name = f"scopenet:{threshold:g}"
        self.session = open_session(path, providers, threads or POLICY_THREADS, "policy")
        meta = self.session.get_modelmeta().custom_metadata_map
        names = {i.name: i for i in self.session.get_inputs()}
        outputs = [o.name for o in self.session.get_outputs()]
        missing = [n for n in ("observation", "h0", "c0") if n not in names]
        missing += [n for n in ("logits", "value", "h1", "c1") if n not in outputs]
        if meta.get("scope.interface") != INTERFACE or missing:
            raise ScopeError(
                f"{path}: not a ScopeNet policy (needs metadata scope.interface={INTERFACE} "
                f"and tensors observation, h0, c0 -> logits, value, h1, c1; missing {', '.join(missing) or 'metadata'})"
            )
        try:
            self.rows, self.cols = parse_grid(meta.get("scope.grid", GRID_TEXT))
            self.overlap = float(meta.get("scope.overlap", "0"))
            self.obs_size = parse_size(meta.get("scope.observation", OBS_SIZE_TEXT))
        except ValueError as exc:
            raise ScopeError(f"{path}: bad ScopeNet metadata ({exc})") from None
        self.state_shape = [1, 1, int(names["h0"].shape[2])]
        self.path = path
        self.any_grid = "cells" in outputs

    def reset(self, grid: TileGrid) -> None:
        box = Letterbox.fit(grid.width, grid.height, self.obs_size)
        # its own grid, over frames that fill its observation: its own tile choice
        native = (grid.rows, grid.cols) == (self.rows, self.cols) and box.pad_x <= CELL and box.pad_y <= CELL
        if not native and not self.any_grid:
            raise ScopeError(f"{self.path}: trained for a {self.rows}x{self.cols} grid, run with {grid.rows}x{grid.cols}")
        super().reset(grid)
        self.regions = None if native else [
            cell_span((*box.points(np.array(t[:2], np.float32)), *box.points(np.array(t[2:], np.float32)))) for t in grid.tiles]
        self.h = np.zeros(self.state_shape, dtype=np.float32)
        self.c = np.zeros(self.state_shape, dtype=np.float32)

    def plan(self, frame_index: int, observation: np.ndarray | None) -> Plan:
        x = observation.transpose(2, 0, 1)[None].astype(np.float32) / 255.0
        wanted = ["logits", "h1", "c1", *(["cells"] if self.regions is not None else [])]
        logits, self.h, self.c, *cells = self.session.run(wanted, {"observation": x, "h0": self.h, "c0": self.c})
        plan = decide(logits[0], self.threshold)
        if plan and cells:
            plan = (int(np.argmax([cells[0][0, y0:y1, x0:x1].max() for y0, y1, x0, x1 in self.regions])),)
        return plan

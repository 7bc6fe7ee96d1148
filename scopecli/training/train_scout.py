"""`scope train --target scout`: the scout policy's network, by imitation of the ground truth,
read top to bottom.

1. Every training sequence runs through the real pipeline and the real tracker, zooms
   answered by the ground truth inside them at the shipped detector's recall by size
   (`--zoom-recall`), or by a real detector on the frames (`--zoom-detector`, `RealZooms`),
   under each budget of `--budgets`. On every frame the scout's features of every tile
   (`policies.scout.TileFeatures`) are recorded beside the target: how many true vehicles
   in that tile no track covers (IoU < 0.5), the number a look there would catch; with a
   real detector, those of them its boxes there on that frame find, one a box. The first
   round acts at random under the budget; each later round acts with the network the round
   before fitted, so the states it learns from are the states it causes (DAgger).
2. After each round the network is fitted on all the rounds' records (Adam, squared error on
   log(1 + count)), `--members` times from other seeds, the fits averaged into one network.
3. Each round's network is scored on the `--val` sequences: the share of true object-frames
   tracked (IoU >= 0.5) at each budget, against round-robin at the same budget. The round
   with the largest mean gain, and the look threshold that serves it best, are written as
   `scout.json`; `metrics.csv` holds every round.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch
from scipy.linalg import block_diag
from tqdm import tqdm

from scopecli import pipeline
from scopecli.core import boxes
from scopecli.core.detections import Detections
from scopecli.core.errors import ScopeError
from scopecli.core.grid import FULL_FRAME, TileGrid, region
from scopecli.core.shipped import shipped_model
from scopecli.data.datasets import open_dataset
from scopecli.data.ideal import tile_counts
from scopecli.detectors.ideal import IdealDetector, LastPlan
from scopecli.detectors.onnx import OnnxDetector
from scopecli.evaluate.metrics import covered, discovery
from scopecli.policies.base import Policy, Recording
from scopecli.policies.floor import Floor
from scopecli.policies.observation import Glance
from scopecli.policies.registry import make_policy
from scopecli.policies.scout import FEATURES, ScoutModel, ScoutPolicy, TileFeatures
from scopecli.sources.frames import read_image
from scopecli.tracking.motion import FlowMotion
from scopecli.tracking.tracker import Tracker
from scopecli.training.hyperparameters import ScoutConfig
from scopecli.training.train_policy import zoom_recall

THRESHOLDS = (0.5, 1.0, 2.0, float("inf"))  # look thresholds tried on --val (inf: only the floor's looks)


class RealZooms:
    """A real detector's boxes (frame px) on the tiles of one sequence's frames, each tile of
    each frame computed the first time a run or a target asks and then kept: the rounds and
    budgets look at the same tiles of the same frames again and again. Zooms simulated from
    the labels at the detector's recall by size fail independently, look after look; a real
    detector misses the same hard vehicle on every look and finds things that are not there,
    as it will in `scope detect`."""

    def __init__(self, detector: OnnxDetector, files: list[Path]) -> None:
        self.detector, self.files = detector, files
        self.found: dict[tuple[int, int], Detections] = {}

    def tiles(self, index: int, grid: TileGrid, ks: list[int], crops: list[np.ndarray] | None = None) -> list[Detections]:
        """The detector's boxes on these tiles of frame `index`, in frame px; `crops` (of
        these tiles), where the caller has them, save reading the frame again."""
        missing = [j for j, k in enumerate(ks) if (index, k) not in self.found]
        if missing:
            if crops is None:
                image = read_image(self.files[index])
                crops = [image[y0:y1, x0:x1] for x0, y0, x1, y1 in (region(grid, k) for k in ks)]
            for j, found in zip(missing, self.detector([crops[j] for j in missing])):
                x0, y0, _, _ = region(grid, ks[j])
                self.found[index, ks[j]] = found.shifted(x0, y0)
        return [self.found[index, k] for k in ks]

    def answering(self, policy: LastPlan):
        """The pipeline's detector: the boxes of the tiles `policy` planned, in crop px; a
        whole-frame look finds nothing, as `IdealDetector(whole_frame=False)` and for the
        same reason."""
        def detect(crops: list[np.ndarray]) -> list[Detections]:
            out = []
            for k, crop in zip(policy.last, crops):
                if k == FULL_FRAME:
                    out.append(Detections.empty())
                else:
                    x0, y0, _, _ = region(policy.grid, k)
                    out.append(self.tiles(policy.index, policy.grid, [k], [crop])[0].shifted(-x0, -y0))
            return out
        return detect


def real_zooms(choice: str, seqs: list) -> dict[Path, RealZooms]:
    """`--zoom-detector`: per sequence (its frames' folder: two folders of --data may hold
    sequences of one name), zooms that detector answers; none for zooms from the labels."""
    if not choice:
        return {}
    path = shipped_model(option="--zoom-detector") if choice == "shipped" else Path(choice)
    if not path.is_file():
        raise ScopeError(f"--zoom-detector {choice}: no such detector model (or 'shipped')")
    for seq in seqs:
        if not hasattr(seq.frames, "files"):
            raise ScopeError(f"--zoom-detector: {seq.name} is not a folder of frames, which its answers are cut from")
    detector = OnnxDetector(path)
    return {seq.frames.path: RealZooms(detector, seq.frames.files) for seq in seqs}


class Recorder(ScoutPolicy):
    """Acts as the scout acts (`ScoutPolicy.choose`, so that the states it records are the
    states the shipped policy meets), at random without a model or on `explore` of its
    frames, and records each frame's features and targets."""

    def __init__(self, truth: list, model: ScoutModel | None, rng: np.random.Generator, explore: float,
                 zooms: RealZooms | None = None) -> None:
        self.truth, self.rng, self.explore, self.zooms = truth, rng, explore, zooms
        self.path, self.model = None, model
        self.threshold = model.threshold if model is not None else np.inf
        self.features = TileFeatures()
        self.x: list[np.ndarray] = []
        self.y: list[np.ndarray] = []

    def plan(self, frame_index: int, glance: Glance) -> tuple[int, ...]:
        x = self.features(glance)
        t = self.truth[frame_index]
        untracked = ~covered(t, glance.tracker.tracks)
        self.x.append(x)
        if self.zooms is None:
            self.y.append(tile_counts(t.xyxy[untracked], self.grid.tiles, 0.5).astype(np.float32))
        else:
            found = self.zooms.tiles(frame_index, self.grid, list(range(len(self.grid))))
            # each box finds one vehicle (two parked side by side may both overlap it by 0.5)
            self.y.append(np.array([untracked[boxes.match(t.xyxy, f.xyxy, 0.5)[0]].sum() for f in found], np.float32))
        if self.model is None or self.rng.random() < self.explore:
            self.ranking = self.rng.random(len(x)).astype(np.float32)  # the floor's looks go anywhere
            return ()
        return self.choose(x)


def run(seq, policy: Policy, recall, seed: int, zooms: RealZooms | None = None) -> list:
    """One sequence through the real pipeline and tracker, zooms answered by the truth (or by
    `zooms`); the tracks of each frame."""
    recording = Recording(policy)
    detector = (zooms.answering(recording) if zooms is not None
                else IdealDetector(seq.truth, recording, recall=recall, seed=seed, whole_frame=False))
    return [r.tracks for r in pipeline.results(seq.frames, seq.name, recording, detector, Tracker(FlowMotion()),
                                               pipeline.GridSpec())]


def fit(x: np.ndarray, y: np.ndarray, cfg: ScoutConfig, model_seed: int) -> ScoutModel:
    """`cfg.members` MLPs on standardised features, squared error on log(1 + untracked), each
    from its own seed, as one network that averages them (`average`), so that no seed is
    chosen on the validation set. Measured there (`weights_export/scout.sh`'s sequences), the
    recipe gains 0.061 over round-robin with one fit a round and 0.065 with five; held out, the
    two are level (README, "Train a policy")."""
    mean, std = x.mean(0), x.std(0) + 1e-3
    xt = torch.from_numpy((x - mean) / std).float()
    yt = torch.from_numpy(np.log1p(y)).float()[:, None]
    members = [_fit_one(xt, yt, cfg, model_seed + 1000 * m) for m in range(cfg.members)]
    return ScoutModel(mean.astype(np.float32), std.astype(np.float32), average(members), 1.0)


def _fit_one(xt: torch.Tensor, yt: torch.Tensor, cfg: ScoutConfig, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """One MLP's layers, as (weights in x out, bias)."""
    torch.manual_seed(seed)
    sizes = [len(FEATURES), *[cfg.hidden] * cfg.layers, 1]
    layers = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [torch.nn.Linear(a, b), torch.nn.ReLU()]
    net = torch.nn.Sequential(*layers[:-1])
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    rng = np.random.default_rng(seed)
    for _ in range(cfg.epochs):
        for batch in np.array_split(rng.permutation(len(xt)), max(1, len(xt) // cfg.batch)):
            loss = torch.nn.functional.mse_loss(net(xt[batch]), yt[batch])
            opt.zero_grad()
            loss.backward()
            opt.step()
    return [(m.weight.detach().numpy().T.copy(), m.bias.detach().numpy().copy())
            for m in net if isinstance(m, torch.nn.Linear)]


def average(members: list[list[tuple[np.ndarray, np.ndarray]]]) -> list[tuple[np.ndarray, np.ndarray]]:
    """The layers of one MLP whose output is the mean of the members' outputs (before the
    scout's final clip and expm1): the first layers side by side on the one input, the hidden
    ones block-diagonal, the last ones stacked and divided by their number. The scout's file
    and its numpy forward pass stay as they are."""
    depth = len(members[0])
    out = []
    for i, layer in enumerate(zip(*members)):
        weights, biases = [w for w, _ in layer], [b for _, b in layer]
        if i == depth - 1:  # the output: the mean (without hidden layers, of linear maps of the one input)
            w = np.mean(weights, 0) if depth == 1 else np.concatenate(weights, 0) / len(members)
            out.append((w, np.mean(biases, 0)))
        else:
            out.append((np.concatenate(weights, 1) if i == 0 else block_diag(*weights), np.concatenate(biases)))
    return [(w.astype(np.float32), b.astype(np.float32)) for w, b in out]


def validate(val: list, model: ScoutModel | None, cfg: ScoutConfig, recall, threshold: float | None = None,
             zooms: dict[Path, RealZooms] | None = None) -> dict[float, float]:
    """Per budget, the share of true object-frames tracked on the --val sequences (pooled):
    the scout with `model` (itself at short turns too: no round-robin in its place, the floor's
    `short_turn` left at 0), or round-robin at that budget without one."""
    out = {}
    for budget in cfg.budget_list():
        truth, tracks = [], []
        for k, seq in enumerate(val):
            if model is None:
                policy = make_policy("round-robin", budget=budget)
            else:
                policy = Floor(ScoutPolicy(model, threshold), None, budget=budget)
            truth.append(seq.truth)
            tracks.append(run(seq, policy, recall, cfg.seed + k, (zooms or {}).get(seq.frames.path)))
        out[budget] = discovery(truth, tracks)["tracked"]
    return out


def train(cfg: ScoutConfig, quiet: bool = False) -> Path:
    start = time.perf_counter()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    cats = [c for c in cfg.categories.split(",") if c] or None
    seqs = [s.select(cats) for d in cfg.data for s in open_dataset(d)]
    val = [s.select(cats) for d in cfg.val for s in open_dataset(d)]
    if not val:
        raise ScopeError("--target scout needs --val sequences to choose its round and threshold on")
    budgets = cfg.budget_list()
    zooms = real_zooms(cfg.zoom_detector, seqs + val)
    recall = None if zooms else zoom_recall(cfg.zoom_recall, seqs)
    out = Path(cfg.output)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=1) + "\n")
    rng = np.random.default_rng(cfg.seed)
    baseline = validate(val, None, cfg, recall, zooms=zooms)
    xs, ys, rows, model, best = [], [], [], None, None
    bar = tqdm(total=cfg.rounds * len(seqs) * len(budgets), disable=quiet, desc="scout", unit="run")
    for round_ in range(cfg.rounds):
        for k, seq in enumerate(seqs):
            for budget in budgets:
                recorder = Recorder(seq.truth, model, rng, cfg.explore, zooms.get(seq.frames.path))
                run(seq, Floor(recorder, None, budget=budget), recall, cfg.seed + 1000 * round_ + k, recorder.zooms)
                xs += recorder.x
                ys += recorder.y
                bar.update()
        x, y = np.concatenate(xs), np.concatenate(ys)
        model = fit(x, y, cfg, cfg.seed + round_)
        score = validate(val, model, cfg, recall, zooms=zooms)
        gain = float(np.mean([score[b] - baseline[b] for b in budgets]))
        rows.append({"round": round_, "samples": len(x), "gain": round(gain, 4),
                     **{f"tracked@{b:g}": round(score[b], 4) for b in budgets},
                     **{f"round_robin@{b:g}": round(baseline[b], 4) for b in budgets}})
        (out / f"round-{round_}.json").write_text(model.to_json())
        with open(out / "metrics.csv", "w", newline="") as f:  # after every round: a long run shows where it is
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        if best is None or gain > best[0]:
            best = (gain, model, round_)
        bar.set_postfix(gain=f"{gain:+.3f}")
    bar.close()
    gain, model, round_ = best
    tried = {}
    for threshold in THRESHOLDS:  # the look threshold, on the chosen round's network
        score = validate(val, model, cfg, recall, threshold, zooms) if threshold != model.threshold else None
        tried[threshold] = gain if score is None else float(np.mean([score[b] - baseline[b] for b in budgets]))
    threshold = max(tried, key=tried.get)
    model.threshold = threshold if np.isfinite(threshold) else 1e9
    model.meta = {"round": round_, "gain": round(tried[threshold], 4), "thresholds": {f"{t:g}": round(g, 4) for t, g in
                  tried.items()}, "samples": int(len(np.concatenate(ys))), "wall_s": round(time.perf_counter() - start, 1),
                  "budgets": list(budgets), "data": [s.name for s in seqs], "val": [s.name for s in val]}
    path = out / "scout.json"
    path.write_text(model.to_json())
    return path

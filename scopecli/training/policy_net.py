"""ScopeNet in torch (training only; `scope detect` runs the exported ONNX).

Model C of the thesis (default): seven convolutions (5x5/32 stride 4, then 3x3 stride 2 with
64, 128, 128, 256, 256, 512 filters), a fully connected layer, an LSTM of 512 units, policy and
value heads, and two regression heads (objects in view, tracked objects). Model A: a wider
backbone, no auxiliary heads. Model B: a ResNet-18-style backbone, the object-count head only.

Model D (the shipped policy's): the thesis's convolutions see the 640x360 view through stride
4 at once, and trained on reward alone they barely learn to tell a marked vehicle from an
unmarked one (a vehicle is 10-20 px wide there). D splits the question in two. Where are
vehicles: the trunk and class scores of the vehicle detector (`detector_net.VehicleNet`, loaded with
`--trunk` and frozen: trained on far more varied imagery, it still finds vehicles in scenes the
policy never saw, where a trunk fine-tuned on a few training scenes learns their backgrounds).
Which carry a mark: a fixed filter for the mark colour, per cell and its neighbours. A small
head over both scores every stride-8 cell for "an untracked object's centre is here"; each
tile's logit is its best cell. The recurrent core gets, per tile, the max- and mean-pooled detector
features and the tile logit; the tile logits also go straight to the policy and value heads.
Then C's core: FC, LSTM, heads.

Every variant splits into `perceive` (pixels -> per-frame features and per-tile "untracked
object here" logits; what the perception warm start trains) and `act` (the recurrent core and
heads; all A2C trains with --freeze-perception).
Input: BGR observations / 255, channels first, as in docs/scopenet-onnx.md.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from scopecli.core.grid import TileGrid
from scopecli.policies.observation import cell_span
from scopecli.training.detector_net import STRIDE, VehicleNet
from scopecli.training.hyperparameters import MODELS


def _conv(cin: int, cout: int, k: int, s: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, s, k // 2), nn.ReLU(inplace=True))


class _Residual(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.body = nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
                                  nn.Conv2d(cout, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout))
        self.skip = nn.Identity() if stride == 1 and cin == cout else nn.Sequential(
            nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.body(x) + self.skip(x))


def backbone(variant: str) -> nn.Module:
    if variant == "C":
        widths = [64, 128, 128, 256, 256, 512]
        return nn.Sequential(_conv(3, 32, 5, 4), *[_conv(a, b, 3, 2) for a, b in zip([32, *widths[:-1]], widths)])
    if variant == "A":
        widths = [96, 192, 192, 384, 384, 512]
        return nn.Sequential(_conv(3, 48, 5, 4), *[_conv(a, b, 3, 2) for a, b in zip([48, *widths[:-1]], widths)])
    if variant == "B":
        stages = [(64, 64, 1), (64, 64, 1), (64, 128, 2), (128, 128, 1), (128, 256, 2), (256, 256, 1), (256, 512, 2),
                  (512, 512, 1)]
        return nn.Sequential(nn.Conv2d(3, 64, 7, 4, 3, bias=False), nn.BatchNorm2d(64), nn.ReLU(inplace=True),
                             nn.MaxPool2d(3, 2, 1), *[_Residual(a, b, s) for a, b, s in stages])
    raise ValueError(f"unknown model {variant!r}; choose one of {', '.join(MODELS)}")


class ScopeNet(nn.Module):
    def __init__(self, actions: int, obs_size: tuple[int, int], variant: str = "C", hidden: int | None = None,
                 grid: tuple[int, int, float] = (2, 3, 0.0)) -> None:
        super().__init__()
        if variant not in MODELS:
            raise ValueError(f"unknown model {variant!r}; choose one of {', '.join(MODELS)}")
        self.variant = variant
        self.hidden = hidden or (256 if variant == "D" else 512)
        tiles = actions - 1
        if variant == "D":
            self.trunk = VehicleNet()
            self.trunk.requires_grad_(False)
            width, classes = self.trunk.lat8.out_channels, len(self.trunk.classes)
            self.cells = nn.Sequential(nn.Conv2d(width + classes + len(MARK_REACH), 32, 3, padding=1), nn.ReLU(inplace=True),
                                       nn.Conv2d(32, 32, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(32, 1, 1))
            nn.init.constant_(self.cells[-1].bias, -4.6)  # start at p = 0.01: most cells hold no centre
            self.regions = _cell_regions(obs_size, grid)
            assert len(self.regions) == tiles, "the grid must have one tile per zoom action"
            flat = tiles * (2 * self.trunk.lat8.out_channels + 1)
            self.direct = tiles  # tile logits that also go straight to the heads
        else:
            self.features = backbone(variant)
            with torch.no_grad():
                flat = self.features(torch.zeros(1, 3, obs_size[1], obs_size[0])).numel()
            self.direct = 0
            # Training only (not exported): per tile, does it hold an object not yet tracked? A
            # dense, per-frame target that teaches the convolutions to find unmarked vehicles,
            # which the sparse reward (or a 90%-skip imitation label) alone teaches slowly.
            self.tiles = nn.Linear(512, tiles)
        self.fc = nn.Sequential(nn.Flatten(), nn.Linear(flat, 512 if variant != "D" else self.hidden), nn.ReLU(inplace=True))
        self.lstm = nn.LSTM(self.fc[1].out_features, self.hidden)
        self.policy = nn.Linear(self.hidden + self.direct, actions)
        self.value = nn.Linear(self.hidden + self.direct, 1)
        self.n_aux = {"A": 0, "B": 1, "C": 2, "D": 2}[variant]
        self.aux = nn.Linear(self.hidden, self.n_aux) if self.n_aux else None
        nn.init.orthogonal_(self.policy.weight, 0.01)
        nn.init.zeros_(self.policy.bias)
        if self.direct:
            # D starts as the greedy rule on its own tile scores: zoom k's logit is tile k's
            # "untracked object here" logit, skip's is 0, so it zooms into the likeliest tile
            # once the odds summed over tiles pass 1. RMSProp moves a weight by about lr per
            # update, far too slowly to discover this mapping from a 0.01-scale start; training
            # tunes it (where to draw the line for a zoom cost, what the LSTM remembers).
            with torch.no_grad():
                self.policy.weight[1:, self.hidden:] = torch.eye(tiles)

    def perception_modules(self) -> tuple[nn.Module, ...]:
        """What the tile logits depend on: the convolutions (and for A-C the FC layer)."""
        return (self.cells,) if self.variant == "D" else (self.features, self.fc, self.tiles)

    def train(self, mode: bool = True) -> ScopeNet:
        super().train(mode)
        if self.variant == "D":
            self.trunk.eval()  # the detector's batch-norm statistics, always
        return self

    def perception_parameters(self) -> list[nn.Parameter]:
        return [p for part in self.perception_modules() for p in part.parameters()]

    def perceive(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """obs (B, 3, H, W) BGR in 0..1 -> per-frame features for `act`, tile logits (B, tiles)."""
        return self.perceive_cells(obs)[:2]

    def perceive_cells(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """`perceive` plus, for D, the cell logits (B, H/8, W/8): "an untracked object's centre
        is in this cell". A tile's logit is the best of its cells, so a vehicle just across a
        tile's border (whose zoom would not catch it) does not light that tile up."""
        if self.variant != "D":
            x = self.fc(self.features(obs))
            return x, self.tiles(x), None
        fmap = self.trunk.features(obs[:, [2, 1, 0]])  # the detector reads RGB
        cells = self.cells(torch.cat([fmap, self.trunk.cls(fmap), mark_cells(obs)], 1))[:, 0]
        pooled, logits = [], []
        for y0, y1, x0, x1 in self.regions:  # static slices: the exported graph has no dynamic pooling
            f = fmap[:, :, y0:y1, x0:x1]
            pooled += [f.amax((2, 3)), f.mean((2, 3))]
            logits.append(cells[:, y0:y1, x0:x1].amax((1, 2)))
        tiles = torch.stack(logits, 1)
        return torch.cat([*pooled, tiles], 1), tiles, cells

    def act(self, x: torch.Tensor, tiles: torch.Tensor, h: torch.Tensor, c: torch.Tensor):
        """The recurrent core: features of one step -> logits, value, h, c, counts."""
        z = self.fc(x) if self.variant == "D" else x
        out, (h, c) = self.lstm(z[None], (h, c))
        out = out[0]
        counts = self.aux(out) if self.aux is not None else out[:, :0]
        head = torch.cat([out, tiles], 1) if self.direct else out
        return self.policy(head), self.value(head), h, c, counts

    def forward(self, obs: torch.Tensor, h: torch.Tensor, c: torch.Tensor):
        """One step: obs (B, 3, H, W) in 0..1, state (1, B, hidden) -> logits, value, h, c, counts."""
        return self.act(*self.perceive(obs), h, c)

    def initial_state(self, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
        z = torch.zeros(1, batch, self.hidden)
        return z, z.clone()

    def load_trunk(self, detector_state: dict) -> None:
        """Start model D's trunk from a `scope train --target detector` checkpoint."""
        self.trunk.load_state_dict(detector_state)


MARK_REACH = (1, 3, 5)  # cells around a mark that see it: the detector scores every cell of a long vehicle


def mark_cells(obs: torch.Tensor) -> torch.Tensor:
    """Where the marks are, per stride-8 cell (B, len(MARK_REACH), H/8, W/8): 1 where a cell
    (or a neighbour within the reach) holds a pixel of MARK_COLOR (magenta, BGR 255, 0, 255),
    else 0. A fixed filter, not a learned one: the marks are drawn by `observation`, always
    in that colour, after downsampling, so exactly; a learned branch spent its training on the
    vehicles instead. Only near-pure magenta passes (blue and red at least 0.9 above green)."""
    b, g, r = obs[:, 0], obs[:, 1], obs[:, 2]
    magenta = torch.relu(torch.minimum(b, r) - g - 0.9)[:, None] * 10
    here = nn.functional.max_pool2d(magenta, STRIDE, STRIDE, ceil_mode=True)
    return torch.cat([nn.functional.max_pool2d(here, k, 1, k // 2) for k in MARK_REACH], 1)


def _cell_regions(obs_size: tuple[int, int], grid: tuple[int, int, float]) -> list[tuple[int, int, int, int]]:
    """Each tile's cells on the stride-8 map (y0, y1, x0, x1): those whose centre is inside
    the tile. A small object is caught by a zoom (containment >= 0.5) about when its centre is
    inside, so this is the cell an object's centre marks. The tiles split the whole view, which
    is exact for footage of the observation's aspect ratio (16:9 at 640x360); on other frames
    `scope detect` pools the exported cell map over the run's own tiles instead."""
    w, h = obs_size
    rows, cols, overlap = grid
    return [cell_span(rect, STRIDE) for rect in TileGrid(w, h, rows, cols, overlap).tiles]


def centre_cells(centres: np.ndarray, obs_size: tuple[int, int]) -> np.ndarray:
    """The dense target of model D's cells: 1 where an untracked object's centre (observation
    pixels, (N, 2)) falls."""
    w, h = obs_size
    target = np.zeros((-(-h // STRIDE), -(-w // STRIDE)), np.float32)
    cells = np.floor(centres / STRIDE).astype(int)
    inside = (cells[:, 0] >= 0) & (cells[:, 0] < target.shape[1]) & (cells[:, 1] >= 0) & (cells[:, 1] < target.shape[0])
    target[cells[inside, 1], cells[inside, 0]] = 1.0
    return target


def focal_loss(logits: torch.Tensor, target: torch.Tensor, gamma: float = 2.0, alpha: float = 0.25) -> torch.Tensor:
    """Sigmoid focal loss summed over cells, per positive (RetinaNet): a few centres among
    thousands of background cells."""
    p = torch.sigmoid(logits)
    ce = nn.functional.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p_t = p * target + (1 - p) * (1 - target)
    weight = alpha * target + (1 - alpha) * (1 - target)
    return (weight * (1 - p_t) ** gamma * ce).sum() / target.sum().clamp(min=1.0)

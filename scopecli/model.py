"""ScopeNet in torch (training only; `scope detect` runs the exported ONNX).

Model C of the thesis (default): seven convolutions (5x5/32 stride 4, then 3x3 stride 2 with
64, 128, 128, 256, 256, 512 filters), a fully connected layer, an LSTM of 512 units, policy and
value heads, and two regression heads (objects in view, tracked objects). Model A: a wider
backbone, no auxiliary heads. Model B: a ResNet-18-style backbone, the object-count head only.
Input: BGR observations / 255, channels first, as in docs/scopenet-onnx.md.
"""

from __future__ import annotations

import torch
from torch import nn

MODELS = ("A", "B", "C")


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
    def __init__(self, actions: int, obs_size: tuple[int, int], variant: str = "C", hidden: int = 512) -> None:
        super().__init__()
        self.variant, self.hidden = variant, hidden
        self.features = backbone(variant)
        with torch.no_grad():
            flat = self.features(torch.zeros(1, 3, obs_size[1], obs_size[0])).numel()
        self.fc = nn.Sequential(nn.Flatten(), nn.Linear(flat, 512), nn.ReLU(inplace=True))
        self.lstm = nn.LSTM(512, hidden)
        self.policy = nn.Linear(hidden, actions)
        self.value = nn.Linear(hidden, 1)
        self.n_aux = {"A": 0, "B": 1, "C": 2}[variant]
        self.aux = nn.Linear(hidden, self.n_aux) if self.n_aux else None
        # Training only (not exported): per tile, does it hold an object not yet tracked? A
        # dense, per-frame target that teaches the convolutions to find unmarked vehicles, which
        # the sparse reward (or a 90%-skip imitation label) alone teaches slowly.
        self.tiles = nn.Linear(512, actions - 1)
        nn.init.orthogonal_(self.policy.weight, 0.01)
        nn.init.zeros_(self.policy.bias)

    def forward(self, obs: torch.Tensor, h: torch.Tensor, c: torch.Tensor):
        """One step: obs (B, 3, H, W) in 0..1, state (1, B, hidden) -> logits, value, h, c, counts."""
        return self.forward_train(obs, h, c)[:5]

    def forward_train(self, obs: torch.Tensor, h: torch.Tensor, c: torch.Tensor):
        """`forward` plus the per-tile "untracked object here" logits (B, tiles)."""
        x = self.fc(self.features(obs))
        out, (h, c) = self.lstm(x[None], (h, c))
        out = out[0]
        counts = self.aux(out) if self.aux is not None else out[:, :0]
        return self.policy(out), self.value(out), h, c, counts, self.tiles(x)

    def initial_state(self, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
        z = torch.zeros(1, batch, self.hidden)
        return z, z.clone()

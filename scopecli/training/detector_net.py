"""The shipped aerial-vehicle detector in torch (training only; `scope detect` runs the ONNX).

A compact single-stage, anchor-free detector sized for one tile on one CPU core:
depthwise-separable stages down to stride 32, a top-down neck that brings stride-16 and
stride-32 context to one stride-8 map, and a head that predicts per cell a score for each
class and the distances from the cell centre to the box's four sides (FCOS-style).

Why one stride-8 map: from altitude, vehicles span 8..250 px at the tile's native
resolution; stride 8 still gives the smallest a cell of their own, and the neck's context
covers the largest. Exported through `predict`, the output is the ultralytics layout
[batch, 4 + classes, cells] (cx, cy, w, h in input pixels, then per-class scores), which
`scope detect` already decodes: no special case for our own model.
Input: RGB / 255, channels first, letterboxed at the centre on grey 114 (ultralytics habits).
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from scopecli.core.errors import ScopeError

CLASSES = ("car", "van", "truck", "bus")
STRIDE = 8


def _cbr(cin: int, cout: int, k: int = 3, s: int = 1, groups: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, s, k // 2, groups=groups, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


class _Block(nn.Module):
    """Depthwise 3x3 then pointwise 1x1, residual: cheap spatial context on a CPU."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.body = nn.Sequential(_cbr(c, c, 3, 1, groups=c), nn.Conv2d(c, c, 1, bias=False), nn.BatchNorm2d(c))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(x + self.body(x))


def _down(cin: int, cout: int, blocks: int) -> nn.Sequential:
    return nn.Sequential(_cbr(cin, cin, 3, 2, groups=cin), _cbr(cin, cout, 1), *[_Block(cout) for _ in range(blocks)])


class VehicleNet(nn.Module):
    def __init__(self, classes: tuple[str, ...] = CLASSES, width: int = 48) -> None:
        super().__init__()
        self.classes = tuple(classes)
        self.stem = _cbr(3, 16, 3, 2)  # stride 2
        self.s4 = _down(16, 32, 1)
        self.s8 = _down(32, width, 2)
        self.s16 = _down(width, 2 * width, 3)
        self.s32 = _down(2 * width, 4 * width, 2)
        self.lat32 = nn.Conv2d(4 * width, width, 1)
        self.lat16 = nn.Conv2d(2 * width, width, 1)
        self.lat8 = nn.Conv2d(width, width, 1)
        self.neck = nn.Sequential(_Block(width), _Block(width))
        self.cls = nn.Conv2d(width, len(self.classes), 1)
        self.box = nn.Conv2d(width, 4, 1)
        nn.init.constant_(self.cls.bias, -4.6)  # start at p = 0.01: most cells are background
        nn.init.zeros_(self.box.weight)
        nn.init.constant_(self.box.bias, 1.0)  # start at ~2.7 cells to each side

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, 3, H, W) RGB in 0..1 -> the stride-8 map (B, width, H/8, W/8) the heads read
        (ScopeNet's model D starts from it too)."""
        f8 = self.s8(self.s4(self.stem(x)))
        f16 = self.s16(f8)
        f32 = self.s32(f16)
        p16 = self.lat16(f16) + nn.functional.interpolate(self.lat32(f32), size=f16.shape[2:], mode="nearest")
        return self.neck(self.lat8(f8) + nn.functional.interpolate(p16, size=f8.shape[2:], mode="nearest"))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (B, 3, H, W) RGB in 0..1 -> class logits (B, C, H/8, W/8), side distances in
        pixels (B, 4, H/8, W/8): left, top, right, bottom of the box from the cell centre."""
        p8 = self.features(x)
        return self.cls(p8), torch.exp(self.box(p8).clamp(max=6.0)) * STRIDE

    def head(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The training view of the output, the same for every architecture: class logits
        (B, N, C), boxes xyxy (B, N, 4) in input pixels, each prediction's point (N, 2) and
        stride (N,)."""
        logits, sides = self(x)
        _, _, h, w = logits.shape
        cx, cy = centres(h, w, x.device)
        left, top, right, bottom = sides.flatten(2).unbind(1)
        xyxy = torch.stack([cx - left, cy - top, cx + right, cy + bottom], -1)
        return logits.flatten(2).transpose(1, 2), xyxy, torch.stack([cx, cy], 1), torch.full_like(cx, float(STRIDE))

    def predict(self, x: torch.Tensor) -> torch.Tensor:
        """The exported graph: (B, 4 + C, cells), boxes as cx, cy, w, h in input pixels."""
        logits, sides = self(x)
        b, _, h, w = logits.shape
        cx, cy = centres(h, w, x.device)
        left, top, right, bottom = sides.flatten(2).unbind(1)
        boxes = torch.stack([cx + (right - left) / 2, cy + (bottom - top) / 2, left + right, top + bottom], 1)
        return torch.cat([boxes, torch.sigmoid(logits.flatten(2))], 1)


def centres(h: int, w: int, device: torch.device | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel centres of the stride-8 cells, row by row."""
    ys = (torch.arange(h, device=device, dtype=torch.float32) + 0.5) * STRIDE
    xs = (torch.arange(w, device=device, dtype=torch.float32) + 0.5) * STRIDE
    return xs.repeat(h), ys.repeat_interleave(w)


def _yolox(classes: tuple[str, ...], width: int, pretrained: Path | None) -> nn.Module:
    from scopecli.training.yolox_net import YoloxNano, from_onnx

    return from_onnx(pretrained, classes) if pretrained else YoloxNano(classes)


def _yolox_with(activation: type[nn.Module]):
    """YOLOX-Nano with `activation` in place of SiLU, started from the same weights."""
    def build(classes: tuple[str, ...], width: int, pretrained: Path | None) -> nn.Module:
        from scopecli.training.yolox_net import with_activation

        return with_activation(_yolox(classes, width, pretrained), activation)
    return build


def _vehicle_net(classes: tuple[str, ...], width: int, pretrained: Path | None) -> nn.Module:
    if pretrained:
        raise ScopeError("--pretrained starts a yolox-nano from its ONNX file; vehicle-net trains from scratch")
    return VehicleNet(classes, width)


# `scope train --target detector --arch NAME`: name -> builder(classes, width, pretrained ONNX or None)
ARCHITECTURES = {"vehicle-net": _vehicle_net, "yolox-nano": _yolox, "yolox-nano-relu": _yolox_with(nn.ReLU),
                 "yolox-nano-hardswish": _yolox_with(nn.Hardswish)}
YOLOX = tuple(name for name in ARCHITECTURES if name.startswith("yolox-nano"))  # what a YOLOX-Nano file may be


def build_detector(arch: str, classes: tuple[str, ...], width: int, pretrained: Path | None = None) -> nn.Module:
    """A detector of a registered architecture; every one has `head`, `predict`, `features`
    and `classes`, which is all the trainer and the exporter use."""
    if arch not in ARCHITECTURES:
        raise ScopeError(f"unknown detector architecture {arch!r}; one of {', '.join(ARCHITECTURES)}")
    return ARCHITECTURES[arch](tuple(classes), width, pretrained)


def load_teacher(path: Path, student: nn.Module) -> nn.Module:
    """A YOLOX-Nano scope exported, as the architecture its metadata names, frozen: what
    `--teacher` distils into `student`, which must predict at the same points."""
    from scopecli.training.yolox_net import exported_arch

    arch = exported_arch(path)
    if arch not in YOLOX:
        raise ScopeError(f"{path}: --teacher takes a YOLOX-Nano scope exported (its scope.arch is {arch or 'missing'})")
    teacher = build_detector(arch, student.classes, 0, path).eval().requires_grad_(False)
    probe = torch.zeros(1, 3, 64, 64)
    with torch.no_grad():
        theirs, mine = teacher.head(probe)[0].shape, student.head(probe)[0].shape
    if theirs != mine:
        raise ScopeError(f"{path}: --teacher predicts {theirs[1]} points where the model predicts {mine[1]}; "
                         f"distil into one of {', '.join(YOLOX)}")
    return teacher

"""YOLOX-Nano in torch, started from a COCO-trained ONNX file (training only).

The architecture of YOLOX-Nano (Megvii, Apache-2.0): a CSPDarknet backbone of depthwise
convolutions, a PAFPN neck and a decoupled head at strides 8, 16 and 32. Its ONNX export has
every batch norm folded into a convolution with a bias, so the torch module is made of
biased convolutions and SiLU alone, and `from_onnx` copies the file's initializers onto it:
the graph's convolutions, in graph order, are this module's in the order its forward pass
runs them (checked shape by shape). The COCO classes the new ones start from (car for car
and van, truck, bus) keep their rows of the class layer, so fine-tuning starts from a
detector that already finds vehicles seen from the side, where aerial data is scarcest.

Inputs follow the project's detector convention (RGB / 255, letterboxed at the centre):
the file's BGR 0..255 is folded into the first convolution's weights. The exported graph
has the ultralytics layout of `VehicleNet.predict`, so `scope detect` reads both alike. A
YOLOX-Nano that scope exported (metadata `scope.arch`) starts a run as it is: its input and
classes are already ours, and its stem, folded by the export into one strided convolution
(`graph.fold_space_to_depth`), is read back over the four pixel phases.

`with_activation` swaps every SiLU for another activation, the weights kept: ReLU
(`yolox-nano-relu`) or hard swish (`yolox-nano-hardswish`). On the CPU, onnxruntime runs a
SiLU as a pass of its own over every feature map: 22% of a 640x640 call on one core (11.4 of
51.6 ms, profiled). A ReLU runs inside the convolution before it (0.76x the call); a hard
swish, x * clip(x + 3, 0, 6) / 6, is still a pass but a cheap one (0.84x), and so close to a
SiLU that the swapped network starts near the original (validation AP@0.5 0.69 against 0.84
before any training, where a ReLU starts at 0).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from scopecli.core.errors import ScopeError

STRIDES = (8, 16, 32)
# the Focus stem's pixel phases (row, col), in the order it stacks them as channels; an export
# folds the stack and the convolution after it into one strided convolution (`graph.py`)
FOCUS_PHASES = ((0, 0), (1, 0), (0, 1), (1, 1))
COCO_START = {"car": 2, "van": 2, "truck": 7, "bus": 5, "vehicle": 2}  # our class -> the COCO row it starts from


def _conv(cin: int, cout: int, k: int = 1, s: int = 1, groups: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, s, k // 2, groups=groups), nn.SiLU())


def _dw(cin: int, cout: int, s: int = 1) -> nn.Sequential:
    """YOLOX's DWConv: depthwise 3x3, then pointwise 1x1."""
    return nn.Sequential(_conv(cin, cin, 3, s, groups=cin), _conv(cin, cout))


class _Bottleneck(nn.Module):
    def __init__(self, c: int, shortcut: bool) -> None:
        super().__init__()
        self.conv1, self.conv2, self.shortcut = _conv(c, c), _dw(c, c), shortcut

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.conv2(self.conv1(x))
        return x + y if self.shortcut else y


class _CSP(nn.Module):
    def __init__(self, cin: int, cout: int, n: int, shortcut: bool = True) -> None:
        super().__init__()
        hidden = cout // 2
        self.conv1, self.conv2 = _conv(cin, hidden), _conv(cin, hidden)
        self.m = nn.Sequential(*[_Bottleneck(hidden, shortcut) for _ in range(n)])
        self.conv3 = _conv(2 * hidden, cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a = self.conv1(x)
        b = self.conv2(x)
        return self.conv3(torch.cat([self.m(a), b], 1))


class _SPP(nn.Module):
    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.conv1, self.conv2 = _conv(cin, cin // 2), _conv(cin * 2, cout)
        self.pools = nn.ModuleList(nn.MaxPool2d(k, 1, k // 2) for k in (5, 9, 13))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv1(x)
        return self.conv2(torch.cat([x, *[p(x) for p in self.pools]], 1))


class _Level(nn.Module):
    """The decoupled head of one stride: class branch, box and objectness branch."""

    def __init__(self, cin: int, classes: int, w: int = 64) -> None:
        super().__init__()
        self.stem = _conv(cin, w)
        self.cls_convs = nn.Sequential(_dw(w, w), _dw(w, w))
        self.cls_pred = nn.Conv2d(w, classes, 1)
        self.reg_convs = nn.Sequential(_dw(w, w), _dw(w, w))
        self.reg_pred, self.obj_pred = nn.Conv2d(w, 4, 1), nn.Conv2d(w, 1, 1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = self.stem(x)
        cls = self.cls_pred(self.cls_convs(x))
        r = self.reg_convs(x)
        return self.reg_pred(r), self.obj_pred(r), cls


class YoloxNano(nn.Module):
    def __init__(self, classes: tuple[str, ...], width: int = 0) -> None:
        super().__init__()
        del width  # the pretrained widths are fixed; the argument keeps one constructor shape per architecture
        self.classes = tuple(classes)
        self.stem = _conv(12, 16, 3)  # after the space-to-depth "Focus" slicing: stride 2
        self.dark2 = nn.Sequential(_dw(16, 32, 2), _CSP(32, 32, 1))
        self.dark3 = nn.Sequential(_dw(32, 64, 2), _CSP(64, 64, 3))
        self.dark4 = nn.Sequential(_dw(64, 128, 2), _CSP(128, 128, 3))
        self.dark5 = nn.Sequential(_dw(128, 256, 2), _SPP(256, 256), _CSP(256, 256, 1, shortcut=False))
        self.lateral0 = _conv(256, 128)
        self.c3_p4 = _CSP(256, 128, 1, shortcut=False)
        self.reduce1 = _conv(128, 64)
        self.c3_p3 = _CSP(128, 64, 1, shortcut=False)
        self.bu2 = _dw(64, 64, 2)
        self.c3_n3 = _CSP(128, 128, 1, shortcut=False)
        self.bu1 = _dw(128, 128, 2)
        self.c3_n4 = _CSP(256, 256, 1, shortcut=False)
        self.levels = nn.ModuleList(_Level(c, len(self.classes)) for c in (64, 128, 256))

    def pyramid(self, x: torch.Tensor) -> list[torch.Tensor]:
        """x (B, 3, H, W), H and W multiples of 32 -> the neck's maps at strides 8, 16, 32."""
        x = torch.cat([x[..., row::2, col::2] for row, col in FOCUS_PHASES], 1)
        c3 = self.dark3(self.dark2(self.stem(x)))
        c4 = self.dark4(c3)
        c5 = self.dark5(c4)
        up = nn.functional.interpolate
        f0 = self.lateral0(c5)
        f1 = self.reduce1(self.c3_p4(torch.cat([up(f0, scale_factor=2.0), c4], 1)))
        p3 = self.c3_p3(torch.cat([up(f1, scale_factor=2.0), c3], 1))
        p4 = self.c3_n3(torch.cat([self.bu2(p3), f1], 1))
        p5 = self.c3_n4(torch.cat([self.bu1(p4), f0], 1))
        return [p3, p4, p5]

    def raw(self, x: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """Per stride: box (B, 4, h, w) as x, y offsets and log w, h; objectness and class logits."""
        return [level(p) for level, p in zip(self.levels, self.pyramid(x))]

    def decoded(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """All strides flattened: objectness logits (B, N, 1), class logits (B, N, C), boxes
        xyxy (B, N, 4) in input pixels, and each prediction's point (N, 2) and stride (N,)."""
        obj, cls, xyxy, points, strides = [], [], [], [], []
        for (box, o, c), s in zip(self.raw(x), STRIDES):
            _, _, h, w = box.shape
            gy, gx = torch.meshgrid(torch.arange(h, dtype=x.dtype), torch.arange(w, dtype=x.dtype), indexing="ij")
            grid = torch.stack([gx.flatten(), gy.flatten()], 1)
            box = box.flatten(2).transpose(1, 2)
            centre = (box[..., :2] + grid) * s
            half = torch.exp(box[..., 2:].clamp(max=8.0)) * s / 2
            xyxy.append(torch.cat([centre - half, centre + half], -1))
            obj.append(o.flatten(2).transpose(1, 2))
            cls.append(c.flatten(2).transpose(1, 2))
            points.append((grid + 0.5) * s)
            strides.append(torch.full((h * w,), float(s)))
        return torch.cat(obj, 1), torch.cat(cls, 1), torch.cat(xyxy, 1), torch.cat(points), torch.cat(strides)

    def head(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The training view of the output (shared with `VehicleNet.head`): class logits
        (B, N, C) of the score objectness x class, boxes xyxy (B, N, 4), points and strides."""
        obj, cls, xyxy, points, strides = self.decoded(x)
        logp = nn.functional.logsigmoid(obj) + nn.functional.logsigmoid(cls)  # log p, p = sigmoid(obj) * sigmoid(cls)
        return logp - torch.log(-torch.expm1(logp.clamp(max=-1e-6))), xyxy, points, strides

    def predict(self, x: torch.Tensor) -> torch.Tensor:
        """The exported graph: (B, 4 + C, N), boxes as cx, cy, w, h in input pixels."""
        obj, cls, xyxy, _, _ = self.decoded(x)
        boxes = torch.cat([(xyxy[..., :2] + xyxy[..., 2:]) / 2, xyxy[..., 2:] - xyxy[..., :2]], -1)
        return torch.cat([boxes, torch.sigmoid(obj) * torch.sigmoid(cls)], -1).transpose(1, 2)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """The stride-8 map of the neck (what ScopeNet's model D reads of a detector)."""
        return self.pyramid(x)[0]


def with_activation(model: YoloxNano, activation: type[nn.Module]) -> YoloxNano:
    """The same network with `activation` wherever it had SiLU (in place), the weights kept."""
    for module in list(model.modules()):
        for name, child in module.named_children():
            if isinstance(child, nn.SiLU):
                setattr(module, name, activation())
    return model


def _convs_in_run_order(model: YoloxNano) -> list[nn.Conv2d]:
    order: list[nn.Conv2d] = []
    hooks = [m.register_forward_hook(lambda m, *_: order.append(m)) for m in model.modules() if isinstance(m, nn.Conv2d)]
    with torch.no_grad():
        model.raw(torch.zeros(1, 3, 64, 64))
    for h in hooks:
        h.remove()
    return order


def _proto(path: Path):
    import onnx

    try:
        return onnx.load(str(path))
    except Exception as exc:  # onnx raises its own types for a damaged file
        raise ScopeError(f"{path}: not an ONNX model ({str(exc).strip().splitlines()[0][:120]})") from None


def exported_arch(path: Path) -> str:
    """The `scope.arch` of an ONNX file ('' for one scope did not export)."""
    return {p.key: p.value for p in _proto(path).metadata_props}.get("scope.arch", "")


def from_onnx(path: Path, classes: tuple[str, ...]) -> YoloxNano:
    """A YoloxNano with the weights of a YOLOX-Nano ONNX export: Megvii's (80 COCO classes),
    its class layers cut to `classes` (each from the COCO row of `COCO_START`, others from
    car's), or one scope exported, with the same classes."""
    from onnx import numpy_helper

    from scopecli.training import graph

    proto = _proto(path)
    meta = {p.key: p.value for p in proto.metadata_props}
    ours = meta.get("scope.arch", "").startswith("yolox-nano")
    if ours and meta.get("names") != repr(dict(enumerate(classes))):
        raise ScopeError(f"{path}: a scope detector of the classes {meta.get('names')}; "
                         f"--classes {','.join(classes)} must name the same ones, in order")
    weights = {i.name: numpy_helper.to_array(i) for i in proto.graph.initializer}
    convs = [[weights[n] for n in node.input[1:3]] for node in proto.graph.node if node.op_type == "Conv"]
    if convs and convs[0][0].shape[1:] == (3, 6, 6):  # an export's folded stem: back over the four phases
        convs[0][0] = graph.kernel_to_phases(convs[0][0], list(FOCUS_PHASES))
    model = YoloxNano(classes)
    mine = _convs_in_run_order(model)
    if len(convs) != len(mine) or any(len(c) != 2 for c in convs):
        raise ScopeError(f"{path}: not a YOLOX-Nano graph ({len(convs)} convolutions, YOLOX-Nano has {len(mine)})")
    rows = np.array([COCO_START.get(c, COCO_START["car"]) for c in classes])
    with torch.no_grad():
        for conv, (w, b) in zip(mine, convs):
            if conv.out_channels == len(classes) and w.shape[0] == 80:  # a class layer: the rows we keep
                w, b = w[rows], b[rows]
            if tuple(w.shape) != tuple(conv.weight.shape):
                raise ScopeError(f"{path}: not a YOLOX-Nano graph (a convolution of {tuple(w.shape)} "
                                 f"where YOLOX-Nano has {tuple(conv.weight.shape)})")
            conv.weight.copy_(torch.from_numpy(np.array(w)))
            conv.bias.copy_(torch.from_numpy(np.array(b)))
        if not ours:  # Megvii's reads BGR 0..255; ours RGB / 255: per slice of the Focus stack, channels reversed, x255
            first = model.stem[0].weight
            first.copy_(first.view(16, 4, 3, 3, 3).flip(2).reshape(16, 12, 3, 3) * 255.0)
    return model

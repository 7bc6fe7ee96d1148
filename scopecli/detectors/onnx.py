"""The detector stage: any common YOLO-family ONNX model as a plain callable.

`OnnxDetector(images) -> [Detections]` takes BGR images of any size (tiles or whole frames)
and returns boxes in each image's own pixels, after confidence threshold, class selection,
class remapping and class-aware NMS. The model's layout is read off one dummy inference, so
dynamic output shapes and graphs without metadata work the same way.
"""

from __future__ import annotations

import ast
import difflib
import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort

from scopecli.core import boxes
from scopecli.core.detections import Detections
from scopecli.core.errors import ScopeError
from scopecli.core.files import read_lines
from scopecli.detectors.decoders import FAMILIES, Family, sniff
from scopecli.detectors.session import open_session

DEFAULT_INPUT = 640  # for models whose spatial input size is dynamic and not in metadata
DEFAULT_CONF = 0.25  # for models that do not name their own threshold


@dataclass(frozen=True)
class Resized:
    """Where an image landed in the network input: net = image * scale + pad."""

    scale_x: float
    scale_y: float
    pad_x: float
    pad_y: float

    def to_image(self, xyxy: np.ndarray) -> np.ndarray:
        out = xyxy.copy()
        out[:, [0, 2]] = (out[:, [0, 2]] - self.pad_x) / self.scale_x
        out[:, [1, 3]] = (out[:, [1, 3]] - self.pad_y) / self.scale_y
        return out


def prepare(image: np.ndarray, size: tuple[int, int], family: Family) -> tuple[np.ndarray, Resized]:
    """Resize/letterbox one BGR image to the network input as the family expects; CHW float32."""
    w, h = size
    ih, iw = image.shape[:2]
    if family.letterbox == "stretch":
        canvas = cv2.resize(image, (w, h), interpolation=cv2.INTER_LINEAR)
        placed = Resized(w / iw, h / ih, 0.0, 0.0)
    else:
        r = min(w / iw, h / ih)
        nw, nh = max(1, round(iw * r)), max(1, round(ih * r))
        px, py = (0, 0) if family.letterbox == "top-left" else ((w - nw) // 2, (h - nh) // 2)
        canvas = np.full((h, w, 3), 114, dtype=np.uint8)
        canvas[py : py + nh, px : px + nw] = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_LINEAR)
        placed = Resized(r, r, float(px), float(py))
    # channel by channel into the CHW tensor, converting and scaling in one pass: the same
    # values as transpose + astype + multiply, at 0.7 ms instead of 1.7 for a 640x640 input
    tensor = np.empty((3, h, w), np.float32)
    planes = cv2.split(canvas)
    for i, plane in enumerate(planes[::-1] if family.rgb else planes):
        np.multiply(plane, np.float32(family.scale), out=tensor[i], dtype=np.float32)
    return tensor, placed


def parse_names(raw: str) -> list[str] | None:
    """Class names from model metadata: a dict literal {0: 'person', ...} or a JSON list."""
    try:
        value = json.loads(raw)
    except ValueError:
        try:
            value = ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            return None
    if isinstance(value, dict):
        try:
            return [str(value[k]) for k in sorted(value, key=int)]
        except (ValueError, TypeError):
            return None
    if isinstance(value, list):
        return [str(v) for v in value]
    return None


def read_labels(path: Path) -> list[str]:
    return read_lines(path, "class names, one a line")


def _labels_beside(model: Path, n_classes: int) -> list[str] | None:
    """A names file shipped next to the model (darknet `.names`, `*classes*.txt`) with one
    line per class; used when the model carries no names of its own."""
    for candidate in sorted(model.parent.iterdir()):
        if candidate.suffix in {".names", ".txt"} and candidate.is_file():
            try:
                names = read_labels(candidate)
            except ScopeError:  # a text file of something else beside the model
                continue
            if len(names) == n_classes:
                return names
    return None


def _describe(session: ort.InferenceSession) -> str:
    ins = ", ".join(f"{i.name}{list(i.shape)}" for i in session.get_inputs())
    outs = ", ".join(f"{o.name}{list(o.shape)}" for o in session.get_outputs())
    return f"inputs {ins}; outputs {outs}"


def _static(dim: object) -> int | None:
    return dim if isinstance(dim, int) and dim > 0 else None


class OnnxDetector:
    """A YOLO-family ONNX detector (YOLOX, YOLOv5, YOLOv8/11, FastestDet, end-to-end)."""

    def __init__(
        self,
        path: str | Path,
        fmt: str = "auto",
        conf: float | None = None,
        nms_iou: float = 0.45,
        classes: list[str] | None = None,
        class_map: dict[str, str] | None = None,
        labels: str | Path | None = None,
        providers: list[str] | None = None,
        threads: int = 0,
        max_det: int = 300,
    ) -> None:
        path = Path(path)
        self.path, self.nms_iou, self.max_det = path, nms_iou, max_det
        self.session = open_session(path, providers, threads)
        inp = _image_input(self.session, path)
        meta = self.session.get_modelmeta().custom_metadata_map
        # a model may carry the threshold its scores were calibrated for (scope.conf): the
        # default, and the least score of a box that tiles merge (`pipeline.detect_regions`)
        self.calibrated_conf = _metadata(meta, "scope.conf", path, _threshold, DEFAULT_CONF)
        self.conf = conf if conf is not None else self.calibrated_conf
        self.input_name = inp.name
        self.batched = _static(inp.shape[0]) is None
        self.size = _input_size(inp.shape, meta, path)
        # the native px a side the grid cuts for it (`core.grid.grid_for`): its input, unless it
        # was exported for a smaller (or larger) input than it was trained on (scope.tile), which
        # each tile is then resized into
        self.tile = _metadata(meta, "scope.tile", path, _imgsz, self.size)
        probe = self.session.run(None, {inp.name: np.zeros((1, 3, self.size[1], self.size[0]), np.float32)})
        outputs = [o[0] for o in probe]
        model_names = _metadata(meta, "names", path, _names, None)
        name = sniff(outputs, self.size, len(model_names) if model_names else None) if fmt == "auto" else fmt
        if name not in FAMILIES:
            seen = _describe(self.session) + "; output values " + ", ".join(str(list(o.shape)) for o in probe)
            raise ScopeError(
                f"{path}: outputs match no known detector layout ({seen}); "
                f"pass --detector-format one of {', '.join(FAMILIES)}"
            )
        self.format, self.family = name, FAMILIES[name]
        try:
            n_classes = self.family.decode(outputs, self.size)[1].shape[1]
        except (ValueError, IndexError, StopIteration) as exc:
            raise ScopeError(f"{path}: outputs do not decode as {name} ({_describe(self.session)}; {exc})") from None
        if labels is not None:
            model_names = read_labels(Path(labels))
        elif model_names is None:
            model_names = _labels_beside(path, n_classes)
        if model_names is not None and name != "end2end" and len(model_names) != n_classes:
            given = f"--labels {labels}" if labels is not None else "its metadata"
            raise ScopeError(f"{path}: the model scores {n_classes} classes but {given} names {len(model_names)}")
        self.model_names = model_names or [f"class{i}" for i in range(n_classes)]
        self.names, self._lookup = _label_space(self.model_names, classes, class_map or {}, path)

    def __call__(self, images: list[np.ndarray]) -> list[Detections]:
        prepared = [prepare(im, self.size, self.family) for im in images]
        if self.batched and len(images) > 1:
            batch = np.stack([t for t, _ in prepared])
            outputs = self.session.run(None, {self.input_name: batch})
            per_image = [[o[i] for o in outputs] for i in range(len(images))]
        else:
            per_image = [[o[0] for o in self.session.run(None, {self.input_name: t[None]})] for t, _ in prepared]
        return [self._postprocess(out, placed, im.shape) for out, (_, placed), im in zip(per_image, prepared, images)]

    def _postprocess(self, outputs: list[np.ndarray], placed: Resized, shape: tuple[int, ...]) -> Detections:
        xyxy, scores = self.family.decode(outputs, self.size)
        n = min(scores.shape[1], len(self._lookup))
        scores = np.where(self._lookup[None, :n] >= 0, scores[:, :n], 0.0)
        best = scores.argmax(1)
        score = scores[np.arange(len(scores)), best]
        keep = score >= self.conf
        if keep.sum() > 4 * self.max_det:
            keep &= score >= np.sort(score[keep])[-4 * self.max_det]
        dets = Detections(placed.to_image(xyxy[keep]), score[keep], self._lookup[best[keep]])
        dets = boxes.clip(boxes.nms(dets, self.nms_iou), shape[1], shape[0])
        return dets[np.argsort(-dets.confidence)[: self.max_det]]


def _image_input(session: ort.InferenceSession, path: Path) -> ort.NodeArg:
    """The one input a detector has: float32 images, batch x 3 x height x width."""
    inputs = session.get_inputs()
    inp = inputs[0]
    fixed_channels = _static(inp.shape[1]) if len(inp.shape) == 4 else None
    if len(inputs) != 1 or len(inp.shape) != 4 or fixed_channels not in (None, 3):
        raise ScopeError(f"{path}: not an image detector: it takes {_describe(session)}, a detector takes one "
                         "input of 3-channel images [batch, 3, height, width]")
    if inp.type != "tensor(float)":
        raise ScopeError(f"{path}: its input {inp.name} is {inp.type}; scope feeds detectors float32 images")
    return inp


def _metadata(meta: dict[str, str], key: str, path: Path, parse, default):
    """A metadata entry parsed, or `default` when absent; unreadable entries are refused by name."""
    if key not in meta:
        return default
    try:
        return parse(meta[key])
    except (ValueError, SyntaxError, TypeError, KeyError) as exc:
        raise ScopeError(f"{path}: bad metadata {key}={meta[key][:60]!r} ({exc})") from None


def _threshold(text: str) -> float:
    value = float(text)
    if not 0 <= value <= 1:
        raise ValueError("a confidence threshold is between 0 and 1")
    return value


def _names(text: str) -> list[str]:
    names = parse_names(text)
    if not names:
        raise ValueError("expected a list of class names or a dict {0: 'name', ...}")
    return names


INPUT_SIDES = (16, 8192)  # px a side of a detector input this reads: larger ones are no tile detector


def _imgsz(text: str) -> tuple[int, int]:
    value = ast.literal_eval(text)
    hw = list(value) if isinstance(value, (list, tuple)) else [value, value]
    if len(hw) != 2 or not all(isinstance(v, int) and INPUT_SIDES[0] <= v <= INPUT_SIDES[1] for v in hw):
        raise ValueError("expected an input size, px: 640 or [height, width]")
    return hw[1], hw[0]


def _input_size(shape: list[object], meta: dict[str, str], path: Path) -> tuple[int, int]:
    h, w = _static(shape[2]), _static(shape[3])
    if h and w:
        if not all(INPUT_SIDES[0] <= v <= INPUT_SIDES[1] for v in (w, h)):
            raise ScopeError(f"{path}: declares a {w}x{h} input; a detector's input is "
                             f"{INPUT_SIDES[0]}-{INPUT_SIDES[1]} px a side")
        return w, h
    return _metadata(meta, "imgsz", path, _imgsz, (DEFAULT_INPUT, DEFAULT_INPUT))


def _find_class(name: str, names: list[str], path: Path) -> int:
    lowered = [n.lower() for n in names]
    if name.lower() in lowered:
        return lowered.index(name.lower())
    close = difflib.get_close_matches(name.lower(), lowered, n=3)
    hint = f"; did you mean {', '.join(close)}?" if close else f"; the model's classes are {', '.join(names[:12])}…"
    raise ScopeError(f"{path}: unknown class name {name!r}{hint}")


def _label_space(
    model_names: list[str], classes: list[str] | None, class_map: dict[str, str], path: Path
) -> tuple[list[str], np.ndarray]:
    """Output class names and a lookup model class id -> output class id (-1: dropped).

    `classes` selects model classes by name; `class_map` renames (and so merges) them,
    e.g. {"truck": "vehicle", "car": "vehicle"}.
    """
    selected = [_find_class(c, model_names, path) for c in classes] if classes else list(range(len(model_names)))
    for source in class_map:
        _find_class(source, model_names, path)
    mapped = {k.lower(): v for k, v in class_map.items()}
    names: list[str] = []
    lookup = np.full(len(model_names), -1, dtype=np.int64)
    for idx in selected:
        target = mapped.get(model_names[idx].lower(), model_names[idx])
        if target not in names:
            names.append(target)
        lookup[idx] = names.index(target)
    return names, lookup

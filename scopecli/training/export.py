"""`scope export-onnx`: a training checkpoint -> the ONNX model `scope detect` runs.

A ScopeNet checkpoint becomes the graph of docs/scopenet-onnx.md (observation, h0, c0 ->
logits, value, h1, c1, counts); a detector checkpoint becomes an ultralytics-layout detector
(images -> [batch, 4 + classes, cells]) with its class names in the metadata. Both have a
dynamic batch axis and metadata on how they were trained. After export, onnxruntime and
torch must agree on a set of inputs (same action; same detections), and the largest output
difference is reported. `--fp16` halves the file (weights stored in half precision, computed
in float32) if parity still holds. Every export goes through the function-preserving graph
rewrites of `graph.py`; given an exported model (.onnx) instead of a checkpoint, `export`
applies them to it, so a model exported by an earlier version runs as fast as a new one.
A detector can be exported for another input side than it was trained at (`input_size`),
from its checkpoint or from its own ONNX export.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch

from scopecli.core.errors import ScopeError
from scopecli.core.files import replacing
from scopecli.core.grid import parse_grid
from scopecli.detectors.onnx import OnnxDetector
from scopecli.policies.scopenet import INTERFACE
from scopecli.training import graph
from scopecli.training.checkpoints import load_checkpoint
from scopecli.training.detector_net import YOLOX, build_detector
from scopecli.training.hyperparameters import REWARDS
from scopecli.training.policy_net import ScopeNet


@dataclass
class Parity:
    agree: int  # inputs on which onnxruntime and torch agree
    total: int
    max_abs_diff: float  # largest difference of any output value


class _Interface(torch.nn.Module):
    def __init__(self, model: ScopeNet) -> None:
        super().__init__()
        self.model = model

    def forward(self, observation: torch.Tensor, h0: torch.Tensor, c0: torch.Tensor):
        x, tiles, cells = self.model.perceive_cells(observation)
        out = self.model.act(x, tiles, h0, c0)
        return out if cells is None else (*out, cells)


def build_model(ckpt: dict, path: Path) -> torch.nn.Module:
    """The trained network a checkpoint holds (a ScopeNet or a detector), in eval mode."""
    try:
        if ckpt.get("kind") == "detector":  # checkpoints before --arch are vehicle-net's
            model = build_detector(ckpt.get("arch", "vehicle-net"), tuple(ckpt["classes"]), ckpt["width"])
        else:
            cfg = ckpt["config"]
            model = ScopeNet(ckpt["actions"], tuple(ckpt["obs_size"]), ckpt["variant"],
                             grid=(*parse_grid(cfg["grid"]), cfg["overlap"]))
        model.load_state_dict(ckpt["model"])
    except (KeyError, RuntimeError, ValueError, TypeError, AttributeError) as exc:
        raise ScopeError(f"{path}: not a scope train checkpoint ({str(exc).splitlines()[0][:120]})") from None
    return model.eval()


def export(checkpoint: Path, target: Path, fp16: bool = False, samples: int = 32,
           input_size: int | None = None) -> Parity:
    """Write `target` from `checkpoint` (policy or detector, told by the checkpoint), or nothing
    if onnxruntime and torch disagree. An exported model (.onnx) is rewritten instead (`rewrite`),
    or, given `input_size`, exported again for that input (`_reexport`).

    A detector exported for an `input_size` other than the one it was trained for keeps its
    tile (`scope.tile`, the native px a side the grid cuts): `scope detect` cuts the same tiles
    and resizes each into the smaller (or larger) input, so a call costs about
    (input_size / tile)^2 as much and sees every vehicle that much smaller."""
    if checkpoint.resolve() == target.resolve():
        raise ScopeError(f"{target}: the export would replace its own source; write it elsewhere")
    if checkpoint.suffix.lower() == ".onnx":
        if input_size is not None:
            return _reexport(checkpoint, target, input_size, fp16, samples)
        return rewrite(checkpoint, target, fp16, samples)
    ckpt = load_checkpoint(checkpoint, "checkpoint", ("policy", "detector"))
    model = build_model(ckpt, checkpoint)
    if ckpt.get("kind") != "detector":
        if input_size is not None:
            raise ScopeError(f"{checkpoint}: --input-size is for detectors; a policy takes the observation it was trained on")
        return _write(checkpoint, target, lambda tmp: _export_policy(model, ckpt, tmp), _policy_metadata(ckpt), fp16,
                      lambda tmp: check_parity(model, tmp, tuple(ckpt["obs_size"]), samples))
    if input_size is not None:
        ckpt = {**ckpt, "input_size": _input_side(input_size, checkpoint), "tile": ckpt["input_size"]}
    return _write_detector(checkpoint, target, model, ckpt["input_size"], _detector_metadata(ckpt), fp16, samples)


def _reexport(source: Path, target: Path, input_size: int, fp16: bool, samples: int) -> Parity:
    """A YOLOX-Nano detector scope exported, exported again for another input side: its own
    metadata, the input side changed and its tile kept."""
    side = _input_side(input_size, source)
    detector = OnnxDetector(source)
    meta = dict(detector.session.get_modelmeta().custom_metadata_map)
    arch = meta.get("scope.arch", "")
    if arch not in YOLOX:
        raise ScopeError(f"{source}: --input-size exports again a YOLOX-Nano scope exported (this model's scope.arch is "
                         f"{arch or 'not set'}); give its training checkpoint instead")
    model = build_detector(arch, tuple(detector.model_names), 0, source).eval()
    meta = {**meta, "imgsz": repr([side, side]), "scope.tile": str(detector.tile[0])}
    return _write_detector(source, target, model, side, meta, fp16, samples)


def _input_side(size: int, source: Path) -> int:
    if size < 32 or size % 32:
        raise ScopeError(f"{source}: --input-size {size}: a detector's input side is a multiple of 32 (its coarsest stride)")
    return size


def _write_detector(source: Path, target: Path, model: torch.nn.Module, side: int, meta: dict[str, str], fp16: bool,
                    samples: int) -> Parity:
    return _write(source, target, lambda tmp: _export_detector(model, side, tmp), meta, fp16,
                  lambda tmp: check_detector_parity(model, tmp, side, max(4, samples // 4)))


def _write(source: Path, target: Path, emit: Callable[[Path], None], meta: dict[str, str], fp16: bool,
           check: Callable[[Path], Parity]) -> Parity:
    """`emit` the graph, apply the graph rewrites (and `fp16`), add `meta`, and keep the file
    only if `check` finds onnxruntime agreeing with torch on every input."""
    with replacing(target) as tmp:  # nothing is written unless parity holds
        emit(tmp)
        proto = onnx.load(str(tmp))
        graph.optimise(proto)
        if fp16:
            graph.fp16_weights(proto)
        for key, value in meta.items():
            entry = proto.metadata_props.add()
            entry.key, entry.value = key, value
        onnx.save(proto, str(tmp))
        parity = check(tmp)
        if parity.agree != parity.total:
            raise ScopeError(f"{source}: exported model disagrees with torch on {parity.total - parity.agree} "
                             f"of {parity.total} inputs (max output diff {parity.max_abs_diff:.2e}); nothing written")
    return parity


def rewrite(source: Path, target: Path, fp16: bool = False, samples: int = 32) -> Parity:
    """An exported model (policy or detector, from this or an earlier version) with this
    version's graph rewrites (`graph.py`): the same metadata, and the same outputs as
    `source` on random inputs, or nothing is written."""
    try:
        proto = onnx.load(str(source))
        inputs = ort.InferenceSession(str(source), providers=["CPUExecutionProvider"]).get_inputs()
    except Exception as exc:  # onnx and onnxruntime raise their own types for a damaged file
        raise ScopeError(f"{source}: not an ONNX model ({str(exc).strip().splitlines()[0][:120]})") from None
    other = [f"{i.name} ({i.type})" for i in inputs if i.type != "tensor(float)"]
    if other:
        raise ScopeError(f"{source}: only models with float32 inputs are rewritten (it has {', '.join(other)})")
    graph.optimise(proto)
    if fp16:
        graph.fp16_weights(proto)
    with replacing(target) as tmp:
        onnx.save(proto, str(tmp))
        parity = check_rewrite_parity(source, tmp, samples, 5e-2 if fp16 else 1e-4)
        if parity.agree != parity.total:
            raise ScopeError(f"{source}: the rewritten model differs on {parity.total - parity.agree} of {parity.total} "
                             f"inputs (max output diff {parity.max_abs_diff:.2e}); nothing written")
    return parity


def check_rewrite_parity(source: Path, rewritten: Path, samples: int = 32, tolerance: float = 1e-4) -> Parity:
    """Both models on the same random inputs (every input uniform in 0..1, dynamic axes 1):
    every output within `tolerance` of the source's, its largest entry at the same place."""
    before, after = (ort.InferenceSession(str(p), providers=["CPUExecutionProvider"]) for p in (source, rewritten))
    rng = np.random.default_rng(0)
    agree, worst = 0, 0.0
    for _ in range(samples):
        feed = {i.name: rng.random([d if isinstance(d, int) else 1 for d in i.shape], dtype=np.float32)
                for i in before.get_inputs()}
        ok = True
        for a, b in zip(before.run(None, feed), after.run(None, feed)):
            diff = float(np.abs(a - b).max()) if a.size else 0.0
            worst = max(worst, diff)
            ok &= diff <= tolerance * max(1.0, float(np.abs(a).max())) and (not a.size or a.argmax() == b.argmax())
        agree += int(ok)
    return Parity(agree, samples, worst)


def write_weights(checkpoint: Path, target: Path) -> None:
    """A detector checkpoint without its optimiser state: what `scope train --model D` needs
    of the detector (its trunk), small enough to ship beside the ONNX model."""
    ckpt = load_checkpoint(checkpoint, "checkpoint", ("detector",))
    keep = ("kind", "model", "classes", "width", "input_size", "epoch", "date", "config", "validation")
    with replacing(target) as tmp:
        torch.save({k: ckpt[k] for k in keep if k in ckpt}, tmp)


def _export_policy(model: ScopeNet, ckpt: dict, tmp: Path) -> None:
    w, h = ckpt["obs_size"]
    h0, c0 = model.initial_state(2)
    outputs = ["logits", "value", "h1", "c1", "counts"] + (["cells"] if model.variant == "D" else [])
    torch.onnx.export(_Interface(model).eval(), (torch.rand(2, 3, h, w), h0, c0), str(tmp), dynamo=False, opset_version=17,
                      input_names=["observation", "h0", "c0"], output_names=outputs,
                      dynamic_axes={"observation": {0: "batch"}, "h0": {1: "batch"}, "c0": {1: "batch"},
                                    **{o: {1 if o in ("h1", "c1") else 0: "batch"} for o in outputs}})


def _policy_metadata(ckpt: dict) -> dict[str, str]:
    w, h = ckpt["obs_size"]
    cfg = ckpt["config"]
    return {"scope.interface": INTERFACE, "scope.grid": cfg["grid"], "scope.overlap": str(cfg["overlap"]),
            "scope.observation": f"{w}x{h}", "scope.model": ckpt["variant"], "scope.reward": cfg["reward"],
            "scope.zoom_cost": str(cfg["zoom_cost"] if cfg["zoom_cost"] >= 0 else REWARDS[cfg["reward"]]),
            "scope.containment": str(cfg["containment"]),
            "scope.training_data": json.dumps(ckpt.get("sequences") or list(cfg["data"])), "scope.steps": str(ckpt["env_steps"]),
            "scope.updates": str(ckpt["update"]), "scope.date": ckpt["date"]}


class _Predict(torch.nn.Module):
    def __init__(self, model: torch.nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.model.predict(images)


def _export_detector(model: torch.nn.Module, size: int, tmp: Path) -> None:
    torch.onnx.export(_Predict(model).eval(), (torch.rand(1, 3, size, size),), str(tmp), dynamo=False, opset_version=17,
                      input_names=["images"], output_names=["output0"],
                      dynamic_axes={"images": {0: "batch"}, "output0": {0: "batch"}})


def _detector_metadata(ckpt: dict) -> dict[str, str]:
    """Ultralytics' keys (names, imgsz, stride, task), so other tools read it too, plus ours."""
    size, cfg = ckpt["input_size"], ckpt["config"]
    return {"names": repr(dict(enumerate(ckpt["classes"]))), "imgsz": repr([size, size]), "stride": "8", "task": "detect",
            "scope.arch": ckpt.get("arch", "vehicle-net"),
            "description": "scope aerial-vehicle detector: RGB/255, letterboxed at the centre on grey 114",
            # the threshold of best F1 on the validation frames; without them 0.5: the scores
            # are trained towards the IoU of their box, so 0.5 keeps the boxes expected to hit
            "scope.conf": str(ckpt.get("validation", {}).get("conf", 0.5)),
            "scope.training_data": json.dumps(list(cfg["data"])), "scope.epochs": str(ckpt["epoch"]),
            "scope.views": str(ckpt.get("views", ckpt["epoch"] * cfg["steps_per_epoch"] * cfg["batch"])),
            "scope.date": ckpt["date"], **({"scope.tile": str(ckpt["tile"])} if ckpt.get("tile", size) != size else {})}


def check_parity(model: ScopeNet, onnx_path: Path, obs_size: tuple[int, int], samples: int = 32) -> Parity:
    """Run both on the same observation sequence (LSTM state carried), compare actions (and
    model D's cell map, which `detect` pools on other grids: its best cell too)."""
    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    with_cells = model.variant == "D"
    rng = np.random.default_rng(0)
    th, tc = model.initial_state(1)
    oh, oc = th.numpy(), tc.numpy()
    same, worst = 0, 0.0
    for _ in range(samples):
        x = rng.random((1, 3, obs_size[1], obs_size[0]), dtype=np.float32)
        with torch.no_grad():
            t_x, t_tiles, t_cells = model.perceive_cells(torch.from_numpy(x))
            t_logits, _, th, tc, _ = model.act(t_x, t_tiles, th, tc)
        o_logits, oh, oc, *o_cells = session.run(["logits", "h1", "c1", *(["cells"] if with_cells else [])],
                                                 {"observation": x, "h0": oh, "c0": oc})
        agree = np.argmax(o_logits) == int(t_logits.argmax())
        worst = max(worst, float(np.abs(o_logits - t_logits.numpy()).max()))
        if with_cells:
            agree &= np.argmax(o_cells[0]) == int(t_cells.argmax())
            worst = max(worst, float(np.abs(o_cells[0] - t_cells.numpy()).max()))
        same += int(agree)
    return Parity(same, samples, worst)


def check_detector_parity(model: torch.nn.Module, onnx_path: Path, size: int, samples: int = 8,
                          conf: float = 0.25) -> Parity:
    """Both on the same smooth random images: the same cells above `conf`, boxes within 1 px."""
    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    agree, worst = 0, 0.0
    for _ in range(samples):
        coarse = rng.random((1, 3, size // 16, size // 16), dtype=np.float32)
        x = torch.nn.functional.interpolate(torch.from_numpy(coarse), size=(size, size), mode="bilinear").numpy()
        with torch.no_grad():
            t = model.predict(torch.from_numpy(x)).numpy()[0]
        o = session.run(None, {"images": x})[0][0]
        worst = max(worst, float(np.abs(o[4:] - t[4:]).max()))
        t_hit, o_hit = t[4:].max(0) >= conf, o[4:].max(0) >= conf
        both = t_hit & o_hit
        # a cell within float rounding of the threshold may fall either side (one 6e-6 from it
        # did, in a training run's validation export); others may flip in 1% of those above it
        at_threshold = np.abs(t[4:].max(0) - conf) <= 1e-4
        same_cells = ((t_hit ^ o_hit) & ~at_threshold).sum() <= 0.01 * max(both.sum(), 1)
        close = not both.any() or np.abs(o[:4, both] - t[:4, both]).max() <= 1.0
        agree += int(same_cells and close)
    return Parity(agree, samples, worst)

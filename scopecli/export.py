"""`scope export-onnx`: a training checkpoint -> the ScopeNet ONNX model `scope detect` runs.

The graph follows docs/scopenet-onnx.md (observation, h0, c0 -> logits, value, h1, c1,
counts) with a dynamic batch axis; metadata records grid, observation size and how the
policy was trained. After export, onnxruntime and torch must pick the same action on a set
of observations; the largest logit difference is reported. `--fp16` halves the file (weights
stored in half precision, computed in float32) if parity still holds.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
from onnx import numpy_helper

from scopecli.errors import ScopeError
from scopecli.model import ScopeNet
from scopecli.scopenet import INTERFACE


@dataclass
class Parity:
    same_actions: int
    total: int
    max_abs_diff: float


class _Interface(torch.nn.Module):
    def __init__(self, model: ScopeNet) -> None:
        super().__init__()
        self.model = model

    def forward(self, observation: torch.Tensor, h0: torch.Tensor, c0: torch.Tensor):
        return self.model(observation, h0, c0)


def load_checkpoint(path: Path) -> tuple[ScopeNet, dict]:
    if not path.is_file():
        raise ScopeError(f"{path}: no such checkpoint")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
        model = ScopeNet(ckpt["actions"], tuple(ckpt["obs_size"]), ckpt["variant"])
        model.load_state_dict(ckpt["model"])
    except (KeyError, RuntimeError, ValueError, OSError) as exc:
        raise ScopeError(f"{path}: not a scope train checkpoint ({str(exc).splitlines()[0][:120]})") from None
    return model.eval(), ckpt


def _fp16_weights(model: onnx.ModelProto) -> None:
    """Store float initializers as float16 with a Cast back to float32 before use."""
    graph = model.graph
    casts = []
    for init in list(graph.initializer):
        if init.data_type != onnx.TensorProto.FLOAT or len(init.dims) < 2:
            continue
        half = numpy_helper.from_array(numpy_helper.to_array(init).astype(np.float16), init.name + "_fp16")
        graph.initializer.remove(init)
        graph.initializer.append(half)
        casts.append(onnx.helper.make_node("Cast", [half.name], [init.name], to=onnx.TensorProto.FLOAT))
    for node in reversed(casts):
        graph.node.insert(0, node)


def export(checkpoint: Path, target: Path, fp16: bool = False, samples: int = 32) -> Parity:
    model, ckpt = load_checkpoint(checkpoint)
    w, h = ckpt["obs_size"]
    cfg = ckpt["config"]
    obs = torch.rand(2, 3, h, w)
    h0, c0 = model.initial_state(2)
    tmp = target.with_name(f".{target.stem}.partial.onnx")
    torch.onnx.export(_Interface(model), (obs, h0, c0), str(tmp), dynamo=False, opset_version=17,
                      input_names=["observation", "h0", "c0"], output_names=["logits", "value", "h1", "c1", "counts"],
                      dynamic_axes={"observation": {0: "batch"}, "h0": {1: "batch"}, "c0": {1: "batch"},
                                    "logits": {0: "batch"}, "value": {0: "batch"}, "h1": {1: "batch"},
                                    "c1": {1: "batch"}, "counts": {0: "batch"}})
    proto = onnx.load(str(tmp))
    if fp16:
        _fp16_weights(proto)
    meta = {"scope.interface": INTERFACE, "scope.grid": cfg["grid"], "scope.overlap": str(cfg["overlap"]),
            "scope.observation": f"{w}x{h}", "scope.model": ckpt["variant"], "scope.reward": cfg["reward"],
            "scope.zoom_cost": str(cfg["zoom_cost"]), "scope.containment": str(cfg["containment"]),
            "scope.training_data": json.dumps(list(cfg["data"])), "scope.steps": str(ckpt["env_steps"]),
            "scope.updates": str(ckpt["update"]), "scope.date": ckpt["date"]}
    for key, value in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(proto, str(tmp))
    parity = check_parity(model, tmp, (w, h), samples)
    if parity.same_actions != parity.total:
        tmp.unlink()
        raise ScopeError(f"{checkpoint}: exported model disagrees with torch on {parity.total - parity.same_actions} "
                         f"of {parity.total} actions (max logit diff {parity.max_abs_diff:.2e}); nothing written")
    tmp.replace(target)
    return parity


def check_parity(model: ScopeNet, onnx_path: Path, obs_size: tuple[int, int], samples: int = 32) -> Parity:
    """Run both on the same observation sequence (LSTM state carried), compare actions."""
    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    th, tc = model.initial_state(1)
    oh, oc = th.numpy(), tc.numpy()
    same, worst = 0, 0.0
    for _ in range(samples):
        x = rng.random((1, 3, obs_size[1], obs_size[0]), dtype=np.float32)
        with torch.no_grad():
            t_logits, _, th, tc, _ = model(torch.from_numpy(x), th, tc)
        o_logits, oh, oc = session.run(["logits", "h1", "c1"], {"observation": x, "h0": oh, "c0": oc})
        same += int(np.argmax(o_logits) == int(t_logits.argmax()))
        worst = max(worst, float(np.abs(o_logits - t_logits.numpy()).max()))
    return Parity(same, samples, worst)

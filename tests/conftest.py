"""Shared fixtures: paths into ../shared (skipped when absent), small ONNX model builders, and
real video files written by the tests."""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

import cv2
import numpy as np
import pytest

SHARED = Path(os.environ.get("SCOPE_SHARED", Path(__file__).resolve().parents[1].parent / "shared"))
YOLOX = SHARED / "models" / "yolox_nano" / "yolox_nano.onnx"
FASTESTDET = SHARED / "models" / "fastestdet" / "FastestDet.onnx"
KIT_MOS = SHARED / "data" / "aerial-cars" / "kit-ais" / "MOS"


def records(result) -> list[dict]:
    """The JSON lines `scope detect` printed on stdout."""
    return [json.loads(line) for line in result.stdout.splitlines() if line.startswith("{")]


def free_port() -> int:
    """A local TCP port nothing listens on (bound, then let go)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"{path} not found: ../shared (real models and aerial data) is absent")
    return path


def constant_model(path: Path, outputs: dict[str, np.ndarray], input_shape=(1, 3, 64, 64),
                   metadata: dict[str, str] | None = None, gains: dict[str, np.ndarray] | None = None,
                   input_name: str = "images", input_type: str = "float") -> Path:
    """A real ONNX model whose float outputs are `value + gain * mean(image)`.

    With no gain the outputs are fixed tensors built to known boxes; a gain makes them depend
    on each image's brightness, so a batched call must keep images apart. `input_type`
    "uint8" makes a model that takes 8-bit images.
    """
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    elem = {"float": TensorProto.FLOAT, "uint8": TensorProto.UINT8}[input_type]
    nodes = [helper.make_node("Cast", [input_name], ["pixels"], to=TensorProto.FLOAT),
             helper.make_node("ReduceMean", ["pixels", "axes"], ["mean"], keepdims=1)]
    inits = [numpy_helper.from_array(np.array([1, 2, 3], np.int64), "axes")]
    outs = []
    for name, value in outputs.items():
        inits.append(numpy_helper.from_array(value, f"{name}_value"))
        if np.issubdtype(value.dtype, np.floating):
            gain = (gains or {}).get(name, np.zeros_like(value))
            inits += [numpy_helper.from_array(gain.astype(np.float32), f"{name}_gain"),
                      numpy_helper.from_array(np.array([-1] + [1] * (value.ndim - 1), np.int64), f"{name}_shape")]
            nodes += [helper.make_node("Reshape", ["mean", f"{name}_shape"], [f"{name}_m"]),
                      helper.make_node("Mul", [f"{name}_m", f"{name}_gain"], [f"{name}_g"]),
                      helper.make_node("Add", [f"{name}_value", f"{name}_g"], [name])]
            shape = ["batch" if isinstance(input_shape[0], str) else 1, *value.shape[1:]]
        else:
            nodes.append(helper.make_node("Identity", [f"{name}_value"], [name]))
            shape = list(value.shape)
        outs.append(helper.make_tensor_value_info(name, helper.np_dtype_to_tensor_dtype(value.dtype), shape))
    graph = helper.make_graph(nodes, "constant", [helper.make_tensor_value_info(input_name, elem, list(input_shape))],
                              outs, inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    for k, v in (metadata or {}).items():
        entry = model.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.save(model, str(path))
    return path


def scopenet_model(path: Path, bias: np.ndarray, channel_gain: np.ndarray, obs=(64, 36), grid="2x3",
                   hidden: int = 8, cells: np.ndarray | None = None) -> Path:
    """A real ONNX policy with the ScopeNet interface: logits = bias + channel_gain @ channel means
    of the observation; h1 = h0 + 1 (so carried state is visible), c1 = c0; with `cells`
    (H/8, W/8), also that constant per-cell map, as model D exports it."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    f = TensorProto.FLOAT
    inputs = [helper.make_tensor_value_info("observation", f, [1, 3, obs[1], obs[0]]),
              helper.make_tensor_value_info("h0", f, [1, 1, hidden]), helper.make_tensor_value_info("c0", f, [1, 1, hidden])]
    n = len(bias)
    outputs = [helper.make_tensor_value_info("logits", f, [1, n]), helper.make_tensor_value_info("value", f, [1, 1]),
               helper.make_tensor_value_info("h1", f, [1, 1, hidden]), helper.make_tensor_value_info("c1", f, [1, 1, hidden])]
    inits = [numpy_helper.from_array(np.array([2, 3], np.int64), "axes"),
             numpy_helper.from_array(channel_gain.astype(np.float32).T, "gain"),  # (3, n)
             numpy_helper.from_array(bias.astype(np.float32)[None], "bias"),
             numpy_helper.from_array(np.ones((1, 1, hidden), np.float32), "one"),
             numpy_helper.from_array(np.zeros((1, 1), np.float32), "v")]
    nodes = [helper.make_node("ReduceMean", ["observation", "axes"], ["means"], keepdims=0),  # (1, 3)
             helper.make_node("MatMul", ["means", "gain"], ["mg"]), helper.make_node("Add", ["mg", "bias"], ["logits"]),
             helper.make_node("Identity", ["v"], ["value"]), helper.make_node("Add", ["h0", "one"], ["h1"]),
             helper.make_node("Identity", ["c0"], ["c1"])]
    if cells is not None:
        outputs.append(helper.make_tensor_value_info("cells", f, [1, *cells.shape]))
        inits.append(numpy_helper.from_array(cells.astype(np.float32)[None], "cell_map"))
        nodes.append(helper.make_node("Identity", ["cell_map"], ["cells"]))
    model = helper.make_model(helper.make_graph(nodes, "scopenet", inputs, outputs, inits),
                              opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    for k, v in {"scope.interface": "scopenet/1", "scope.grid": grid, "scope.observation": f"{obs[0]}x{obs[1]}"}.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.save(model, str(path))
    return path


def write_video(path: Path, frames: int = 12, size=(320, 240), fourcc="mp4v", grey=False, flat: bool = False) -> Path:
    """A real video file: blurred noise (or, `flat`, mid-grey, which encodes to almost nothing)."""
    rng = np.random.default_rng(0)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 10, size, not grey)
    for _ in range(frames):
        shape = (size[1], size[0]) if grey else (size[1], size[0], 3)
        image = np.full(shape, 128, np.uint8) if flat else rng.integers(0, 255, shape, dtype=np.uint8)
        writer.write(image if flat else cv2.GaussianBlur(image, (0, 0), 2))
    writer.release()
    return path


@pytest.fixture(scope="session")
def detector(tmp_path_factory):
    """An ultralytics-layout model that finds one car near the centre of every image."""
    out = np.zeros((1, 6, 84), np.float32)
    out[0, :, 40] = [32, 32, 12, 8, 0.9, 0.1]
    return constant_model(tmp_path_factory.mktemp("det") / "det.onnx", {"output0": out},
                          metadata={"names": "{0: 'car', 1: 'truck'}"})


@pytest.fixture(scope="session")
def unseen(tmp_path_factory):
    """A procedural scene of a seed no shipped model trained on."""
    from scopecli.data.datasets import open_dataset
    from scopecli.data.synth import ProceduralScene, write_visdrone

    root = tmp_path_factory.mktemp("unseen")
    write_visdrone(root, "seed-9", ProceduralScene(1920, 1080, 60, seed=9, roads=True, frames_hint=150), 150, video=False)
    return open_dataset(root)[0]

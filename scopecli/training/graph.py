"""Rewrites of an exported ONNX graph, applied by `scope export-onnx` after torch's exporter.

Each keeps the function (outputs equal up to float rounding) and exists because onnxruntime
does not do it itself:

- `fold_channel_order`: model D's trunk reads RGB and the observation is BGR, so the graph
  starts with a Gather that reorders the channels, a copy of the whole view per frame. The
  convolutions that read it take the reordered weights instead.
- `pad_concat_convs`: onnxruntime's blocked (NCHWc) convolution kernels need input channels in
  multiples of 8. Model D's cell head reads 55 (detector features, class scores, three mark
  channels) and ran in the generic kernel: 4.0 of the policy's 20.7 ms on one core. Copies of
  a one-channel input, with zero weights, bring it to 56.
- `fp16_weights` (`--fp16`): weights stored in half precision, computed in float32.
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import numpy_helper

BLOCK = 8  # channels per block of onnxruntime's NCHWc kernels


def _consumers(graph: onnx.GraphProto, name: str) -> list[onnx.NodeProto]:
    return [n for n in graph.node if name in n.input]


def _constant(graph: onnx.GraphProto, name: str) -> np.ndarray | None:
    for init in graph.initializer:
        if init.name == name:
            return numpy_helper.to_array(init)
    for node in graph.node:
        if node.op_type == "Constant" and node.output[0] == name:
            return numpy_helper.to_array(onnx.helper.get_attribute_value(node.attribute[0]))
    return None


def _attribute(node: onnx.NodeProto, name: str, default: object) -> object:
    return next((onnx.helper.get_attribute_value(a) for a in node.attribute if a.name == name), default)


def _set_initializer(graph: onnx.GraphProto, name: str, value: np.ndarray) -> None:
    init = next(i for i in graph.initializer if i.name == name)
    init.CopyFrom(numpy_helper.from_array(value.astype(numpy_helper.to_array(init).dtype), name))


def _drop_unused(graph: onnx.GraphProto, name: str) -> None:
    """Remove the constant `name` once nothing reads it."""
    if _consumers(graph, name):
        return
    for node in [n for n in graph.node if n.op_type == "Constant" and n.output[0] == name]:
        graph.node.remove(node)
    for init in [i for i in graph.initializer if i.name == name]:
        graph.initializer.remove(init)


def fold_channel_order(model: onnx.ModelProto) -> int:
    """Fold a Gather that permutes a graph input's channels into the convolutions it feeds
    (conv(x[:, p], W) = conv(x, W') with W'[:, p[j]] = W[:, j]). Returns how many it folded."""
    graph = model.graph
    weights = {i.name for i in graph.initializer}
    inputs, outputs = {i.name for i in graph.input}, {o.name for o in graph.output}
    folded = 0
    for gather in [n for n in graph.node if n.op_type == "Gather" and n.input[0] in inputs]:
        order = _constant(graph, gather.input[1])
        readers = _consumers(graph, gather.output[0])
        if (order is None or order.ndim != 1 or sorted(order.tolist()) != list(range(len(order)))
                or _attribute(gather, "axis", 0) != 1 or gather.output[0] in outputs
                or not readers or any(n.op_type != "Conv" or n.input[0] != gather.output[0] or n.input[1] not in weights
                                      or _attribute(n, "group", 1) != 1 for n in readers)):
            continue
        for conv in readers:
            w = _constant(graph, conv.input[1])
            permuted = np.empty_like(w)
            permuted[:, order] = w
            _set_initializer(graph, conv.input[1], permuted)
            conv.input[0] = gather.input[0]
        graph.node.remove(gather)
        _drop_unused(graph, gather.input[1])
        folded += 1
    return folded


def pad_concat_convs(model: onnx.ModelProto) -> int:
    """Bring convolutions over a channel concatenation to a multiple of BLOCK input channels:
    the Concat repeats one of its one-channel inputs, and the weights of the copies are zero.
    Returns how many convolutions it padded."""
    graph = model.graph
    inferred = onnx.shape_inference.infer_shapes(model).graph
    channels = {v.name: v.type.tensor_type.shape.dim[1].dim_value
                for v in [*inferred.value_info, *inferred.input, *inferred.output]
                if len(v.type.tensor_type.shape.dim) > 1}
    weights, outputs = {i.name for i in graph.initializer}, {o.name for o in graph.output}
    producers = {o: n for n in graph.node for o in n.output}
    padded = 0
    for conv in [n for n in graph.node if n.op_type == "Conv" and n.input[1] in weights and _attribute(n, "group", 1) == 1]:
        concat = producers.get(conv.input[0])
        w = _constant(graph, conv.input[1])
        missing = -w.shape[1] % BLOCK
        single = [name for name in (concat.input if concat is not None else []) if channels.get(name) == 1]
        if (not missing or concat is None or concat.op_type != "Concat" or _attribute(concat, "axis", 0) != 1
                or not single or len(_consumers(graph, concat.output[0])) != 1
                or concat.output[0] in outputs):
            continue
        concat.input.extend([single[-1]] * missing)
        _set_initializer(graph, conv.input[1], np.concatenate([w, np.zeros((w.shape[0], missing, *w.shape[2:]), w.dtype)], 1))
        padded += 1
    return padded


def optimise(model: onnx.ModelProto) -> None:
    """The function-preserving rewrites above, in place (a graph already rewritten is left as is)."""
    fold_channel_order(model)
    pad_concat_convs(model)


def fp16_weights(model: onnx.ModelProto) -> None:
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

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
- `fold_space_to_depth`: YOLOX's stem (Focus) slices the image into its four pixel phases,
  stacks them as 12 channels at half the resolution and convolves them. onnxruntime turns
  that into a SpaceToDepth, a channel Gather and a reorder into its blocked layout before a
  convolution of 12 (padded to 16) channels: on one core of a CPU with AVX2 alone, 12.6 of
  the shipped detector's 58.1 ms; with AVX-512, 7.4 of 46.6 (profiled). The same function is
  one convolution of the 3-channel image with a kernel twice as large and stride 2, which
  onnxruntime runs straight from the image: 50.3 ms a call on the first, 5.2 of 45.4 on the
  second.
- `chain_max_pools`: YOLOX's SPP block max-pools one map at 5x5, 9x9 and 13x13. A 9x9 max is
  a 5x5 max of the 5x5 max, and a 13x13 one a 5x5 of that (YOLOv5's SPPF): 0.14 ms of pooling
  where it was 0.53 (AVX-512).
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


def _remove_dead(graph: onnx.GraphProto) -> None:
    """Drop nodes (and then constants) whose outputs nothing reads."""
    while True:
        read = {name for n in graph.node for name in n.input} | {o.name for o in graph.output}
        dead = [n for n in graph.node if not any(o in read for o in n.output)]
        if not dead:
            break
        for node in dead:
            graph.node.remove(node)
    read = {name for n in graph.node for name in n.input} | {o.name for o in graph.output}
    for init in [i for i in graph.initializer if i.name not in read]:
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
        _remove_dead(graph)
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


def phases_to_kernel(w: np.ndarray, phases: list[tuple[int, int]]) -> np.ndarray:
    """The weights of a convolution over four stacked pixel phases ((row, col) each, in stacking
    order) as those of one convolution of the source with a kernel twice as large, stride 2."""
    out, stacked, kh, kw = w.shape
    per = stacked // 4
    wide = np.zeros((out, per, 2 * kh, 2 * kw), w.dtype)
    for k, (row, col) in enumerate(phases):
        wide[:, :, row::2, col::2] = w[:, k * per:(k + 1) * per]
    return wide


def kernel_to_phases(wide: np.ndarray, phases: list[tuple[int, int]]) -> np.ndarray:
    """The inverse of `phases_to_kernel`: a folded stem's weights back over the stacked phases."""
    return np.concatenate([wide[:, :, row::2, col::2] for row, col in phases], 1)


def _phase(graph: onnx.GraphProto, producers: dict[str, onnx.NodeProto], name: str) -> tuple[str, int, int] | None:
    """(source, row, col) when `name` is source[:, :, row::2, col::2] made by Slice nodes on the
    two spatial axes (torch's `x[..., row::2, col::2]`), else None."""
    starts: dict[int, int] = {}
    node = producers.get(name)
    while node is not None and node.op_type == "Slice":
        begin, end = (_constant(graph, node.input[i]) for i in (1, 2))
        axes = _constant(graph, node.input[3]) if len(node.input) > 3 and node.input[3] else None
        steps = _constant(graph, node.input[4]) if len(node.input) > 4 and node.input[4] else None
        if begin is None or end is None or (len(node.input) > 3 and node.input[3] and axes is None):
            return None
        axes = np.arange(len(begin)) if axes is None else axes
        steps = np.ones(len(begin), np.int64) if steps is None else steps
        for axis, b, e, step in zip(axes.tolist(), begin.tolist(), end.tolist(), steps.tolist()):
            if axis not in (2, 3) or axis in starts or b not in (0, 1) or step != 2 or e < 2**31 - 1:
                return None
            starts[axis] = b
        source, node = node.input[0], producers.get(node.input[0])
    return (source, starts[2], starts[3]) if len(starts) == 2 else None


def fold_space_to_depth(model: onnx.ModelProto) -> int:
    """Fold a Focus stem (the four pixel phases of a tensor stacked as channels, then a
    convolution) into one convolution of the tensor: a phase (r, c) of channel ch seen at
    kernel offset (i, j) is the pixel at offset (2i + r, 2j + c) of a kernel twice as large,
    with stride 2 and twice the padding. Returns how many it folded."""
    graph = model.graph
    producers = {o: n for n in graph.node for o in n.output}
    weights, outputs = {i.name for i in graph.initializer}, {o.name for o in graph.output}
    folded = 0
    for concat in [n for n in graph.node if n.op_type == "Concat" and _attribute(n, "axis", 0) == 1]:
        phases = [_phase(graph, producers, name) for name in concat.input]
        readers = _consumers(graph, concat.output[0])
        if (len(phases) != 4 or None in phases or len({p[0] for p in phases}) != 1
                or sorted(p[1:] for p in phases) != [(0, 0), (0, 1), (1, 0), (1, 1)]
                or concat.output[0] in outputs or not readers
                or any(n.op_type != "Conv" or n.input[0] != concat.output[0] or n.input[1] not in weights
                       or _attribute(n, "group", 1) != 1 or list(_attribute(n, "strides", [1, 1])) != [1, 1]
                       or list(_attribute(n, "dilations", [1, 1])) != [1, 1]
                       or _attribute(n, "auto_pad", b"NOTSET") not in (b"NOTSET", "NOTSET") for n in readers)):
            continue
        for conv in readers:
            wide = phases_to_kernel(_constant(graph, conv.input[1]), [p[1:] for p in phases])
            _set_initializer(graph, conv.input[1], wide)
            pads = [2 * p for p in _attribute(conv, "pads", [0, 0, 0, 0])]
            del conv.attribute[:]
            conv.attribute.extend([onnx.helper.make_attribute("kernel_shape", list(wide.shape[2:])),
                                   onnx.helper.make_attribute("strides", [2, 2]),
                                   onnx.helper.make_attribute("pads", pads)])
            conv.input[0] = phases[0][0]
        _remove_dead(graph)
        producers = {o: n for n in graph.node for o in n.output}
        folded += 1
    return folded


def _square_pool(node: onnx.NodeProto) -> int | None:
    """The side of a stride-1, same-size, square max pool of one output, else None."""
    k = list(_attribute(node, "kernel_shape", []))
    if (node.op_type != "MaxPool" or len(node.output) != 1 or len(k) != 2 or k[0] != k[1] or k[0] % 2 == 0
            or list(_attribute(node, "strides", [1, 1])) != [1, 1] or list(_attribute(node, "dilations", [1, 1])) != [1, 1]
            or list(_attribute(node, "pads", [0, 0, 0, 0])) != [k[0] // 2] * 4 or _attribute(node, "ceil_mode", 0)
            or _attribute(node, "auto_pad", b"NOTSET") not in (b"NOTSET", "NOTSET")):
        return None
    return k[0]


def chain_max_pools(model: onnx.ModelProto) -> int:
    """Max pools of one tensor at sides k, 2k - 1, 3k - 2, ... read it through the pool before
    them, each with side k (a max over a window is the max of the maxes over the windows it is
    made of; windows cut by the border stay the same). Returns how many pools it rewired."""
    graph = model.graph
    rewired = 0
    for source in {n.input[0] for n in graph.node if n.op_type == "MaxPool"}:
        pools = sorted(((side, n) for n in graph.node if n.op_type == "MaxPool" and n.input[0] == source
                        and (side := _square_pool(n)) is not None), key=lambda pool: pool[0])
        if len(pools) < 2:
            continue
        k = pools[0][0]
        if [side for side, _ in pools] != [k + i * (k - 1) for i in range(len(pools))]:
            continue
        for (_, before), (_, pool) in zip(pools, pools[1:]):
            pool.input[0] = before.output[0]
            kept = [a for a in pool.attribute if a.name not in ("kernel_shape", "pads")]
            del pool.attribute[:]
            pool.attribute.extend([*kept, onnx.helper.make_attribute("kernel_shape", [k, k]),
                                   onnx.helper.make_attribute("pads", [k // 2] * 4)])
            rewired += 1
    if rewired:  # a pool now reads one defined after it
        _sort_nodes(graph)
    return rewired


def _sort_nodes(graph: onnx.GraphProto) -> None:
    """Put the nodes in an order where each comes after what it reads (ONNX requires it),
    moving only those that came too early: the rest keep their order (`yolox_net.from_onnx`
    reads the convolutions in graph order)."""
    made = {i.name for i in graph.input} | {i.name for i in graph.initializer} | {""}
    todo, ordered = list(graph.node), []
    while todo:
        left = []
        for node in todo:
            if all(name in made for name in node.input):
                ordered.append(node)
                made.update(node.output)
            else:
                left.append(node)
        if len(left) == len(todo):
            raise ValueError("the graph has a cycle")
        todo = left
    del graph.node[:]
    graph.node.extend(ordered)


def optimise(model: onnx.ModelProto) -> None:
    """The function-preserving rewrites above, in place (a graph already rewritten is left as is)."""
    fold_channel_order(model)
    pad_concat_convs(model)
    fold_space_to_depth(model)
    chain_max_pools(model)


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

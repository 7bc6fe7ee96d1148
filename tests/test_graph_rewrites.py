"""The graph rewrites `scope export-onnx` applies: same outputs, the shapes onnxruntime's fast
kernels need, and the shipped policy already rewritten."""

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

import onnxruntime as ort  # noqa: E402

from scopecli.cli import main  # noqa: E402
from scopecli.data.synth import ProceduralScene  # noqa: E402
from scopecli.policies import observation  # noqa: E402
from scopecli.policies.scopenet import shipped_policy  # noqa: E402
from scopecli.training import graph  # noqa: E402
from scopecli.training.export import _Interface  # noqa: E402
from scopecli.training.policy_net import ScopeNet  # noqa: E402

OBS = (96, 54)
WEIGHTS = Path(__file__).resolve().parents[1] / "weights_export"


@pytest.fixture(scope="module")
def raw_policy(tmp_path_factory):
    """A model D policy as torch's exporter writes it, before any rewrite (an earlier
    version's export), with the metadata `scope detect` reads: the shipped detector's trunk
    (so that its features, and the outputs, depend on every channel), a fresh head."""
    torch.manual_seed(0)
    model = ScopeNet(7, OBS, "D")
    model.load_trunk(torch.load(WEIGHTS / "vehicle-net.pt", weights_only=True)["model"])
    model.eval()
    path = tmp_path_factory.mktemp("raw") / "raw.onnx"
    h0, c0 = model.initial_state(1)
    torch.onnx.export(_Interface(model), (torch.rand(1, 3, OBS[1], OBS[0]), h0, c0), str(path), dynamo=False,
                      opset_version=17, input_names=["observation", "h0", "c0"],
                      output_names=["logits", "value", "h1", "c1", "counts", "cells"])
    proto = onnx.load(str(path))
    for key, value in {"scope.interface": "scopenet/1", "scope.grid": "2x3", "scope.observation": "96x54"}.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(proto, str(path))
    return path


def _views(n: int = 4) -> np.ndarray:
    """Marked observations of a procedural scene, channels first, as `scope detect` feeds them."""
    scene = ProceduralScene(384, 216, 12, seed=3, size_range=(14, 24), roads=True, frames_hint=n)
    views = [observation.render(frame, truth.xyxy[::2], OBS) for frame, truth in scene.frames(n)]
    return np.stack(views).transpose(0, 3, 1, 2).astype(np.float32) / 255


def _run(path, x: np.ndarray) -> list[np.ndarray]:
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    h = np.zeros((1, 1, int(session.get_inputs()[1].shape[2])), np.float32)
    c, out = h.copy(), []
    for frame in x:
        logits, h, c, cells = session.run(["logits", "h1", "c1", "cells"], {"observation": frame[None], "h0": h, "c0": c})
        out += [logits, cells]
    return out


def _readers_of_observation(proto) -> list[str]:
    return [n.op_type for n in proto.graph.node if "observation" in n.input]


def _conv_inputs(proto) -> list[int]:
    weights = {i.name: list(i.dims) for i in proto.graph.initializer}
    return [weights[n.input[1]][1] for n in proto.graph.node if n.op_type == "Conv" and n.input[1] in weights]


@pytest.mark.slow
def test_export_onnx_rewrites_an_exported_policy_to_the_same_function(raw_policy, tmp_path):
    target = tmp_path / "policy.onnx"
    result = CliRunner().invoke(main, ["export-onnx", str(raw_policy), "-o", str(target)])
    assert result.exit_code == 0, result.output
    parity = json.loads(result.stdout)
    assert parity["agree"] == parity["checked"] and parity["max_abs_diff"] < 1e-4
    before, after = onnx.load(str(raw_policy)), onnx.load(str(target))
    # the channel reorder the trunk needed is gone into the first convolution's weights
    assert _readers_of_observation(before).count("Gather") == 4 and _readers_of_observation(after).count("Gather") == 3
    # the cell head's first convolution reads 48 + 4 + 3 channels, padded to a multiple of 8
    assert 55 in _conv_inputs(before) and 55 not in _conv_inputs(after) and 56 in _conv_inputs(after)
    assert {p.key: p.value for p in after.metadata_props} == {p.key: p.value for p in before.metadata_props}
    x = _views()
    for a, b in zip(_run(raw_policy, x), _run(target, x)):
        np.testing.assert_allclose(b, a, atol=1e-5, rtol=1e-5)
        assert a.argmax() == b.argmax()
    # `scope detect` runs it
    from conftest import write_video

    clip = write_video(tmp_path / "c.mp4", frames=4, size=(192, 108))
    ran = CliRunner().invoke(main, ["detect", str(clip), "-o", str(tmp_path / "o"), "--policy", "scopenet",
                                    "--policy-model", str(target), "-q", "--no-video"])
    assert ran.exit_code == 0, ran.output


def test_a_rewritten_model_is_left_as_it_is(raw_policy):
    proto = onnx.load(str(raw_policy))
    assert graph.fold_channel_order(proto) == 1 and graph.pad_concat_convs(proto) == 1
    assert graph.fold_channel_order(proto) == 0 and graph.pad_concat_convs(proto) == 0


def test_the_shipped_policy_has_the_rewrites():
    path = shipped_policy()
    assert path is not None
    proto = onnx.load(str(path))
    assert graph.fold_channel_order(proto) == 0 and graph.pad_concat_convs(proto) == 0
    assert all(c % graph.BLOCK == 0 for c in _conv_inputs(proto) if c > 3)


def test_a_rewrite_that_changed_the_function_is_refused_and_nothing_written(raw_policy, tmp_path, monkeypatch):
    def reversed_weights(model):  # a wrong fold: the weights reordered but the Gather kept
        init = next(i for i in model.graph.initializer if list(i.dims[1:2]) == [3])
        w = onnx.numpy_helper.to_array(init)
        init.CopyFrom(onnx.numpy_helper.from_array(w[:, ::-1].copy(), init.name))

    monkeypatch.setattr(graph, "optimise", reversed_weights)
    target = tmp_path / "bad.onnx"
    result = CliRunner().invoke(main, ["export-onnx", str(raw_policy), "-o", str(target)])
    assert result.exit_code == 2 and "differs on" in result.stderr and "nothing written" in result.stderr
    assert not target.exists() and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("content", [b"not onnx", b""])
def test_a_file_that_is_no_onnx_model_is_a_one_line_error(tmp_path, content):
    bad = tmp_path / "old.onnx"
    bad.write_bytes(content)
    result = CliRunner().invoke(main, ["export-onnx", str(bad), "-o", str(tmp_path / "new.onnx")])
    assert result.exit_code == 2 and "not an ONNX model" in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "new.onnx").exists()


def test_a_model_with_other_than_float_inputs_is_refused_in_one_line(tmp_path):
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("images", TensorProto.UINT8, [1, 3, 8, 8])
    y = helper.make_tensor_value_info("out", TensorProto.UINT8, [1, 3, 8, 8])
    model = helper.make_model(helper.make_graph([helper.make_node("Identity", ["images"], ["out"])], "g", [x], [y]),
                              opset_imports=[helper.make_opsetid("", 17)])
    source = tmp_path / "u8.onnx"
    onnx.save(model, str(source))
    result = CliRunner().invoke(main, ["export-onnx", str(source), "-o", str(tmp_path / "new.onnx")])
    assert result.exit_code == 2 and "images (tensor(uint8))" in result.stderr
    assert not (tmp_path / "new.onnx").exists()


def test_the_rewrite_refuses_to_replace_its_own_source(raw_policy):
    before = raw_policy.read_bytes()
    result = CliRunner().invoke(main, ["export-onnx", str(raw_policy), "-o", str(raw_policy)])
    assert result.exit_code == 2 and "its own source" in result.stderr
    assert raw_policy.read_bytes() == before


class _Stacked(torch.nn.Module):
    """A Focus stem as YOLOX's: an image's four pixel phases stacked as channels, read by
    convolutions (and by `extra`, when given, by something else too)."""

    def __init__(self, phases, extra: bool = False) -> None:
        super().__init__()
        self.phases, self.extra = phases, extra
        self.convs = torch.nn.ModuleList([torch.nn.Conv2d(12, 16, 3, 1, 1), torch.nn.Conv2d(12, 8, 1)])

    def forward(self, x):
        s = torch.cat([x[..., r::2, c::2] for r, c in self.phases], 1)
        return tuple(conv(s) for conv in self.convs) + ((s.mean((2, 3)),) if self.extra else ())


def _exported(module, path) -> onnx.ModelProto:
    torch.manual_seed(0)
    module.eval()
    torch.onnx.export(module, (torch.rand(1, 3, 64, 96),), str(path), dynamo=False, opset_version=17,
                      input_names=["images"])
    return onnx.load(str(path))


def _outputs(proto, x: np.ndarray) -> list[np.ndarray]:
    session = ort.InferenceSession(proto.SerializeToString(), providers=["CPUExecutionProvider"])
    return session.run(None, {"images": x})


@pytest.mark.parametrize("phases", [((0, 0), (1, 0), (0, 1), (1, 1)), ((1, 1), (0, 1), (0, 0), (1, 0))])
def test_a_focus_stem_becomes_strided_convolutions_of_the_image(tmp_path, phases):
    proto = _exported(_Stacked(phases), tmp_path / "focus.onnx")
    x = np.random.default_rng(1).random((1, 3, 64, 96), dtype=np.float32)
    before = _outputs(proto, x)
    assert graph.fold_space_to_depth(proto) == 1
    ops = [n.op_type for n in proto.graph.node]
    assert ops == ["Conv", "Conv"]  # slices, concat and their constants gone
    for conv, kernel in zip(proto.graph.node, ([6, 6], [2, 2])):
        attrs = {a.name: list(onnx.helper.get_attribute_value(a)) for a in conv.attribute}
        assert conv.input[0] == "images" and attrs["kernel_shape"] == kernel and attrs["strides"] == [2, 2]
    for a, b in zip(before, _outputs(proto, x)):
        np.testing.assert_allclose(b, a, atol=1e-5)
    assert graph.fold_space_to_depth(proto) == 0


def test_a_phase_stack_read_by_more_than_convolutions_is_left_as_it_is(tmp_path):
    proto = _exported(_Stacked(((0, 0), (1, 0), (0, 1), (1, 1)), extra=True), tmp_path / "focus.onnx")
    assert graph.fold_space_to_depth(proto) == 0 and "Concat" in [n.op_type for n in proto.graph.node]


def test_a_stack_of_other_slices_is_left_as_it_is(tmp_path):
    proto = _exported(_Stacked(((0, 0), (1, 0), (0, 1), (0, 0))), tmp_path / "twice.onnx")  # a phase twice
    assert graph.fold_space_to_depth(proto) == 0


def test_a_folded_kernel_unfolds_to_the_weights_it_came_from():
    from scopecli.training.yolox_net import FOCUS_PHASES

    w = np.random.default_rng(2).random((16, 12, 3, 3), dtype=np.float32)
    wide = graph.phases_to_kernel(w, list(FOCUS_PHASES))
    assert wide.shape == (16, 3, 6, 6)
    np.testing.assert_array_equal(graph.kernel_to_phases(wide, list(FOCUS_PHASES)), w)


class _Pools(torch.nn.Module):
    """YOLOX's SPP: one map max-pooled at several sides, stacked."""

    def __init__(self, sides) -> None:
        super().__init__()
        self.pools = torch.nn.ModuleList(torch.nn.MaxPool2d(k, 1, k // 2) for k in sides)

    def forward(self, x):
        return torch.cat([x] + [pool(x) for pool in self.pools], 1)


def _pool_sides(proto) -> list[int]:
    return [list(onnx.helper.get_attribute_value(a))[0] for n in proto.graph.node if n.op_type == "MaxPool"
            for a in n.attribute if a.name == "kernel_shape"]


def test_max_pools_of_growing_sides_become_a_chain_of_the_smallest(tmp_path):
    proto = _exported(_Pools((13, 5, 9)), tmp_path / "spp.onnx")
    x = np.random.default_rng(3).standard_normal((1, 3, 64, 96)).astype(np.float32)
    before = _outputs(proto, x)
    others = [n.name for n in proto.graph.node if n.op_type != "MaxPool"]
    assert graph.chain_max_pools(proto) == 2 and _pool_sides(proto) == [5, 5, 5]
    assert [n.name for n in proto.graph.node if n.op_type != "MaxPool"] == others  # only the pools moved
    onnx.checker.check_model(proto)
    np.testing.assert_array_equal(_outputs(proto, x)[0], before[0])  # the border included, exactly
    assert graph.chain_max_pools(proto) == 0


@pytest.mark.parametrize("sides", [(5, 7), (5, 13)])
def test_max_pools_that_are_no_chain_are_left_as_they_are(tmp_path, sides):
    proto = _exported(_Pools(sides), tmp_path / "spp.onnx")
    assert graph.chain_max_pools(proto) == 0 and _pool_sides(proto) == list(sides)


def test_two_pools_of_one_side_are_no_chain():
    h = onnx.helper
    pools = [h.make_node("MaxPool", ["x"], [f"p{i}"], kernel_shape=[5, 5], pads=[2, 2, 2, 2]) for i in range(2)]
    proto = h.make_model(h.make_graph([*pools, h.make_node("Concat", ["p0", "p1"], ["y"], axis=1)], "pools",
                                      [h.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1, 2, 8, 8])],
                                      [h.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [1, 4, 8, 8])]))
    assert graph.chain_max_pools(proto) == 0 and [n.input[0] for n in proto.graph.node[:2]] == ["x", "x"]


def test_the_shipped_detector_has_the_rewrites():
    from scopecli.core.shipped import shipped_model

    proto = onnx.load(str(shipped_model()))
    assert graph.fold_space_to_depth(proto) == 0 and graph.chain_max_pools(proto) == 0
    assert sorted(_pool_sides(proto)) == [5, 5, 5]
    first = next(n for n in proto.graph.node if n.op_type == "Conv")
    assert first.input[0] == "images" and not [n for n in proto.graph.node if n.op_type == "Slice" and "images" in n.input]

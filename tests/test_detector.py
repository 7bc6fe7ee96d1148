"""Each decoder on real ONNX graphs whose outputs encode known boxes, and the real models."""

import re

import numpy as np
import pytest

from scopecli.decoders import grid_points
from scopecli.detector import OnnxDetector
from scopecli.errors import ScopeError

from conftest import FASTESTDET, YOLOX, constant_model, need

NAMES = "{0: 'car', 1: 'truck', 2: 'bus'}"


def logit(p):
    return np.log(p / (1 - p))


def test_yolox_raw_head_is_decoded_with_grids_and_top_left_letterbox(tmp_path):
    cells, stride = grid_points(64, 64)
    out = np.zeros((1, len(cells), 85), np.float32)
    k = np.flatnonzero((cells[:, 0] == 3) & (cells[:, 1] == 2) & (stride[:, 0] == 8))[0]
    out[0, k, :4] = [0.5, 0.5, np.log(2), np.log(1)]  # centre (28, 20), 16 x 8 at stride 8: y 16..24
    out[0, k, 4], out[0, k, 5 + 2] = 0.9, 0.8
    det = OnnxDetector(constant_model(tmp_path / "m.onnx", {"output": out}), conf=0.5)
    assert det.format == "yolox"
    (found,) = det([np.zeros((128, 128, 3), np.uint8)])  # r = 0.5: boxes double
    np.testing.assert_allclose(found.xyxy, [[40, 32, 72, 48]], atol=1e-4)
    assert found.confidence[0] == pytest.approx(0.72) and found.class_id[0] == 2


def test_yolov5_decoded_head_with_centred_letterbox(tmp_path):
    out = np.zeros((1, 3 * 84, 8), np.float32)
    out[0, 7] = [32, 32, 20, 10, 0.9, 0.1, 0.95, 0.2]
    det = OnnxDetector(constant_model(tmp_path / "m.onnx", {"output0": out}), conf=0.5, labels=None)
    assert det.format == "yolov5"
    (found,) = det([np.zeros((64, 128, 3), np.uint8)])  # r = 0.5, 16 px padding above
    np.testing.assert_allclose(found.xyxy, [[44, 22, 84, 42]], atol=1e-4)
    assert found.class_id.tolist() == [1]


def test_ultralytics_channels_first_names_from_metadata_and_class_filter(tmp_path):
    out = np.zeros((1, 7, 84), np.float32)
    out[0, :, 3] = [10, 10, 8, 8, 0.9, 0.0, 0.0]
    out[0, :, 9] = [40, 40, 8, 8, 0.0, 0.0, 0.7]
    path = constant_model(tmp_path / "m.onnx", {"output0": out}, metadata={"names": NAMES})
    det = OnnxDetector(path, conf=0.5)
    assert det.format == "ultralytics" and det.names == ["car", "truck", "bus"]
    assert len(det([np.zeros((64, 64, 3), np.uint8)])[0]) == 2
    only_bus = OnnxDetector(path, conf=0.5, classes=["bus"])
    (found,) = only_bus([np.zeros((64, 64, 3), np.uint8)])
    assert only_bus.names == ["bus"] and found.class_id.tolist() == [0]
    np.testing.assert_allclose(found.xyxy, [[36, 36, 44, 44]], atol=1e-4)


def test_class_map_merges_classes_into_one_name(tmp_path):
    out = np.zeros((1, 7, 84), np.float32)
    out[0, :, 3] = [10, 10, 8, 8, 0.9, 0.0, 0.0]
    out[0, :, 9] = [40, 40, 8, 8, 0.0, 0.8, 0.0]
    path = constant_model(tmp_path / "m.onnx", {"output0": out}, metadata={"names": NAMES})
    det = OnnxDetector(path, conf=0.5, classes=["car", "truck"], class_map={"car": "vehicle", "truck": "vehicle"})
    (found,) = det([np.zeros((64, 64, 3), np.uint8)])
    assert det.names == ["vehicle"] and found.class_id.tolist() == [0, 0]


def test_fastestdet_single_scale_plain_resize(tmp_path):
    out = np.zeros((1, 85, 4, 4), np.float32)
    out[0, 0, 2, 1] = 0.9  # objectness at gx=1, gy=2; zero offsets; sigmoid(0) = half the image
    out[0, 5 + 5, 2, 1] = 1.0
    det = OnnxDetector(constant_model(tmp_path / "m.onnx", {"out": out}), conf=0.5)
    assert det.format == "fastestdet"
    (found,) = det([np.zeros((64, 128, 3), np.uint8)])  # stretched: x doubles
    np.testing.assert_allclose(found.xyxy, [[0, 16, 64, 48]], atol=1e-4)  # centre (16, 32), 32 x 32 in the net
    assert found.class_id.tolist() == [5]
    assert found.confidence[0] == pytest.approx(0.9**0.6)


def test_end2end_single_tensor_and_separate_outputs(tmp_path):
    one = np.zeros((1, 300, 6), np.float32)
    one[0, 0] = [8, 8, 24, 16, 0.9, 2]
    det = OnnxDetector(constant_model(tmp_path / "a.onnx", {"output0": one}), conf=0.5)
    assert det.format == "end2end"
    np.testing.assert_allclose(det([np.zeros((64, 64, 3), np.uint8)])[0].xyxy, [[8, 8, 24, 16]])

    outs = {"num_dets": np.array([[1]], np.int64), "det_boxes": np.zeros((1, 10, 4), np.float32),
            "det_scores": np.zeros((1, 10), np.float32), "det_classes": np.zeros((1, 10), np.int64)}
    outs["det_boxes"][0, :2] = [[4, 4, 12, 12], [30, 30, 40, 40]]
    outs["det_scores"][0, :2] = [0.8, 0.9]  # the second lies beyond num_dets
    outs["det_classes"][0, 0] = 1
    det = OnnxDetector(constant_model(tmp_path / "b.onnx", outs), conf=0.5)
    (found,) = det([np.zeros((64, 64, 3), np.uint8)])
    np.testing.assert_allclose(found.xyxy, [[4, 4, 12, 12]])
    assert found.class_id.tolist() == [1]


def test_dynamic_batch_sends_tiles_in_one_call_and_keeps_them_apart(tmp_path):
    out = np.zeros((1, 7, 84), np.float32)
    out[0, :4, 3] = [10, 10, 8, 8]
    gain = np.zeros_like(out)
    gain[0, 4, 3] = 1.0  # car score = mean brightness of the input (scaled to 0..1)
    path = constant_model(tmp_path / "m.onnx", {"output0": out}, input_shape=("batch", 3, 64, 64),
                          metadata={"names": NAMES}, gains={"output0": gain})
    det = OnnxDetector(path, conf=0.5)
    assert det.batched
    bright, dark = np.full((64, 64, 3), 230, np.uint8), np.zeros((64, 64, 3), np.uint8)
    assert [len(d) for d in det([bright, dark, bright])] == [1, 0, 1]


def test_unknown_layout_lists_what_it_saw(tmp_path):
    path = constant_model(tmp_path / "classifier.onnx", {"prob": np.zeros((1, 1000), np.float32)})
    with pytest.raises(ScopeError, match=r"match no known detector layout.*prob\[1, 1000\]"):
        OnnxDetector(path)


def test_not_an_onnx_file(tmp_path):
    bad = tmp_path / "model.onnx"
    bad.write_text("not a model")
    with pytest.raises(ScopeError, match="not a loadable ONNX model"):
        OnnxDetector(bad)


def test_unknown_class_name_suggests_the_nearest(tmp_path):
    out = np.zeros((1, 7, 84), np.float32)
    path = constant_model(tmp_path / "m.onnx", {"output0": out}, metadata={"names": NAMES})
    with pytest.raises(ScopeError, match="unknown class name 'buss'; did you mean bus"):
        OnnxDetector(path, classes=["buss"])


def test_real_models_are_recognised_with_names_from_their_labels_file():
    yolox = OnnxDetector(need(YOLOX))
    fastest = OnnxDetector(need(FASTESTDET))
    assert (yolox.format, yolox.size) == ("yolox", (416, 416))
    assert (fastest.format, fastest.size) == ("fastestdet", (352, 352))
    assert yolox.names[2] == "car" and fastest.names[7] == "truck"


def test_models_that_are_not_detectors_are_refused_with_what_was_seen(tmp_path):
    from conftest import scopenet_model

    rng = np.random.default_rng(0)
    feature_map = rng.normal(0, 3, (1, 16, 8, 8)).astype(np.float32)  # [1, >=6, H, W] but no probabilities
    cases = [
        (constant_model(tmp_path / "features.onnx", {"features": feature_map}), "match no known detector layout"),
        (scopenet_model(tmp_path / "policy.onnx", np.zeros(7, np.float32), np.zeros((7, 3), np.float32)),
         "not an image detector: it takes inputs observation[1, 3, 36, 64], h0[1, 1, 8], c0[1, 1, 8]"),
        (constant_model(tmp_path / "u8.onnx", {"output0": np.zeros((1, 6, 84), np.float32)}, input_type="uint8"),
         "input images is tensor(uint8)"),
        (constant_model(tmp_path / "grey.onnx", {"output0": np.zeros((1, 6, 84), np.float32)}, input_shape=(1, 1, 64, 64)),
         "not an image detector"),
    ]
    for path, message in cases:
        with pytest.raises(ScopeError, match=re.escape(message)):
            OnnxDetector(path)


@pytest.mark.parametrize("key,value", [("imgsz", "big"), ("names", "{'a': 'car'}"), ("scope.conf", "high"),
                                       ("scope.conf", "7")])
def test_bad_metadata_is_refused_by_name(tmp_path, key, value):
    out = np.zeros((1, 6, 84), np.float32)
    path = constant_model(tmp_path / "m.onnx", {"output0": out}, input_shape=(1, 3, "h", "w"), metadata={key: value})
    with pytest.raises(ScopeError, match=re.escape(f"bad metadata {key}={value!r}")):
        OnnxDetector(path)


def test_labels_that_do_not_match_the_model_are_refused(tmp_path):
    out = np.zeros((1, 7, 84), np.float32)
    path = constant_model(tmp_path / "m.onnx", {"output0": out}, metadata={"names": NAMES})
    assert OnnxDetector(path).names == ["car", "truck", "bus"]
    labels = tmp_path / "two.txt"
    labels.write_text("car\ntruck\n")
    with pytest.raises(ScopeError, match="scores 3 classes but --labels .*two.txt names 2"):
        OnnxDetector(path, labels=labels)


@pytest.mark.parametrize("family", ["yolox", "ultralytics", "fastestdet"])
def test_the_input_tensor_holds_the_letterboxed_pixels_in_the_family_order_and_scale(family):
    from scopecli.decoders import FAMILIES
    from scopecli.detector import prepare

    rng = np.random.default_rng(1)
    image = rng.integers(0, 256, (40, 80, 3), dtype=np.uint8)  # BGR, twice as wide as high
    spec = FAMILIES[family]
    tensor, placed = prepare(image, (80, 80), spec)  # 80 px across: padded to 80 high, or stretched
    if spec.letterbox == "stretch":
        import cv2

        image, rows = cv2.resize(image, (80, 80), interpolation=cv2.INTER_LINEAR), slice(0, 80)
    else:
        rows = slice(int(placed.pad_y), int(placed.pad_y) + 40)
    channels = image[:, :, ::-1] if spec.rgb else image
    expected = channels.transpose(2, 0, 1).astype(np.float64) * spec.scale
    assert tensor.dtype == np.float32 and tensor.shape == (3, 80, 80)
    np.testing.assert_allclose(tensor[:, rows], expected, rtol=1e-6)
    if spec.letterbox != "stretch":
        np.testing.assert_allclose(tensor[:, : int(placed.pad_y)], 114 * spec.scale, rtol=1e-6)  # grey bars

"""Each decoder on real ONNX graphs whose outputs encode known boxes, and the real models."""

import re

import cv2
import numpy as np
import pytest
from conftest import FASTESTDET, SHARED, YOLOX, constant_model, need

from scopecli.core.boxes import iou
from scopecli.core.errors import ScopeError
from scopecli.detectors.decoders import grid_points
from scopecli.detectors.onnx import OnnxDetector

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
    out[0, 7] = [40, 24, 20, 10, 0.9, 0.1, 0.95, 0.2]
    det = OnnxDetector(constant_model(tmp_path / "m.onnx", {"output0": out}), conf=0.5, labels=None)
    assert det.format == "yolov5"
    (found,) = det([np.zeros((64, 128, 3), np.uint8)])  # r = 0.5, 16 px padding above
    np.testing.assert_allclose(found.xyxy, [[60, 6, 100, 26]], atol=1e-4)
    assert found.class_id.tolist() == [1]


def test_ultralytics_channels_first_names_from_metadata_and_class_filter(tmp_path):
    out = np.zeros((1, 7, 84), np.float32)
    out[0, :, 3] = [10, 20, 8, 4, 0.9, 0.0, 0.0]
    out[0, :, 9] = [40, 30, 12, 6, 0.0, 0.0, 0.7]
    path = constant_model(tmp_path / "m.onnx", {"output0": out}, metadata={"names": NAMES})
    det = OnnxDetector(path, conf=0.5)
    assert det.format == "ultralytics" and det.names == ["car", "truck", "bus"]
    (found,) = det([np.zeros((64, 64, 3), np.uint8)])
    np.testing.assert_allclose(found.xyxy, [[6, 18, 14, 22], [34, 27, 46, 33]], atol=1e-4)
    assert found.class_id.tolist() == [0, 2]
    only_bus = OnnxDetector(path, conf=0.5, classes=["bus"])
    (found,) = only_bus([np.zeros((64, 64, 3), np.uint8)])
    assert only_bus.names == ["bus"] and found.class_id.tolist() == [0]
    np.testing.assert_allclose(found.xyxy, [[34, 27, 46, 33]], atol=1e-4)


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


def test_fastestdet_offsets_and_sizes_per_axis_on_a_wide_input(tmp_path):
    """Every term of the layout on its own axis: a 6x8 map over a 48x64 input (stride 8)."""
    out = np.zeros((1, 85, 6, 8), np.float32)
    out[0, 0, 4, 2] = 0.8  # objectness at gx=2, gy=4
    out[0, 1, 4, 2], out[0, 2, 4, 2] = np.arctanh(0.5), np.arctanh(-0.25)  # centre offsets +0.5, -0.25 cells
    out[0, 3, 4, 2], out[0, 4, 4, 2] = np.log(0.25 / 0.75), np.log(0.5 / 0.5)  # w a quarter, h half of the input
    out[0, 5 + 2, 4, 2] = 0.6
    det = OnnxDetector(constant_model(tmp_path / "m.onnx", {"out": out}, input_shape=(1, 3, 48, 64)), conf=0.1)
    assert det.format == "fastestdet"
    (found,) = det([np.zeros((48, 64, 3), np.uint8)])  # the input's own size: no resize
    # centre ((2 + 0.5) / 8 * 64, (4 - 0.25) / 6 * 48) = (20, 30); size (16, 24)
    np.testing.assert_allclose(found.xyxy, [[12, 18, 28, 42]], atol=1e-3)
    assert found.class_id.tolist() == [2] and found.confidence[0] == pytest.approx(0.8**0.6 * 0.6**0.4, rel=1e-4)


def test_yolox_grid_on_a_wide_input(tmp_path):
    """A 64x128 input has 8x16 cells at stride 8: the grid must follow width and height apart."""
    cells, stride = grid_points(64, 128)
    out = np.zeros((1, len(cells), 85), np.float32)
    k = np.flatnonzero((cells[:, 0] == 12) & (cells[:, 1] == 3) & (stride[:, 0] == 8))[0]
    out[0, k, :4] = [0.5, 0.25, np.log(3), np.log(0.5)]  # centre (100, 26), 24 x 4
    out[0, k, 4], out[0, k, 5] = 0.9, 0.9
    det = OnnxDetector(constant_model(tmp_path / "m.onnx", {"output": out}, input_shape=(1, 3, 64, 128)), conf=0.5)
    (found,) = det([np.zeros((64, 128, 3), np.uint8)])
    np.testing.assert_allclose(found.xyxy, [[88, 24, 112, 28]], atol=1e-4)


def test_an_ultralytics_head_of_other_strides_is_known_by_its_class_names(tmp_path):
    out = np.zeros((1, 7, 100), np.float32)  # 100 predictions: not this input's 8/16/32 grid, but 4 + 3 names rows
    out[0, :, 5] = [40, 24, 20, 10, 0.0, 0.9, 0.0]
    det = OnnxDetector(constant_model(tmp_path / "m.onnx", {"output0": out}, metadata={"names": NAMES}), conf=0.5)
    (found,) = det([np.zeros((64, 64, 3), np.uint8)])
    assert det.format == "ultralytics" and found.class_id.tolist() == [1]
    np.testing.assert_allclose(found.xyxy, [[30, 19, 50, 29]], atol=1e-4)


@pytest.mark.parametrize("layout", ["yolov5", "ultralytics"])
def test_a_model_of_one_class_is_still_a_detector(tmp_path, layout):
    points = len(grid_points(64, 64)[0])
    if layout == "yolov5":
        out = np.zeros((1, 3 * points, 6), np.float32)  # x, y, w, h, objectness, one class
        out[0, 7] = [40, 24, 20, 10, 0.9, 0.8]
    else:
        out = np.zeros((1, 5, points), np.float32)  # x, y, w, h, one class score
        out[0, :, 7] = [40, 24, 20, 10, 0.8]
    det = OnnxDetector(constant_model(tmp_path / "m.onnx", {"output0": out}), conf=0.5, labels=None)
    assert det.format == layout
    (found,) = det([np.zeros((64, 64, 3), np.uint8)])
    np.testing.assert_allclose(found.xyxy, [[30, 19, 50, 29]], atol=1e-4)


def test_end2end_single_tensor_and_separate_outputs(tmp_path):
    one = np.zeros((1, 300, 6), np.float32)
    one[0, 0] = [8, 8, 24, 16, 0.9, 2]
    det = OnnxDetector(constant_model(tmp_path / "a.onnx", {"output0": one}), conf=0.5)
    assert det.format == "end2end"
    (found,) = det([np.zeros((64, 64, 3), np.uint8)])
    np.testing.assert_allclose(found.xyxy, [[8, 8, 24, 16]])
    assert found.confidence.tolist() == [pytest.approx(0.9)] and found.class_id.tolist() == [2]

    outs = {"num_dets": np.array([[1]], np.int64), "det_boxes": np.zeros((1, 10, 4), np.float32),
            "det_scores": np.zeros((1, 10), np.float32), "det_classes": np.zeros((1, 10), np.int64)}
    outs["det_boxes"][0, :2] = [[4, 4, 12, 12], [30, 30, 40, 40]]
    outs["det_scores"][0, :2] = [0.8, 0.9]  # the second lies beyond num_dets
    outs["det_classes"][0, 0] = 1
    det = OnnxDetector(constant_model(tmp_path / "b.onnx", outs), conf=0.5)
    (found,) = det([np.zeros((64, 64, 3), np.uint8)])
    np.testing.assert_allclose(found.xyxy, [[4, 4, 12, 12]])
    assert found.class_id.tolist() == [1]

    # labels as floats: told apart from the scores by their order (boxes, scores, labels)
    floats = {"boxes": outs["det_boxes"][:, :2], "scores": np.array([[0.8, 0.6]], np.float32),
              "labels": np.array([[2.0, 1.0]], np.float32)}
    first = {"boxes": outs["det_boxes"][:, :2], "labels": np.array([[2, 1]], np.int64),  # integer labels, any order
             "scores": np.array([[0.8, 0.6]], np.float32)}
    det = OnnxDetector(constant_model(tmp_path / "d.onnx", first), conf=0.5)
    (found,) = det([np.zeros((64, 64, 3), np.uint8)])
    assert found.class_id.tolist() == [2, 1] and found.confidence.tolist() == [pytest.approx(0.8), pytest.approx(0.6)]
    det = OnnxDetector(constant_model(tmp_path / "c.onnx", floats), conf=0.5)
    (found,) = det([np.zeros((64, 64, 3), np.uint8)])
    assert det.format == "end2end" and found.class_id.tolist() == [2, 1]
    np.testing.assert_allclose(found.confidence, [0.8, 0.6])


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


def test_the_real_models_find_the_labelled_cars_of_real_drone_stills():
    """Both third-party models on the 640 px tiles of two 4000x2250 DJI stills (11 labelled
    cars, 24-60 px long): a decoder that mixes up x and y, the grid or the scale finds none."""
    from scopecli.core.grid import TileGrid
    from scopecli.data.datasets import read_labels_file

    stills = need(SHARED / "data" / "aerial-cars" / "dji" / "stills")
    names = (SHARED / "data" / "aerial-cars" / "aerial.names").read_text().split()
    found = {"fastestdet": 0, "yolox": 0}
    for name in ("DJI_0010", "DJI_0012"):
        image = cv2.imread(str(stills / f"{name}.JPG"))
        truth = read_labels_file(stills / f"{name}.txt", image.shape[1], image.shape[0], names)[0]
        grid = TileGrid(image.shape[1], image.shape[0])
        for key, path in (("fastestdet", FASTESTDET), ("yolox", YOLOX)):
            det = OnnxDetector(need(path), conf=0.3, classes=["car", "truck", "bus"])
            boxes = np.concatenate([det([grid.crop(image, i)])[0].shifted(*rect[:2]).xyxy
                                    for i, rect in enumerate(grid.tiles)])
            found[key] += int((iou(truth, boxes).max(1) >= 0.5).sum()) if len(boxes) else 0
    assert found["fastestdet"] >= 9 and found["yolox"] >= 2  # of 11, as measured: YOLOX-Nano sees few of them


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
    points = len(grid_points(64, 64)[0])
    raw = {"yolox logits": np.full((1, points, 7), -2.0, np.float32),  # scores before the sigmoid
           "yolox above one": np.full((1, points, 7), 1.5, np.float32),
           "ultralytics logits": np.full((1, 6, points), -2.0, np.float32),
           "end2end fractional labels": np.tile(np.array([[[1, 1, 5, 5, 0.5, 0.5]]], np.float32), (1, 10, 1)),
           "fastestdet half the grid": np.full((1, 8, 4, 8), 0.5, np.float32)}  # 4x8 cells over a 64x64 input
    for name, out in raw.items():
        cases.append((constant_model(tmp_path / f"{name.replace(' ', '_')}.onnx", {"output0": out}),
                      "match no known detector layout"))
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
    from scopecli.detectors.decoders import FAMILIES
    from scopecli.detectors.onnx import prepare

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

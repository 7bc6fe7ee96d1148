import numpy as np
import pytest

from scopecli.core import boxes
from scopecli.core.detections import Detections


def dets(xyxy, conf, cls=None):
    return Detections(np.array(xyxy, float), np.array(conf, float), np.zeros(len(xyxy)) if cls is None else cls)


def test_iou_and_ios():
    a = np.array([[0, 0, 10, 10]], np.float32)
    b = np.array([[5, 0, 15, 10], [2, 2, 4, 4]], np.float32)
    np.testing.assert_allclose(boxes.iou(a, b), [[50 / 150, 4 / 100]])
    np.testing.assert_allclose(boxes.ios(a, b), [[0.5, 1.0]])


def test_boolean_mask_filtering_keeps_arrays_parallel():
    d = Detections([[0, 0, 1, 1], [0, 0, 2, 2], [0, 0, 3, 3]], [0.1, 0.9, 0.5], [0, 1, 2], [7, 8, 9])
    kept = d[d.confidence > 0.3]
    assert kept.tracker_id.tolist() == [8, 9] and kept.class_id.tolist() == [1, 2]


def test_nms_is_class_aware():
    d = dets([[0, 0, 10, 10], [1, 0, 11, 10], [1, 0, 11, 10]], [0.9, 0.8, 0.7], np.array([0, 0, 1]))
    out = boxes.nms(d, 0.5)
    assert sorted(out.confidence.tolist()) == pytest.approx([0.7, 0.9])


def greedy_nms(d, threshold):
    """NMS written out plainly, as the reference: in score order (ties by position), keep a box
    unless a kept box of its class overlaps it by IoU above the threshold."""
    keep = []
    for i in sorted(range(len(d)), key=lambda k: (-d.confidence[k], k)):
        if all(d.class_id[j] != d.class_id[i] or boxes.iou(d.xyxy[[i]], d.xyxy[[j]])[0, 0] <= threshold for j in keep):
            keep.append(i)
    return sorted(keep)


@pytest.mark.parametrize("seed", range(6))
def test_nms_keeps_what_plain_greedy_suppression_keeps_on_crowded_clusters(seed):
    rng = np.random.default_rng(seed)
    n = 250
    centres = rng.uniform(0, 300, (12, 2))[rng.integers(12, size=n)] + rng.normal(0, 4, (n, 2))
    wh = rng.uniform(10, 30, (n, 2))
    d = Detections(np.concatenate([centres - wh / 2, centres + wh / 2], 1), rng.integers(1, 10, n) / 10,
                   rng.integers(0, 2, n))  # scores in tenths: many ties
    threshold = [0.3, 0.45, 0.5, 0.65, 0.7, 0.45][seed]
    kept = boxes.nms_indices(d, threshold)
    assert kept.tolist() == greedy_nms(d, threshold) and 0 < len(kept) < n


def test_greedy_merge_rejoins_an_object_cut_by_a_tile_border():
    # a 40 px car split at x=100 by two tiles: left part 80..100, right part 100..120
    halves = dets([[80, 50, 101, 60], [99, 50, 120, 60], [300, 50, 320, 60]], [0.6, 0.7, 0.8])
    cut = np.concatenate([boxes.touches_border(halves.xyxy[:1], (0, 0, 101, 200), (400, 200)),
                          boxes.touches_border(halves.xyxy[1:], (99, 0, 400, 200), (400, 200))])
    out = boxes.greedy_merge(halves, 0.5, cut)
    assert len(out) == 2
    merged = out[np.argmin(out.xyxy[:, 0])]
    np.testing.assert_allclose(merged.xyxy, [[80, 50, 120, 60]])
    assert merged.confidence[0] == pytest.approx(0.7)


def test_greedy_merge_does_not_let_a_loose_box_swallow_small_objects():
    big_and_small = dets([[0, 0, 100, 100], [10, 10, 20, 20], [50, 50, 60, 60]], [0.3, 0.2, 0.2])
    no_cut = np.zeros(3, bool)
    assert len(boxes.greedy_merge(big_and_small, 0.5, no_cut)) == 3
    assert len(boxes.greedy_merge(big_and_small, 0.5)) == 1  # SAHI's unrestricted rule


def test_clip_drops_boxes_outside_the_image():
    d = dets([[-5, -5, 5, 5], [20, 20, 30, 30]], [1, 1])
    out = boxes.clip(d, 10, 10)
    np.testing.assert_allclose(out.xyxy, [[0, 0, 5, 5]])


def test_detections_round_trip_through_supervision_and_its_annotators_draw_them():
    sv = pytest.importorskip("supervision", reason="supervision (in the test extra) is not installed")
    tracks = Detections([[10, 20, 50, 60], [70, 10, 90, 40]], [0.9, 0.6], [1, 0], [7, 3],
                        {"occlusion": np.array([0, 2])})
    theirs = tracks.to_supervision(names=["car", "truck"])
    assert isinstance(theirs, sv.Detections)
    assert theirs.tracker_id.tolist() == [7, 3] and theirs.data["class_name"].tolist() == ["truck", "car"]
    assert theirs[theirs.confidence > 0.7].xyxy.tolist() == [[10, 20, 50, 60]]  # their mask filtering works on it
    back = Detections.from_supervision(theirs)
    assert back.xyxy.tolist() == tracks.xyxy.tolist() and back.tracker_id.tolist() == [7, 3]
    assert back.class_id.tolist() == [1, 0] and back.data["occlusion"].tolist() == [0, 2]
    assert np.allclose(back.confidence, tracks.confidence)
    image = sv.BoxAnnotator(thickness=1, color=sv.Color(255, 0, 0)).annotate(np.zeros((80, 100, 3), np.uint8), theirs)
    assert image[20, 10:51].any() and not image[70:, :].any()  # drawn where the boxes are, nothing elsewhere
    untracked = Detections([[0, 0, 5, 5]], [1.0], [0]).to_supervision()
    assert untracked.tracker_id is None
    bare = sv.Detections(xyxy=np.array([[1.0, 2, 3, 4]]))
    plain = Detections.from_supervision(bare)
    assert plain.confidence.tolist() == [1.0] and plain.class_id.tolist() == [0] and plain.tracker_id.tolist() == [-1]

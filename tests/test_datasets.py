"""Dataset readers on small files the tests write, every malformed case, and synth round trips."""

import logging

import cv2
import numpy as np
import pytest
from conftest import KIT_MOS, need

from scopecli.core.errors import ScopeError
from scopecli.data.datasets import open_dataset, read_mot, read_yolo
from scopecli.data.synth import FlyOver, ProceduralScene, write_visdrone


@pytest.fixture
def warnings_log(caplog):
    """Warnings of the `scope` logger (the CLI stops it propagating to the root logger)."""
    logger = logging.getLogger("scope")
    logger.addHandler(caplog.handler)
    caplog.handler.setLevel(logging.WARNING)
    yield caplog
    logger.removeHandler(caplog.handler)


def frames(folder, count=3, size=(200, 120)):
    folder.mkdir(parents=True)
    for i in range(count):
        cv2.imwrite(str(folder / f"{i + 1:07d}.jpg"), np.full((size[1], size[0], 3), 100, np.uint8))


def visdrone(tmp_path, lines, count=3):
    frames(tmp_path / "sequences" / "seq1", count)
    (tmp_path / "annotations").mkdir()
    (tmp_path / "annotations" / "seq1.txt").write_text("\n".join(lines) + "\n")
    return tmp_path


def test_visdrone_boxes_ids_and_categories(tmp_path):
    root = visdrone(tmp_path, ["1,7,10,20,30,15,1,4,0,0", "2,7,12,20,30,15,1,4,0,1", "2,8,100,50,20,20,1,9,0,0"])
    (seq,) = open_dataset(root)
    assert seq.name == "seq1" and len(seq.truth) == 3 and not seq.ids_assigned
    np.testing.assert_allclose(seq.truth[0].xyxy, [[10, 20, 40, 35]])
    assert seq.truth[1].ids.tolist() == [7, 8] and seq.truth[1].category.tolist() == ["car", "bus"]
    assert len(seq.truth[2].xyxy) == 0
    only_bus = seq.select(["bus"])
    assert [len(t.xyxy) for t in only_bus.truth] == [0, 1, 0]


def test_ignored_regions_drop_boxes_they_cover_at_least_half(tmp_path):
    root = visdrone(tmp_path, [
        "1,0,0,0,100,120,0,0,0,0",  # ignored region over the left half
        "1,1,10,10,20,20,1,4,0,0",  # inside it: not scored
        "1,2,90,10,20,20,1,4,0,0",  # half inside: not scored
        "1,3,95,40,20,20,1,4,0,0",  # a quarter inside: scored
        "1,4,150,60,20,20,1,11,0,0",  # category 11 (others): an ignore region too
        "1,5,150,60,20,20,0,4,0,0",  # score 0: ignored as well
    ])
    (seq,) = open_dataset(root)
    assert seq.truth[0].ids.tolist() == [3]
    assert len(seq.truth[0].ignore) == 3


@pytest.mark.parametrize("line,message", [
    ("1,7,10,20,30", "expected 8 values, got 5"),
    ("1,7,ten,20,30,15,1,4,0,0", "not numbers"),
    ("9,7,10,20,30,15,1,4,0,0", "frame 9 but the sequence has 3 images"),
    ("1,7,10,20,30,15,1,14,0,0", "category 14 is not a VisDrone category"),
    ("1,7,nan,20,30,15,1,4,0,0", "NaN or infinite value"),
    ("1,7,10,20,inf,15,1,4,0,0", "NaN or infinite value"),
    ("1.5,7,10,20,30,15,1,4,0,0", "field 1 must be a whole number"),
    ("1,7.25,10,20,30,15,1,4,0,0", "field 2 must be a whole number"),
])
def test_malformed_visdrone_lines_name_file_and_line(tmp_path, line, message):
    root = visdrone(tmp_path, ["1,1,10,20,30,15,1,4,0,0", line])
    with pytest.raises(ScopeError, match=rf"seq1.txt:2: .*{message}"):
        open_dataset(root)


def test_boxes_outside_the_image_are_clipped_or_dropped_with_a_warning(tmp_path, warnings_log):
    root = visdrone(tmp_path, ["1,1,190,100,30,40,1,4,0,0", "1,2,300,10,20,20,1,4,0,0", "1,3,10,10,0,5,1,4,0,0"])
    (seq,) = open_dataset(root)
    np.testing.assert_allclose(seq.truth[0].xyxy, [[190, 100, 200, 120]])
    text = warnings_log.text
    assert "seq1.txt:1: box extends outside the 200x120 image; clipped" in text
    assert "seq1.txt:2: box lies outside" in text and "seq1.txt:3: box has no area" in text


def test_missing_annotation_file(tmp_path):
    frames(tmp_path / "sequences" / "seq1")
    (tmp_path / "annotations").mkdir()
    with pytest.raises(ScopeError, match="annotation file missing for sequence seq1"):
        open_dataset(tmp_path)


def test_mot_challenge_layout(tmp_path):
    seq = tmp_path / "MOT-01"
    frames(seq / "img1", 2)
    (seq / "gt").mkdir()
    (seq / "gt" / "gt.txt").write_text("1,1,10,10,20,20,1,3,1.0\n2,1,12,10,20,20,1,3,1.0\n2,2,50,50,20,20,0,1,1.0\n")
    (seq / "seqinfo.ini").write_text("[Sequence]\nname=MOT-01\nimDir=img1\nframeRate=25\nseqLength=2\n")
    s = read_mot(seq)
    assert s.frames.fps == 25 and s.truth[1].ids.tolist() == [1] and s.truth[1].category.tolist() == ["car"]
    assert len(s.truth[1].ignore) == 1  # conf 0: not considered


def test_yolo_sequence_gets_ids_by_association_and_warns_on_missing_labels(tmp_path, warnings_log):
    folder = tmp_path / "seq"
    frames(folder, 3)
    (tmp_path / "my.names").write_text("car\ntruck\n")
    (folder / "0000001.txt").write_text("0 0.25 0.5 0.1 0.1\n1 0.75 0.5 0.1 0.1\n")
    (folder / "0000002.txt").write_text("1 0.76 0.5 0.1 0.1\n0 0.26 0.5 0.1 0.1\n")
    s = read_yolo(folder)
    assert s.ids_assigned
    assert dict(zip(s.truth[0].category, s.truth[0].ids)) == dict(zip(s.truth[1].category, s.truth[1].ids))
    assert "0000003.txt: no label file" in warnings_log.text
    (folder / "0000003.txt").write_text("5 0.5 0.5 0.1 0.1\n")
    with pytest.raises(ScopeError, match=r"0000003.txt:1: class 5 is not in the names file"):
        read_yolo(folder)


def test_real_kit_frames_read_as_a_yolo_sequence():
    s = read_yolo(need(KIT_MOS))
    assert len(s.truth) == 20 and s.categories == {"car"}
    assert sum(len(t.xyxy) for t in s.truth) > 400


def test_synth_round_trips_through_the_visdrone_reader(tmp_path):
    scene = ProceduralScene(480, 270, n_objects=12, seed=4, roads=True, trees=8, altitude_change=0.2,
                            roll_degrees=3, frames_hint=10)
    reference = ProceduralScene(480, 270, n_objects=12, seed=4, roads=True, trees=8, altitude_change=0.2,
                                roll_degrees=3, frames_hint=10)
    write_visdrone(tmp_path, "p", scene, 10, video=False)
    (seq,) = open_dataset(tmp_path)
    for t, (_, truth) in zip(seq.truth, reference.frames(10)):
        order = np.argsort(t.ids)
        np.testing.assert_array_equal(t.ids[order], np.sort(truth.ids))
        np.testing.assert_allclose(t.xyxy[order], truth.xyxy[np.argsort(truth.ids)], atol=0.01)
    assert not list(tmp_path.rglob(".*partial*"))


def test_flyover_boxes_land_on_the_object_in_every_frame():
    rng = np.random.default_rng(0)
    photo = cv2.GaussianBlur(rng.integers(0, 255, (900, 1600, 3), dtype=np.uint8), (0, 0), 3)
    photo[:, :, 2] = np.minimum(photo[:, :, 2], 150)
    box = np.array([[700, 400, 760, 430]], np.float32)
    photo[400:430, 700:760] = (0, 0, 255)  # a pure red object the labels say is there
    fly = FlyOver(photo, box, ["car"], width=640, height=360, seed=1, frames_hint=40, roll_degrees=4)
    seen = 0
    for i, frame in enumerate(fly.frames(40)):
        red = (frame.image[:, :, 2] > 200) & (frame.image[:, :, 1] < 60)
        if not len(frame.truth):  # out of view, or less than half of it in view: not labelled
            full_area = 60 * 30 * abs(np.linalg.det(fly.camera.matrix(i)[:, :2]))
            assert red.sum() < 0.55 * full_area
            continue
        seen += 1
        x0, y0, x1, y1 = frame.truth.xyxy[0]
        ys, xs = np.nonzero(red)
        # the drawn object fills its box: the red pixels' extent matches the box to 2 px
        np.testing.assert_allclose([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], [x0, y0, x1, y1], atol=2.5)
    assert seen > 5


def test_annotation_files_that_are_not_utf8_name_file_and_line(tmp_path):
    root = visdrone(tmp_path, ["1,1,10,20,30,15,1,4,0,0"])
    ann = root / "annotations" / "seq1.txt"
    ann.write_bytes(b"1,1,10,20,30,15,1,4,0,0\n2,1,10,20,30,15,1,4,0,0 \xe9t\xe9\n")
    with pytest.raises(ScopeError, match=r"seq1.txt:2: not UTF-8 text"):
        open_dataset(root)


def test_yolo_labels_with_fractional_class_or_nan_name_the_line(tmp_path):
    frames(tmp_path / "seq")
    (tmp_path / "seq" / "0000001.txt").write_text("0 0.5 0.5 0.1 0.1\n1.5 0.5 0.5 0.1 0.1\n")
    with pytest.raises(ScopeError, match=r"0000001.txt:2: field 1 must be a whole number"):
        read_yolo(tmp_path / "seq")
    (tmp_path / "seq" / "0000001.txt").write_text("0 nan 0.5 0.1 0.1\n")
    with pytest.raises(ScopeError, match=r"0000001.txt:1: NaN or infinite"):
        read_yolo(tmp_path / "seq")

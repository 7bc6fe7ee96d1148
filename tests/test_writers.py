"""Each writer's exact format, read back by the tools that consume it."""

import json

import numpy as np
import pytest

from scopecli.boxes import iou
from scopecli.detections import Detections
from scopecli.errors import ScopeError
from scopecli.writers import CocoWriter, FrameResult, MotWriter, VideoWriter, VisDroneWriter, publish

NAMES = ["car", "truck", "cell phone"]


def results():
    image = np.zeros((120, 200, 3), np.uint8)
    f0 = Detections([[10, 20, 40, 35], [100, 50, 130, 70]], [0.9, 0.6], [0, 1], [1, 2])
    f1 = Detections([[12, 21, 42, 36], [150, 10, 160, 20], [100, 50, 130, 70]], [0.5, 0.8, 0.7], [0, 2, 1], [1, 3, 2])
    return [FrameResult(0, image.copy(), f0, [(0, 0, 100, 120)]), FrameResult(1, image.copy(), f1, [])]


def write_all(writer):
    for r in results():
        writer.write(r)
    publish(writer.finish())


def test_mot_lines_are_one_based_and_load_in_motmetrics(tmp_path):
    mm = pytest.importorskip("motmetrics")
    path = tmp_path / "a.mot.txt"
    write_all(MotWriter(path))
    lines = path.read_text().splitlines()
    assert lines[0] == "1,1,10.00,20.00,30.00,15.00,0.9000,-1,-1,-1"
    assert len(lines) == 5
    table = mm.io.loadtxt(str(path), fmt="mot15-2D")
    assert len(table) == 5 and set(table.index.get_level_values(0)) == {1, 2}
    # motmetrics' own IoU helper uses np.asfarray, gone in NumPy 2: distances come from ours
    acc = mm.MOTAccumulator(auto_id=True)
    for _, rows in table.groupby(level=0):
        ids = rows.index.get_level_values(1).tolist()
        xywh = rows[["X", "Y", "Width", "Height"]].to_numpy(np.float32)
        xyxy = np.concatenate([xywh[:, :2], xywh[:, :2] + xywh[:, 2:]], 1)
        distance = 1 - iou(xyxy, xyxy)
        acc.update(ids, ids, np.where(distance < 0.5, distance, np.nan))
    summary = mm.metrics.create().compute(acc, metrics=["mota", "idf1"])
    assert summary["mota"].iloc[0] == pytest.approx(1.0) and summary["idf1"].iloc[0] == pytest.approx(1.0)


def test_visdrone_rows_sorted_by_score_with_toolkit_categories(tmp_path):
    path = tmp_path / "a.visdrone.txt"
    write_all(VisDroneWriter(path, NAMES))
    rows = [line.split(",") for line in path.read_text().splitlines()]
    frame2 = [r for r in rows if r[0] == "2"]
    assert [float(r[6]) for r in frame2] == [0.8, 0.7, 0.5]
    assert [r[7] for r in frame2] == ["11", "6", "4"]  # cell phone -> others, truck, car
    assert all(r[8:] == ["-1", "-1"] for r in rows)


def test_coco_file_loads_and_scores_perfectly_against_itself(tmp_path):
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    path = tmp_path / "a.coco.json"
    write_all(CocoWriter(path, NAMES, 200, 120, "clip"))
    data = json.loads(path.read_text())
    assert [im["id"] for im in data["images"]] == [1, 2]
    assert [c["name"] for c in data["categories"]] == NAMES
    assert data["annotations"][0]["bbox"] == [10.0, 20.0, 30.0, 15.0]
    gt = COCO(str(path))
    dt = gt.loadRes(data["annotations"])
    ev = COCOeval(gt, dt, "bbox")
    ev.params.maxDets = [1, 10, 500]
    ev.evaluate(); ev.accumulate(); ev.summarize()
    assert ev.stats[1] == pytest.approx(1.0)  # AP@0.5
    assert not list(tmp_path.glob(".*"))  # temporary parts removed


def test_abort_leaves_nothing_behind(tmp_path):
    for writer in (MotWriter(tmp_path / "a.mot.txt"), CocoWriter(tmp_path / "a.coco.json", NAMES, 200, 120, "c"),
                   VideoWriter(tmp_path / "a.mp4", NAMES, 200, 120, 10)):
        writer.write(results()[0])
        writer.abort()
    assert list(tmp_path.iterdir()) == []


def test_annotated_video_has_every_frame_and_draws_the_tracks(tmp_path):
    import cv2

    path = tmp_path / "a.mp4"
    write_all(VideoWriter(path, NAMES, 200, 120, 10))
    cap = cv2.VideoCapture(str(path))
    frames = []
    while (got := cap.read())[0]:
        frames.append(got[1])
    assert len(frames) == 2
    # the key-frame shows its zoomed region outlined and a box drawn around track 1
    assert frames[0][60, 99].max() > 100 and frames[0][27, 10].max() > 60
    assert frames[1][60, 99].max() < 60  # no region on a skipped frame


def test_a_video_wider_than_its_width_limit_is_scaled_with_its_marks(tmp_path):
    import cv2

    path = tmp_path / "a.mp4"
    write_all(VideoWriter(path, NAMES, 200, 120, 10, max_width=100))
    cap = cv2.VideoCapture(str(path))
    assert (cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (100, 60)
    frame = cap.read()[1]
    # the region (0, 0, 100, 120) outlined at half size: its right edge at x 49, not 99
    assert frame[30, 49].max() > 100 and frame[30, 75].max() < 60
    narrow = VideoWriter(tmp_path / "b.mp4", NAMES, 200, 120, 10, max_width=400)
    assert narrow.size == (200, 120)  # never scaled up
    narrow.abort()


def test_a_failing_writer_surfaces_its_error_and_leaves_no_files(tmp_path):
    from scopecli.writers import BackgroundWriters

    class Broken(MotWriter):
        def write(self, result):
            raise OSError("disk full")

    writers = BackgroundWriters([MotWriter(tmp_path / "a.mot.txt"), Broken(tmp_path / "b.mot.txt")])
    with pytest.raises(ScopeError, match=r"b.mot.txt: cannot write \(disk full\)"):
        try:  # the caller's contract: abort on any error from write or commit
            for r in results() * 4:
                writers.write(r)
            writers.commit()
        except ScopeError:
            writers.abort()
            raise
    assert list(tmp_path.iterdir()) == []


def test_commit_is_all_or_nothing_when_a_file_cannot_be_completed(tmp_path):
    import errno

    from scopecli.writers import BackgroundWriters

    class FullAtFinish(MotWriter):
        def finish(self):
            raise OSError(errno.ENOSPC, "No space left on device")

    def batch(second):
        writers = BackgroundWriters([MotWriter(tmp_path / "a.mot.txt"), second,
                                     CocoWriter(tmp_path / "a.coco.json", NAMES, 200, 120, "a")])
        for r in results():
            writers.write(r)
        return writers

    with pytest.raises(ScopeError, match=r"b.mot.txt: cannot write \(No space left on device\)"):
        batch(FullAtFinish(tmp_path / "b.mot.txt")).commit({tmp_path / "a.summary.json": "{}\n"})
    assert list(tmp_path.iterdir()) == []  # a.mot.txt was complete, yet not published alone
    batch(MotWriter(tmp_path / "b.mot.txt")).commit({tmp_path / "a.summary.json": "{}\n"})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.coco.json", "a.mot.txt", "a.summary.json", "b.mot.txt"]

"""Each writer's exact format, read back by the tools that consume it."""

import json

import numpy as np
import pytest

from scopecli.core.boxes import iou
from scopecli.core.detections import Detections
from scopecli.core.errors import ScopeError
from scopecli.core.files import publish
from scopecli.core.result import FrameResult
from scopecli.writers import CocoWriter, MotWriter, VideoWriter, VisDroneWriter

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
    # frame, id, left, top, width, height, score, -1 x3: written out by hand from results()
    assert path.read_text().splitlines() == [
        "1,1,10.00,20.00,30.00,15.00,0.9000,-1,-1,-1",
        "1,2,100.00,50.00,30.00,20.00,0.6000,-1,-1,-1",
        "2,1,12.00,21.00,30.00,15.00,0.5000,-1,-1,-1",
        "2,3,150.00,10.00,10.00,10.00,0.8000,-1,-1,-1",
        "2,2,100.00,50.00,30.00,20.00,0.7000,-1,-1,-1",
    ]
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


def test_a_one_class_vehicle_detector_writes_visdrone_cars_not_the_ignored_others(tmp_path):
    path = tmp_path / "v.visdrone.txt"
    write_all(VisDroneWriter(path, ["vehicle", "vehicle", "vehicle"]))
    assert {line.split(",")[7] for line in path.read_text().splitlines()} == {"4"}


# the COCO truth of results(), written out by hand: 1-based image ids, xywh boxes
TRUTH = [(1, 1, [10, 20, 30, 15]), (1, 2, [100, 50, 30, 20]), (2, 1, [12, 21, 30, 15]), (2, 3, [150, 10, 10, 10]),
         (2, 2, [100, 50, 30, 20])]


def coco_truth(path, boxes):
    images = [{"id": i, "width": 200, "height": 120, "file_name": f"{i}.jpg"} for i in (1, 2)]
    categories = [{"id": i + 1, "name": n} for i, n in enumerate(NAMES)]
    annotations = [{"id": k + 1, "image_id": image, "category_id": category, "bbox": box, "area": box[2] * box[3],
                    "iscrowd": 0} for k, (image, category, box) in enumerate(boxes)]
    path.write_text(json.dumps({"images": images, "categories": categories, "annotations": annotations}))
    return path


@pytest.mark.parametrize("moved,expected", [(None, 1.0), (3, 0.0)])
def test_coco_file_scores_against_truth_written_by_hand(tmp_path, moved, expected):
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    path = tmp_path / "a.coco.json"
    write_all(CocoWriter(path, NAMES, 200, 120, "clip"))
    data = json.loads(path.read_text())
    assert [im["id"] for im in data["images"]] == [1, 2]
    assert [c["name"] for c in data["categories"]] == NAMES
    found = [(a["image_id"], a["category_id"], a["bbox"], a["score"], a["track_id"]) for a in data["annotations"]]
    assert sorted(found) == sorted([(1, 1, [10.0, 20.0, 30.0, 15.0], 0.9, 1), (1, 2, [100.0, 50.0, 30.0, 20.0], 0.6, 2),
                                    (2, 1, [12.0, 21.0, 30.0, 15.0], 0.5, 1), (2, 3, [150.0, 10.0, 10.0, 10.0], 0.8, 3),
                                    (2, 2, [100.0, 50.0, 30.0, 20.0], 0.7, 2)])
    truth = [(i, c, [b[0] + 40, *b[1:]] if k == moved else b) for k, (i, c, b) in enumerate(TRUTH)]
    gt = COCO(str(coco_truth(tmp_path / "truth.json", truth)))
    ev = COCOeval(gt, gt.loadRes(data["annotations"]), "bbox")
    ev.params.maxDets = [1, 10, 500]
    ev.evaluate()
    ev.accumulate()
    ev.summarize()
    # with the cell phone (category 3) moved away, its one box is a miss: that category's AP is 0
    per_category = ev.eval["precision"][0, :, :, 0, 2].max(axis=0)  # IoU 0.5, all areas, 500 dets
    assert per_category[2] == pytest.approx(expected) and per_category[:2] == pytest.approx([1.0, 1.0])
    assert not list(tmp_path.glob(".*"))  # temporary parts removed


def test_the_coco_file_is_exactly_the_documented_layout(tmp_path):
    path = tmp_path / "a.coco.json"
    write_all(CocoWriter(path, NAMES, 200, 120, "clip"))
    ann = [{"id": k + 1, "image_id": image, "category_id": category, "bbox": [float(v) for v in box],
            "area": float(box[2] * box[3]), "iscrowd": 0, "segmentation": [], "score": score, "track_id": tid}
           for k, ((image, category, box), score, tid) in enumerate(zip(TRUTH, [0.9, 0.6, 0.5, 0.8, 0.7], [1, 2, 1, 3, 2]))]
    assert json.loads(path.read_text()) == {
        "info": {"description": "scope detect results", "video": "clip"},
        "images": [{"id": i + 1, "file_name": f"clip/{i + 1:07d}.jpg", "width": 200, "height": 120, "frame_index": i}
                   for i in range(2)],
        "annotations": ann,
        "categories": [{"id": 1, "name": "car"}, {"id": 2, "name": "truck"}, {"id": 3, "name": "cell phone"}],
    }


def test_visdrone_keeps_the_tracker_order_among_equal_scores(tmp_path):
    path = tmp_path / "a.visdrone.txt"
    writer = VisDroneWriter(path, NAMES)
    tied = Detections([[0, 0, 4, 4], [10, 0, 14, 4], [20, 0, 24, 4], [30, 0, 34, 4]], [0.5, 0.9, 0.5, 0.5],
                      [0, 0, 1, 0], [7, 3, 5, 9])
    writer.write(FrameResult(0, np.zeros((40, 40, 3), np.uint8), tied, []))
    publish(writer.finish())
    assert [line.split(",")[1] for line in path.read_text().splitlines()] == ["3", "7", "5", "9"]


def test_aborting_twice_or_after_finishing_is_harmless(tmp_path):
    for writer in (MotWriter(tmp_path / "a.mot.txt"), VideoWriter(tmp_path / "a.mp4", NAMES, 200, 120, 10)):
        writer.write(results()[0])
        writer.finish()
        writer.abort()
        writer.abort()
    assert list(tmp_path.iterdir()) == []


def test_the_annotation_marks_tracks_regions_and_key_frames_where_they_are():
    from scopecli.writers.video import annotate

    image = np.zeros((120, 200, 3), np.uint8)
    tracks = Detections([[60, 60, 100, 90]], [0.9], [1], [4])
    key = annotate(FrameResult(6, image.copy(), tracks, [(0, 40, 120, 120)]), NAMES)
    colour = key[60, 80]  # the track's top edge, in its own colour
    assert colour.max() >= 64 and (key[75, 80] == 0).all()  # the box is an outline
    assert (key[90, 80] == colour).all() and (key[75, 60] == colour).all() and (key[75, 100] == colour).all()
    other = annotate(FrameResult(6, image.copy(), Detections([[60, 60, 100, 90]], [0.9], [1], [5]), []), NAMES)
    assert (other[60, 80] != colour).any()  # each track id has its colour
    # the region the detector saw: a 2 px outline in amber
    assert (key[80, 118] == (0, 215, 255)).all() and (key[80, 119] == (0, 215, 255)).all() and (key[80, 117] == 0).all()
    assert (key[40, 50] == (0, 215, 255)).all() and (key[41, 50] == (0, 215, 255)).all() and (key[42, 50] == 0).all()
    # the badge: red DETECT on key-frames, grey on the others, in a black box at the top left
    badge = key[:26, :150].reshape(-1, 3)
    assert ((badge == (0, 0, 255)).all(1)).sum() > 50 and (key[27, 10] == 0).all()
    skipped = annotate(FrameResult(6, image.copy(), tracks, []), NAMES)[:26, :150].reshape(-1, 3)
    assert not (skipped == (0, 0, 255)).all(1).any() and ((skipped == (160, 160, 160)).all(1)).sum() > 50
    assert (skipped == (0, 215, 255)).all(1).sum() == 0
    # the label ("4 truck") above the box, from its left edge; "4" alone (a class the names lack) is shorter
    plain = annotate(FrameResult(6, image.copy(), tracks, []), NAMES)
    ys, xs = np.nonzero(plain[44:60, 50:160].any(2))
    assert ys.max() + 44 < 60 and xs.min() + 50 == 60 and 85 <= xs.max() + 50 <= 100
    bare = annotate(FrameResult(6, image.copy(), Detections([[60, 60, 100, 90]], [0.9], [7], [4]), []), NAMES)
    assert np.nonzero(bare[44:60, 50:160].any(2))[1].max() + 50 < 70


def test_marks_grow_with_the_frame_so_they_stay_visible_in_4k():
    from scopecli.writers.video import annotate

    big = annotate(FrameResult(0, np.zeros((2160, 3840, 3), np.uint8), Detections.empty(), [(0, 0, 1280, 1080)]), NAMES)
    across = (big[500, 1260:1300] == (0, 215, 255)).all(1)  # the region's right edge, at x 1279
    assert across[1279 - 1260] and 6 <= across.sum() <= 8  # 2 px per 1280 px of width: 6 px at 4K
    assert (big[:78, :450] == (0, 0, 255)).all(2).sum() > 400 and (big[79, 10] == 0).all()


def test_a_writer_keeps_its_target_untouched_until_the_commit(tmp_path):
    target = tmp_path / "a.mot.txt"
    target.write_text("an older run\n")
    writer = MotWriter(target)
    for r in results():
        writer.write(r)
    pairs = writer.finish()
    assert target.read_text() == "an older run\n"  # written under another name until published
    assert [temp.name.startswith(".a.mot.partial-") for temp, _ in pairs] == [True]
    publish(pairs)
    assert target.read_text().startswith("1,1,") and not list(tmp_path.glob(".*"))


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


@pytest.mark.parametrize("size, max_width, threads", [((1920, 1080), None, 1), ((3840, 2160), 1920, 1),
                                                     ((3840, 2160), 0, 0)])
def test_the_video_encodes_on_one_thread_up_to_1080p_and_on_ffmpegs_choice_above(tmp_path, size, max_width, threads):
    writer = VideoWriter(tmp_path / "a.mp4", NAMES, *size, 10, max_width=max_width)
    assert writer.encoder.stream.codec_context.thread_count == threads
    writer.abort()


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


def test_coco_rounds_boxes_to_hundredths_and_scores_to_four_places(tmp_path):
    path = tmp_path / "a.coco.json"
    writer = CocoWriter(path, NAMES, 200, 120, "clip")
    writer.write(FrameResult(0, np.zeros((120, 200, 3), np.uint8),
                             Detections([[10.1234, 20.5678, 40.0, 35.25]], [0.912345], [0], [1]), []))
    publish(writer.finish())
    (a,) = json.loads(path.read_text())["annotations"]
    assert a["bbox"] == [10.12, 20.57, 29.88, 14.68] and a["area"] == 438.65 and a["score"] == 0.9123


def test_an_error_inside_a_writer_reaches_the_caller_and_names_the_file_it_concerns(tmp_path):
    from scopecli.writers import BackgroundWriters

    class Bug(MotWriter):
        def write(self, result):
            raise ValueError("a bug in a writer")

    writers = BackgroundWriters([Bug(tmp_path / "a.mot.txt")])
    writers.write(results()[0])
    with pytest.raises(ValueError, match="a bug in a writer"):
        writers.commit()
    writers.abort()
    writers = BackgroundWriters([MotWriter(tmp_path / "b.mot.txt")])
    writers.write(results()[0])
    summary = tmp_path / "gone" / "b.summary.json"  # its folder is missing: the summary cannot be written
    with pytest.raises(ScopeError, match=r"gone/b.summary.json: cannot write \(No such file or directory\)"):
        writers.commit({summary: "{}"})
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_a_video_the_encoder_cut_short_is_an_error_that_says_so(tmp_path):
    writer = VideoWriter(tmp_path / "a.mp4", NAMES, 200, 120, 10)
    writer.write(results()[0])
    writer.frames += 1  # as when a full disk ate the last frame
    with pytest.raises(ScopeError, match=r"a.mp4: cannot write \(the encoder stored 1 of 2 frames; is the disk full\?\)"):
        writer.finish()
    writer.abort()


def test_the_badge_and_labels_read_on_any_background():
    from scopecli.writers.video import annotate

    grey = np.full((120, 200, 3), 100, np.uint8)
    tracks = Detections([[60, 60, 100, 90]], [0.9], [1], [4])
    key = annotate(FrameResult(6, grey.copy(), tracks, []), NAMES)
    assert (key[25, 149] == 0).all() and (key[0, 0] == 0).all()  # a black box, (0, 0) to (150, 26)
    assert (key[27, 10] == 100).all() and (key[10, 151] == 100).all()
    colour = key[60, 80]
    assert not (key[61:90, 61:100] != 100).any()  # the label sits above the box, nothing inside it
    late = annotate(FrameResult(99, grey.copy(), tracks, []), NAMES)  # "track 100": a wider number
    assert np.nonzero((late[:26, :150] == (160, 160, 160)).all(2))[1].max() > \
        np.nonzero((key[:26, :150] == (160, 160, 160)).all(2))[1].max()
    assert colour.tolist() != [100, 100, 100]


def test_track_marks_keep_their_colour_place_and_weight_on_every_frame_and_size():
    import cv2

    from scopecli.writers.video import annotate

    black = np.zeros((120, 200, 3), np.uint8)
    one = Detections([[60, 60, 100, 90]], [0.9], [0], [4])
    first, later = (annotate(FrameResult(i, black.copy(), one, []), NAMES) for i in (0, 50))
    colour = first[60, 80]
    assert (later[60, 80] == colour).all()  # a track keeps its colour from frame to frame
    label = first[44:60, 50:160]
    brightest = label.reshape(-1, 3)[label.reshape(-1, 3).astype(int).sum(1).argmax()] / colour
    assert brightest.min() > 0.5 and np.ptp(brightest) < 0.05  # the label is the track's colour (antialiased)
    width = {}
    for cls in (0, 2, 3):  # "4 car", "4 cell phone", and a class the names lack: "4" alone, no error
        image = annotate(FrameResult(0, black.copy(), Detections([[60, 60, 100, 90]], [0.9], [cls], [4]), []), NAMES)
        width[cls] = np.nonzero(image[44:60, 50:200].any(2))[1].max()
    assert width[3] < width[0] < width[2]
    # the badge says DETECT and the frame number, as wide as OpenCV sets that text
    key = annotate(FrameResult(6, black.copy(), one, [(0, 0, 10, 10)]), NAMES)
    red = np.nonzero((key[:26, :150] == (0, 0, 255)).all(2))[1]
    (text_width, _), _ = cv2.getTextSize("DETECT 7", cv2.FONT_HERSHEY_SIMPLEX, 0.6, 2)
    assert 5 <= red.min() <= 8 and abs((red.max() - red.min() + 1) - text_width) <= 6
    grey = np.nonzero((annotate(FrameResult(6, black.copy(), one, []), NAMES)[:26, :150] == 160).all(2))[1]
    (text_width, _), _ = cv2.getTextSize("track 7", cv2.FONT_HERSHEY_SIMPLEX, 0.6, 2)
    assert abs((grey.max() - grey.min() + 1) - text_width) <= 6
    # a scaled video draws each track where its box lands at that size; lines grow with the frame
    half = annotate(FrameResult(0, np.zeros((240, 400, 3), np.uint8), Detections([[120, 120, 200, 180]], [0.9], [0], [4]),
                                []), NAMES, size=(200, 120))
    assert (half[60, 80] == colour).all() and (half[75, 100] == colour).all() and not half[75, 80].any()
    big = annotate(FrameResult(0, np.zeros((2160, 3840, 3), np.uint8), Detections([[600, 600, 1000, 900]], [0.9], [0], [4]),
                               []), NAMES)
    assert (big[750, 590:610] == colour).all(1).sum() == 5  # the left edge: 3 px lines are 5 px wide in OpenCV

"""Segment spans and id stitching on hand-made tracks, and joining encoded parts."""

from __future__ import annotations

import cv2
import numpy as np

from scopecli.core.detections import Detections
from scopecli.segments import Part, spans, stitch
from scopecli.sources.frames import VideoSource
from scopecli.writers.encoder import Mp4Encoder, concat_mp4


def test_segments_start_every_s_seconds_and_run_two_seconds_into_the_next():
    assert spans(0, 120, 10, 3) == [(0, 50), (30, 80), (60, 110), (90, 120)]
    assert spans(0, 100, 10, 3) == [(0, 50), (30, 80), (60, 100)]  # a start inside the last overlap adds nothing
    assert spans(0, 40, 10, 3) == [(0, 40)]
    assert spans(15, 75, 10, 3) == [(15, 65), (45, 75)]  # a part of the video (--start, --end)


def boxes_at(x: float, ids: list[int]) -> Detections:
    xyxy = [[x + 40 * k, 10, x + 40 * k + 20, 30] for k in range(len(ids))]
    return Detections(xyxy, [0.9] * len(ids), [0] * len(ids), ids)


def test_the_later_segment_takes_the_ids_of_the_tracks_it_covers_and_new_objects_new_ids():
    earlier = Part(0, 20, [(i, boxes_at(i, [1, 2]), []) for i in range(20)])
    # the later tracker numbers from 1 again: its 1 and 2 are the earlier 2 and 1; its 3 is new
    later = Part(10, 30, [(i, boxes_at(i, [2, 1]) if i < 15 else Detections.merge([boxes_at(i, [2, 1]),
                                                                                    boxes_at(i + 200, [3])]), [(0, 0, 9, 9)])
                          for i in range(10, 30)])
    out = stitch([earlier, later])
    assert [i for i, _, _ in out] == list(range(30))  # every frame once
    assert all(r == [] for i, _, r in out if i < 15) and all(r == [(0, 0, 9, 9)] for i, _, r in out if i >= 15)
    assert out[14][1].tracker_id.tolist() == [1, 2]  # the earlier segment up to half the overlap
    assert out[15][1].tracker_id.tolist() == [1, 2, 3]  # same objects, same ids; the new one gets 3
    assert out[29][1].tracker_id.tolist() == [1, 2, 3]


def test_tracks_that_share_too_few_overlap_frames_are_not_joined():
    earlier = Part(0, 20, [(i, boxes_at(i, [1]), []) for i in range(20)])
    later = Part(10, 30, [(i, boxes_at(i, [1]) if i >= 18 else Detections.empty(), []) for i in range(10, 30)])
    out = stitch([earlier, later])
    assert out[29][1].tracker_id.tolist() == [2]  # seen together on 2 frames only: another object


def test_parts_encoded_apart_join_into_one_video_frame_for_frame(tmp_path):
    rng = np.random.default_rng(0)
    images = [cv2.GaussianBlur(rng.integers(0, 255, (120, 160, 3), dtype=np.uint8), (0, 0), 2) for _ in range(12)]
    parts = []
    for k in range(3):
        encoder = Mp4Encoder(tmp_path / f"part{k}.mp4", 10, 160, 120)
        for image in images[4 * k:4 * k + 4]:
            encoder.write(image)
        encoder.close()
        parts.append(tmp_path / f"part{k}.mp4")
    assert concat_mp4(parts, tmp_path / "whole.mp4") == 12
    whole = list(VideoSource(tmp_path / "whole.mp4"))
    pieces = [frame for part in parts for frame in VideoSource(part)]
    assert len(whole) == 12 and all(np.array_equal(a, b) for a, b in zip(whole, pieces))
    assert VideoSource(tmp_path / "whole.mp4").count == 12

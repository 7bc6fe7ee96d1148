"""Tracking on a video the test writes: textured vehicles over textured ground, camera panning.
True boxes are fed as detections on key-frames only; between them the tracker is on its own."""

import numpy as np
import pytest
from conftest import KIT_MOS, SHARED, need
from scipy.optimize import linear_sum_assignment

from scopecli.core import boxes
from scopecli.core.detections import Detections
from scopecli.data.datasets import open_dataset, read_yolo
from scopecli.data.synth import ProceduralScene, write_video
from scopecli.sources.frames import VideoSource
from scopecli.tracking.motion import FlowMotion, OpenCVMotion
from scopecli.tracking.tracker import FRESH, Tracker

FRAMES, KEY_EVERY = 40, 8


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    path = tmp_path_factory.mktemp("clip") / "pan.mp4"
    scene = ProceduralScene(960, 540, n_objects=25, seed=7, size_range=(30, 50), speed=2.5, pan=(3.0, 1.5))
    truth = write_video(str(path), scene, FRAMES)
    return path, truth


def truth_detections(frame):
    return Detections(frame.xyxy, np.ones(len(frame.xyxy)), np.zeros(len(frame.xyxy)))


def follow(clip, motion, frames=FRAMES):
    path, truth = clip
    tracker = Tracker(motion)
    owner: dict[int, int] = {}  # track id -> vehicle id it was started on
    switches, overlaps = 0, []
    for i, image in zip(range(frames), VideoSource(path)):
        tracker.advance(image)
        key = i % KEY_EVERY == 0
        out = tracker.update(truth_detections(truth[i]) if key else None, [(0, 0, 960, 540)] if key else [])
        iou = boxes.iou(truth[i].xyxy, out.xyxy)
        best = iou.argmax(1)
        for vehicle, k, value in zip(truth[i].ids, best, iou.max(1)):
            tid = int(out.tracker_id[k])
            if value >= 0.3 and owner.setdefault(tid, int(vehicle)) != vehicle:
                switches += 1
            if not key:
                overlaps.append(value)
    return np.array(overlaps), switches


def test_flow_keeps_boxes_on_objects_and_ids_stable(clip):
    overlaps, switches = follow(clip, FlowMotion())
    assert np.median(overlaps) > 0.85, "boxes drift off the vehicles between key-frames"
    assert np.mean(overlaps > 0.5) > 0.9
    assert switches <= 2  # vehicles that pass over each other may swap once


def test_flow_keeps_fast_vehicles_by_searching_where_their_own_motion_takes_them(tmp_path):
    # vehicles of 30-50 px at up to 20 px a frame, seen by the detector every 8th frame: searched
    # for where the camera alone would take them, 0.82 of the boxes between key-frames kept an
    # IoU of 0.5 with their vehicle; searched for where their last motion takes them, 0.92, and
    # with new tracks looked for at 16 guesses for LK too, 0.94, and by their image, 0.97
    path = tmp_path / "fast.mp4"
    scene = ProceduralScene(960, 540, n_objects=25, seed=7, size_range=(30, 50), speed=20.0, pan=(3.0, 1.5))
    overlaps, _ = follow((path, write_video(str(path), scene, FRAMES)), FlowMotion())
    assert np.mean(overlaps > 0.5) > 0.88


def test_flow_follows_the_fast_cars_of_real_aerial_video_from_their_first_frame():
    """KIT MOS: cars of about 40 px, one in six moving 8-35 px a frame. Every labelled car of
    a frame starts a track (motion unknown) and the flow alone carries it four frames; a car is
    followed while its box keeps an IoU of 0.5 with its label (labels linked frame to frame by
    their centres, within 60 px). Searched for where the camera alone takes them, 0.48 of the
    fast cars were followed one frame and 0.18 four; at their own last motion after the
    first, 0.48 and 0.45; searched for as well on their first frame, at 16 guesses for LK
    (8 headings, a third and two thirds of their length away), 0.69 and 0.65, by their image
    (`motion.SEARCH_REACH`), 0.94 and 0.88."""
    seq = read_yolo(need(KIT_MOS))
    frames, truth = list(seq.frames), seq.truth
    centres = [t.center for t in truth]
    link = []
    for a, b in zip(centres, centres[1:]):
        d = np.linalg.norm(a[:, None] - b[None], axis=2)
        rows, cols = linear_sum_assignment(d)
        step = np.full(len(a), -1)
        step[rows[d[rows, cols] < 60]] = cols[d[rows, cols] < 60]
        link.append(step)
    kept = {1: [], 4: []}
    for k in range(len(frames) - 4):
        motion, ids, xyxy = FlowMotion(), np.arange(len(truth[k])), truth[k].xyxy.astype(np.float32)
        motion.advance(frames[k], ids, xyxy)
        at, fast = np.arange(len(ids)), None
        for h in range(1, 5):
            xyxy, _ = motion.advance(frames[k + h], ids, xyxy)
            at = np.where(at >= 0, link[k + h - 1][np.maximum(at, 0)], -1)
            if fast is None:
                fast = (at >= 0) & (np.linalg.norm(centres[k + 1][np.maximum(at, 0)] - centres[k], axis=1) > 8)
            if h in kept:
                still = fast & (at >= 0)
                kept[h] += list(np.diag(boxes.iou(xyxy[still], truth[k + h].xyxy[at[still]])) >= 0.5)
    assert len(kept[1]) > 50
    assert np.mean(kept[1]) > 0.85 and np.mean(kept[4]) > 0.8, {h: np.mean(v) for h, v in kept.items()}


def test_flow_started_before_the_update_moves_every_box_as_flow_after_it(clip):
    # the pipeline starts frame t+1's flow while frame t is planned and updated
    # (`Tracker.forecast`); boxes the update changed or added are redone at t+1, the rest kept
    path, truth = clip
    images = list(zip(range(FRAMES), VideoSource(path)))
    greys = [FlowMotion().prepare(image) for _, image in images]
    waits, starts = Tracker(FlowMotion()), Tracker(FlowMotion())
    job, kept, redone = None, 0, 0
    for i, image in images:
        forecast = job() if job else None
        if forecast is not None:
            held = forecast.rows(starts.tracks.tracker_id, starts.tracks.xyxy)  # 960 wide: work pixels
            kept, redone = kept + (held >= 0).sum(), redone + (held < 0).sum()
        waits.advance(image, greys[i])
        starts.advance(image, greys[i], forecast)
        job = starts.forecast(images[i + 1][1], greys[i + 1]) if i + 1 < len(images) else None
        # key frames look at the left half only: tracks on the right keep the boxes flow gave them
        dets = truth_detections(truth[i])[truth[i].xyxy[:, 2] < 480] if i % KEY_EVERY == 0 else None
        regions = [(0, 0, 480, 540)] if dets is not None else []
        a, b = waits.update(dets, regions), starts.update(dets, regions)
        assert a.tracker_id.tolist() == b.tracker_id.tolist(), i
        assert np.array_equal(a.xyxy, b.xyxy), i
    assert kept > redone > 0  # both paths ran


def test_every_track_ends_where_the_frames_change_scene_and_not_between_frames_of_one():
    one, other = (ProceduralScene(960, 540, n_objects=10, seed=s, size_range=(30, 50), pan=(3.0, 1.5)) for s in (1, 2))
    frames = [one.step() for _ in range(3)] + [other.step() for _ in range(3)]
    frames.append(ProceduralScene(640, 360, n_objects=5, seed=3).step())  # another size
    tracker, cuts, alive = Tracker(FlowMotion()), [], []
    for i, frame in enumerate(frames):
        tracker.advance(frame.image)
        cuts.append(tracker.cut)
        alive.append(len(tracker.update(truth_detections(frame.truth) if i in (0, 3) else None)))
    assert cuts == [False, False, False, True, False, False, True]
    assert alive == [10, 10, 10, 10, 10, 10, 0]  # frame 3: the old tracks ended, the detections start new ones
    assert tracker.next_id == 21


def test_frames_too_far_apart_for_the_tracks_are_cuts_though_the_ground_follows():
    """One scene, its vehicles tracked: consecutive frames follow; the same scene sampled every
    30th frame (a time-lapse) moves the vehicles further than the flow can carry them while the
    camera's ground still follows, so each such frame is a cut and its tracks end."""
    def cuts(every: int) -> tuple[list[bool], list[float]]:
        scene = ProceduralScene(960, 540, n_objects=20, seed=5, size_range=(30, 50), speed=4.0, pan=(1.0, 0.5))
        motion, found, ground = FlowMotion(), [], []
        for i in range(6 * every):
            frame = scene.step()
            if i % every == 0:
                before = motion.prev
                motion.advance(frame.image, frame.truth.ids, frame.truth.xyxy)
                found.append(motion.cut)
                if before is not None:  # the share of the ground's points that followed
                    none = np.zeros((0, 4), np.float32)
                    ground.append(motion._flow(before, motion.prev, none, none[:, :2], none[:, 0] > 0)[4])
        return found, ground

    consecutive, _ = cuts(1)
    sampled, ground = cuts(30)
    assert not any(consecutive)
    assert sum(sampled[1:]) >= 4 and min(ground) > 0.5, (sampled, ground)


def test_boxes_a_look_finds_empty_make_every_frame_a_cut_until_a_look_finds_them_held():
    """A hovering camera over ground that follows, five tracks (too few for the flow's own
    rule): a tile look finding no vehicle under four of them says the boxes are stale, so the
    next frame is a cut though the ground follows; looks finding vehicles under nine in ten of
    the boxes the flow carried there end it. The whole frame, shrunk into the detector,
    tells nothing."""
    ground = ProceduralScene(960, 540, n_objects=0, seed=4).step().image
    tracked = np.array([[100, 100, 140, 130], [300, 100, 340, 130], [100, 300, 140, 330],
                        [300, 300, 340, 330], [700, 200, 740, 230]], np.float32)
    left, whole = (0, 0, 480, 540), (0, 0, 960, 540)
    elsewhere = Detections(np.array([[200, 450, 240, 480]], np.float32), np.ones(1), np.zeros(1))
    tracker = Tracker(FlowMotion(), max_misses=5)  # the boxes stay to be judged
    tracker.advance(ground)
    tracker.update(Detections(tracked, np.ones(5), np.zeros(5)), [whole])
    tracker.advance(ground)
    tracker.update(elsewhere, [whole], tiles=[])  # the whole frame alone: no judgement
    assert not tracker.stale and len(tracker.tracks) == 6
    tracker.advance(ground)
    assert not tracker.cut
    tracker.update(elsewhere, [left])  # four boxes in the tile, none found: stale
    assert tracker.stale
    found = Detections(np.concatenate([tracked[:4], elsewhere.xyxy]), np.ones(5), np.zeros(5))
    for look in range(2):  # held again: the share over two looks must pass a higher bar than stale's
        tracker.advance(ground)
        assert tracker.cut and not tracker.motion.cut and len(tracker.tracks) == 0
        tracker.update(found, [whole, left], tiles=[left])  # every carried box in the tile found
        assert tracker.stale == (look == 0)  # 5 of 9 over the last two looks, then 10 of 10
    tracker.advance(ground)
    assert not tracker.cut and len(tracker.tracks) == 5


def test_after_frames_too_far_apart_for_the_tracks_every_frame_is_a_cut_until_looks_find_them_held():
    """The time-lapse of the test above: the flow's own rule (`lapse`) makes the tracks stale,
    so the following frames are cuts too, though from them on too few boxes are left to tell."""
    scene = ProceduralScene(960, 540, n_objects=20, seed=5, size_range=(30, 50), speed=4.0, pan=(1.0, 0.5))
    tracker, cuts = Tracker(FlowMotion()), []
    for i in range(4 * 30):
        frame = scene.step()
        if i % 30 == 0:
            tracker.advance(frame.image)
            cuts.append((tracker.motion.cut, tracker.motion.lapse, tracker.cut))
            tracker.update(truth_detections(frame.truth)[:3] if i else truth_detections(frame.truth), [])
    assert cuts[1] == (True, True, True)  # twenty tracks lost while the ground follows
    assert cuts[2:] == [(False, False, True)] * 2  # three boxes: the flow cannot tell; stale still


def test_the_tracks_of_real_video_are_never_stale_and_those_of_a_real_time_lapse_are():
    """KIT MOS (consecutive frames of real video) and DJI_0005 (frames of a hovering drone
    seconds apart), their true boxes given on tile looks every fourth frame."""
    def stale(folder: str) -> list[bool]:
        seq = open_dataset(need(SHARED / "data" / "aerial-cars" / folder))[0]
        tracker, out = Tracker(FlowMotion()), []
        for i, (image, truth) in enumerate(zip(seq.frames, seq.truth)):
            tracker.advance(image)
            out.append(tracker.stale)
            h, w = image.shape[:2]
            tiles = [(0, 0, w // 2, h), (w // 2, 0, w, h)]
            key = i % 4 == 0 or tracker.cut
            tracker.update(truth_detections(truth) if key else None, tiles if key else [])
        return out

    assert not any(stale("kit-ais/MOS"))
    assert sum(stale("dji/DJI_0005")) >= 10


@pytest.mark.slow
def test_csrt_follows_the_same_clip(clip):
    overlaps, _ = follow(clip, OpenCVMotion("csrt"), frames=2 * KEY_EVERY)  # ~20 ms per object per frame
    assert np.median(overlaps) > 0.6


def test_camera_motion_is_recovered_on_textured_ground():
    scene = ProceduralScene(640, 360, n_objects=0, seed=1, pan=(4.0, -2.0))
    flow = FlowMotion()
    a, b = scene.step().image, scene.step().image
    flow.advance(a, np.zeros(0), np.zeros((0, 4), np.float32))
    flow.advance(b, np.zeros(0), np.zeros((0, 4), np.float32))
    np.testing.assert_allclose(flow.camera[:, 2], [-4.0, 2.0], atol=0.3)


def lifecycle_tracker():
    return Tracker(FlowMotion(), max_misses=2, max_lost=3)


TEXTURED = np.random.default_rng(0).integers(0, 255, (200, 300, 3), dtype=np.uint8)


def test_unmatched_detection_starts_a_track_and_a_match_keeps_its_id():
    t = lifecycle_tracker()
    t.advance(TEXTURED)
    first = t.update(Detections([[10, 10, 30, 30]], [0.9], [0]), [(0, 0, 300, 200)])
    t.advance(TEXTURED)
    again = t.update(Detections([[11, 10, 31, 30], [100, 100, 120, 120]], [0.8, 0.7], [0, 1]), [(0, 0, 300, 200)])
    assert first.tracker_id.tolist() == [1]
    assert sorted(again.tracker_id.tolist()) == [1, 2]
    np.testing.assert_allclose(again[again.tracker_id == 1].xyxy, [[11, 10, 31, 30]])


def test_a_track_the_detector_should_have_seen_ages_out_but_one_outside_the_look_stays():
    t = lifecycle_tracker()
    t.advance(TEXTURED)
    t.update(Detections([[10, 10, 30, 30], [200, 100, 220, 120]], [0.9, 0.9], [0, 0]), [(0, 0, 300, 200)])
    t.advance(TEXTURED)
    assert t.update(Detections.empty(), [(0, 0, 150, 200)]).tracker_id.tolist() == [1, 2]  # one miss
    t.advance(TEXTURED)
    assert t.update(Detections.empty(), [(0, 0, 150, 200)]).tracker_id.tolist() == [2]  # second miss
    for _ in range(5):
        t.advance(TEXTURED)
        assert t.update(None).tracker_id.tolist() == [2]  # skipped frames age nothing


def test_a_track_ends_after_max_lost_frames_the_tracker_cannot_see():
    t = lifecycle_tracker()
    flat = np.full((200, 300, 3), 90, np.uint8)  # no texture: optical flow finds nothing
    t.advance(flat)
    t.update(Detections([[50, 50, 80, 80]], [0.9], [0]), [])
    alive = []
    for _ in range(5):
        t.advance(flat)
        alive.append(len(t.update(None)))
    assert alive == [1, 1, 1, 0, 0]  # lost 1, 2, 3 frames: kept; the 4th ends it


def test_a_track_whose_centre_leaves_the_frame_ends():
    t = lifecycle_tracker()
    t.advance(TEXTURED)
    t.update(Detections([[280, 10, 330, 30], [50, 50, 80, 80]], [0.9, 0.9], [0, 0]), [])
    t.advance(TEXTURED)
    assert t.update(None).tracker_id.tolist() == [2]


def test_the_median_of_the_points_that_tracked_is_numpys_nanmedian():
    from scopecli.tracking.motion import _median_of_valid

    rng = np.random.default_rng(4)
    disp = rng.normal(0, 3, (200, 9, 2)).astype(np.float32)
    lost = rng.random((200, 9)) < 0.4
    lost[0], lost[1, 1:] = False, True  # all nine points, and a single one
    lost[2, 0] = True  # leave 8: an even count, the mean of the middle two
    disp[lost] = np.nan
    disp[lost.all(1)] = 0.0  # as the flow does: no row is all NaN
    np.testing.assert_array_equal(_median_of_valid(disp), np.nanmedian(disp, axis=1))


class Scripted:
    """A motion model that moves every box by a set offset and reports what it is told it
    saw: the tracker's bookkeeping, apart from any optical flow."""

    cut = lapse = False

    def __init__(self) -> None:
        self.shift, self.seen, self.searching, self.anchored = (0.0, 0.0), True, False, []
        self.found = np.zeros(0, dtype=bool)

    def prepare(self, frame):
        return None

    def advance(self, frame, ids, xyxy, prepared=None, forecast=None):
        dx, dy = self.shift
        self.found = np.full(len(ids), self.searching)
        return xyxy + np.array([dx, dy, dx, dy], np.float32), np.full(len(ids), self.seen)

    def forecast(self, frame, ids, xyxy, prepared=None):
        return None

    def anchor(self, frame, ids, xyxy):
        self.anchored += ids.tolist()

    def forget(self, ids):
        pass


FRAME = np.zeros((200, 300, 3), np.uint8)


@pytest.mark.parametrize("frames, stale", [(2, True), (FRESH, True), (FRESH + 1, False)])
def test_only_boxes_a_detection_set_lately_tell_a_look_the_tracks_are_stale(frames, stale):
    """Boxes carried long since a detection set them drift off their vehicles in video too
    (scout at 0.1 on its procedural validation scenes: a look found a vehicle under 0.94-1.0
    of the boxes set within 30 frames, under 0.55 and 0.68 of those older than 60), so a look finding old boxes
    empty says nothing of frames too far apart: four boxes found empty are stale after
    FRESH frames, not after one more."""
    t = Tracker(Scripted(), max_misses=5)
    t.advance(FRAME)
    four = np.array([[10, 10, 30, 30], [10, 60, 30, 80], [60, 10, 80, 30], [60, 60, 80, 80]], np.float32)
    t.update(Detections(four, np.ones(4), np.zeros(4)), [(0, 0, 300, 200)])
    for _ in range(frames):
        t.advance(FRAME)
        t.update(None)
    t.update(Detections(np.array([[200, 150, 220, 170]], np.float32), np.ones(1), np.zeros(1)), [(0, 0, 150, 200)])
    assert t.stale == stale


@pytest.mark.parametrize("searched", [False, True])
def test_a_box_found_by_a_search_is_judged_unmatched_where_it_was(searched):
    """The search puts a box whose vehicle left on whatever looks like that vehicle (in a
    time-lapse, often another car), so a look finding a vehicle there says nothing of the
    boxes holding: four boxes moved onto detections, followed, hold; searched for, they are
    stale."""
    motion = Scripted()
    t = Tracker(motion, max_misses=5)
    t.advance(FRAME)
    four = np.array([[10, 10, 30, 30], [10, 60, 30, 80], [60, 10, 80, 30], [60, 60, 80, 80]], np.float32)
    t.update(Detections(four, np.ones(4), np.zeros(4)), [(0, 0, 300, 200)])
    motion.shift, motion.searching = (40.0, 0.0), searched
    t.advance(FRAME)
    t.update(Detections(four + [40, 0, 40, 0], np.ones(4), np.zeros(4)), [(0, 0, 150, 200)])
    assert t.stale == searched


def test_a_track_seen_again_starts_its_lost_count_afresh():
    motion = Scripted()
    t = Tracker(motion, max_lost=2)
    t.advance(FRAME)
    t.update(Detections([[50, 50, 80, 80]], [0.9], [0]), [])
    alive = []
    for seen in (False, False, True, False, False, False):
        motion.seen = seen
        t.advance(FRAME)
        alive.append(len(t.update(None)))
    assert alive == [1, 1, 1, 1, 1, 0]


@pytest.mark.parametrize("shift,kept", [((-40, 0), [2]), ((0, -40), [2]), ((0, 120), [1]), ((180, 0), [1]),
                                        ((-25, -20), [1, 2]), ((179, 0), [1, 2]), ((0, 29), [1, 2]), ((0, 30), [1])])
def test_tracks_end_when_their_centre_leaves_by_any_edge(shift, kept):
    motion = Scripted()
    t = Tracker(motion)
    t.advance(FRAME)
    t.update(Detections([[10, 10, 40, 30], [100, 150, 140, 190]], [0.9, 0.9], [0, 0]), [])  # centres (25, 20), (120, 170)
    motion.shift = shift
    t.advance(FRAME)
    assert t.update(None).tracker_id.tolist() == kept  # a centre at 0 is inside; at the width or height, outside


def test_returned_boxes_are_clipped_to_the_frame_on_every_side():
    motion = Scripted()
    t = Tracker(motion)
    t.advance(FRAME)
    t.update(Detections([[-10, -5, 40, 30], [280, 190, 320, 215]], [0.9, 0.9], [0, 0]), [])
    np.testing.assert_allclose(t.update(None).xyxy, [[0, 0, 40, 30], [280, 190, 300, 200]])
    assert t.tracks.xyxy[0, 0] == -10  # the tracks themselves keep their whole box


def test_a_match_takes_the_detections_box_class_and_score_and_clears_its_misses():
    motion = Scripted()
    t = Tracker(motion, max_misses=2)
    t.advance(FRAME)
    t.update(Detections([[10, 10, 40, 40]], [0.9], [0]), [])
    t.advance(FRAME)
    t.update(Detections.empty(), [(0, 0, 100, 100), (200, 0, 300, 200)])  # inside the first region: a miss
    assert t.misses.tolist() == [1]
    t.advance(FRAME)
    out = t.update(Detections([[12, 11, 42, 41]], [0.6], [3]), [(0, 0, 100, 100)])
    assert (out.tracker_id.tolist(), out.class_id.tolist(), out.confidence.tolist()) == ([1], [3], [pytest.approx(0.6)])
    assert t.misses.tolist() == [0] and motion.anchored == [1, 1]
    t.advance(FRAME)
    t.update(Detections.empty(), [(0, 0, 100, 100)])
    assert len(t.tracks) == 1  # one miss after the match: still there


@pytest.mark.parametrize("half_life", [Tracker.SCORE_HALF_LIFE, 10.0, 0.0])
def test_a_carried_box_reports_its_score_halved_every_half_life_until_a_detection_sets_it(half_life):
    t = Tracker(Scripted(), score_half_life=half_life)
    t.advance(FRAME)
    scores = [t.update(Detections([[10, 10, 40, 40]], [0.8], [0]), []).confidence[0]]
    for _ in range(30):
        t.advance(FRAME)
        scores.append(t.update(None).confidence[0])
    t.advance(FRAME)
    again = t.update(Detections([[10, 10, 40, 40]], [0.7], [0]), [(0, 0, 100, 100)])
    expected = [0.8 * (0.5 ** (n / half_life) if half_life else 1.0) for n in range(31)]
    np.testing.assert_allclose(scores, expected, rtol=1e-5)
    assert again.confidence.tolist() == [pytest.approx(0.7)] and t.tracks.confidence.tolist() == [pytest.approx(0.7)]


def test_carried_boxes_that_hold_their_vehicle_report_higher_scores_than_those_that_lost_it(clip):
    # true boxes as detections every 20th frame, all scoring 1: between them boxes drift off
    # their vehicles the longer they are carried, and their scores fall with the frames carried
    path, truth = clip
    tracker, held, scores = Tracker(FlowMotion(), score_half_life=20.0), [], []
    for i, image in zip(range(FRAMES), VideoSource(path)):
        tracker.advance(image)
        out = tracker.update(truth_detections(truth[i]) if i % 20 == 0 else None, [(0, 0, 960, 540)] if i % 20 == 0 else [])
        held += (boxes.iou(out.xyxy, truth[i].xyxy).max(1) >= 0.5).tolist()
        scores += out.confidence.tolist()
    held, scores = np.array(held), np.array(scores)
    assert 0 < held.mean() < 1 and scores.max() == pytest.approx(1.0)
    assert scores[held].mean() > scores[~held].mean()


def test_a_detection_overlapping_a_track_by_the_match_threshold_joins_it():
    motion = Scripted()
    t = Tracker(motion, match_iou=0.5)
    t.advance(FRAME)
    t.update(Detections([[0, 0, 30, 10]], [0.9], [0]), [])
    t.advance(FRAME)
    out = t.update(Detections([[10, 0, 40, 10]], [0.9], [0]), [])  # IoU 20/40 = 0.5 exactly
    assert out.tracker_id.tolist() == [1]


def test_a_detection_restarts_the_lost_count_of_the_track_it_matches():
    motion = Scripted()
    t = Tracker(motion, max_lost=2)
    t.advance(FRAME)
    t.update(Detections([[50, 50, 80, 80]], [0.9], [0]), [])
    motion.seen = False  # the motion model never sees it again: only detections keep it
    alive = []
    for k in range(5):
        t.advance(FRAME)
        alive.append(len(t.update(Detections([[50, 50, 80, 80]], [0.9], [0]) if k == 1 else None)))
    assert alive == [1, 1, 1, 1, 0]

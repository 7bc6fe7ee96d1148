"""The ideal world's rules (`scopecli.ideal`), and that training and evaluation follow them."""

import numpy as np
import pytest

from scopecli.core.grid import FULL_FRAME, TileGrid
from scopecli.core.truth import FrameTruth
from scopecli.data.ideal import IdealTracker
from scopecli.detectors.ideal import IdealDetector
from scopecli.evaluate.runs import ideal_recall
from scopecli.policies.base import Recording
from scopecli.policies.baselines import OraclePolicy
from scopecli.policies.schedules import RoundRobin

# a 300x100 frame cut into three 100x100 tiles
TILES = TileGrid(300, 100, 1, 3)
CAR = [10, 10, 30, 30]  # tile 0
HALF = [180, 10, 220, 30]  # half in tile 1, half in tile 2
PARKING = [205, 40, 290, 95]  # an ignore region in tile 2


def truth(boxes, ids, ignore=()):
    return FrameTruth(np.array(boxes, np.float32).reshape(-1, 4), np.array(ids, np.int64),
                      np.array(["car"] * len(ids), dtype=object), np.array(ignore, np.float32).reshape(-1, 4))


def test_a_zoom_catches_by_containment_and_tracking_ends_when_the_object_leaves():
    strict, loose = IdealTracker(containment=1.0), IdealTracker(containment=0.5)
    frame = truth([CAR, HALF], [1, 2])
    for w in (strict, loose):
        w.see(frame)
    assert strict.zoom(TILES.tiles[1]).new == 0 and loose.zoom(TILES.tiles[1]).new == 1
    assert loose.zoom(TILES.tiles[0]).new == 1 and loose.all_tracked
    loose.see(truth([CAR], [1]))  # object 2 left the view
    loose.see(frame)  # and came back: untracked again
    assert loose.held.tolist() == [True, False]
    assert loose.counts(TILES.tiles).tolist() == [0, 1, 1]


def test_a_zoom_onto_an_ignore_region_is_neither_a_catch_nor_a_miss_and_stays_marked():
    w = IdealTracker()
    w.see(truth([CAR], [1], [PARKING]))
    assert w.zoom(TILES.tiles[1]).missed  # nothing there
    zoom = w.zoom(TILES.tiles[2])
    assert (zoom.new, zoom.regions, zoom.missed) == (0, 1, False)
    assert w.marks.tolist() == [PARKING]
    assert w.zoom(TILES.tiles[2]).missed  # covered already: looking again is a miss
    moved = [PARKING[0] + 3, PARKING[1], PARKING[2] + 3, PARKING[3]]
    w.see(truth([CAR], [1], [moved]))  # the camera drifts: the region is carried
    assert w.marks.tolist() == [moved]
    w.see(truth([CAR], [1]))  # out of view: gone
    assert len(w.marks) == 0


def test_the_environment_charges_no_zoom_cost_for_an_ignore_region():
    pytest.importorskip("gymnasium")
    from scopecli.policies import observation
    from scopecli.training.env import ScopeEnv, Stage

    frames = [truth([CAR], [1], [PARKING])] * 3
    stage = Stage("s", np.full((3, 36, 108, 3), 90, np.uint8), frames, TILES, observation.Letterbox.fit(300, 100, (108, 36)))
    for reward, cost in (("model-c", 2.0), ("thesis-1", 1.0)):
        env = ScopeEnv([stage], reward=reward)
        env.reset(seed=0)
        assert env.step(2)[1] == -cost  # empty tile
        assert env.step(3)[1] == 0.0  # the ignore region: answered, not scored
        assert env.step(3)[1] == -cost  # again: nothing new


def test_the_oracle_and_ideal_recall_use_the_world_containment():
    # object 2 is only half inside any tile: caught at 0.5, never at 1.0, so a perfect
    # oracle reaches recall 1 at 0.5 and 1/2 at 1.0, never zooming for what it cannot catch
    seq_truth = [truth([CAR, HALF], [1, 2])] * 4

    class Seq:
        name, truth = "s", seq_truth
        frames = None

    result = ideal_recall(Seq, lambda world: OraclePolicy(world), TILES, thresholds=(0.5, 1.0))
    assert result.recall[0.5] == pytest.approx(7 / 8)  # object 2 caught on frame 2 (one zoom per frame)
    assert result.recall[1.0] == pytest.approx(4 / 8)
    assert result.keyframe_ratio == pytest.approx(1 / 4)  # at 1.0: one zoom, then nothing left to catch


def test_the_ideal_detector_answers_ignore_regions_and_crops_keep_them():
    frame = truth([CAR], [1], [PARKING])
    crop = frame.crop(TILES.tiles[2])
    assert crop.ignore.tolist() == [[5, 40, 90, 95]] and len(crop.xyxy) == 0
    policy = Recording(RoundRobin())
    policy.reset(TILES)
    for i in range(3):
        policy(i, None)
    found = IdealDetector([frame] * 3, policy)([np.zeros((100, 100, 3), np.uint8)])
    assert found[0].xyxy.tolist() == [[5, 40, 90, 95]]  # round-robin's third zoom: tile 2


def test_the_ideal_detector_of_a_budget_comparison_finds_nothing_in_a_whole_frame_look():
    """A budget's first frame: the whole frame and a tile. Where whole looks are left out, only
    the tile's look finds the car."""
    from scopecli.policies.floor import Floor

    frame = truth([CAR], [1])
    policy = Recording(Floor(RoundRobin(), None, budget=0.25))
    policy.reset(TILES)
    plan = policy(0, None)
    assert plan == (FULL_FRAME, 0)
    crops = [np.zeros((100, 300, 3), np.uint8), np.zeros((100, 100, 3), np.uint8)]
    whole, tile = IdealDetector([frame], policy, whole_frame=False)(crops)
    assert len(whole) == 0 and tile.xyxy.tolist() == [CAR]
    whole, tile = IdealDetector([frame], policy)(crops)  # as full-frame's looks are answered
    assert whole.xyxy.tolist() == [CAR] and tile.xyxy.tolist() == [CAR]


def test_size_recall_reads_a_measured_table_and_scales_boxes_to_the_detector_input():
    from scopecli.data.ideal import SizeRecall

    recall = SizeRecall([0, 8, 16, 32, 64], [None, 0.0, 0.5, 1.0, 0.0], input_px=640, boxes=[0, 30, 30, 30, 3])
    assert recall(np.array([4, 10, 20, 500])).tolist() == [0.0, 0.0, 0.5, 1.0]  # unmeasured or 3 boxes: the nearest bin
    rng = np.random.default_rng(0)
    box = np.array([[0, 0, 12, 12]], np.float32)  # 12 px in the frame
    native = recall.finds((0, 0, 640, 640), rng)  # 12 px at the input: never found
    zoomed = recall.finds((0, 0, 160, 160), rng)  # upscaled 4x: 48 px, always found
    assert not any(native(box)[0] for _ in range(20)) and all(zoomed(box)[0] for _ in range(20))


def test_in_training_a_zoom_can_miss_and_the_oracle_then_looks_again():
    pytest.importorskip("gymnasium")
    from scopecli.data.ideal import SizeRecall
    from scopecli.policies import observation
    from scopecli.training.env import ScopeEnv, Stage

    frames = [truth([CAR], [1])] * 6
    stage = Stage("s", np.full((6, 36, 108, 3), 90, np.uint8), frames, TILES, observation.Letterbox.fit(300, 100, (108, 36)))
    blind = SizeRecall([0], [0.0])  # a detector that never finds anything
    env = ScopeEnv([stage], recall=blind)
    _, info = env.reset(seed=0)
    assert info["oracle"] == 1
    _, reward, _, _, info = env.step(1)
    assert reward == -2.0 and info["tracked"] == 0 and info["oracle"] == 1  # missed: still untracked, look again
    half = ScopeEnv([stage], recall=SizeRecall([0], [0.5]))
    half.reset(seed=0)
    outcomes = [half.step(1)[1] for _ in range(5)]  # misses until found once; then the tile holds nothing new
    assert outcomes.count(1.0) == 1 and set(outcomes) == {1.0, -2.0}

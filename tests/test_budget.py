"""The budget (detector calls a frame) that the floor holds a policy to, and the scout policy."""

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import KIT_MOS, SHARED, need

from scopecli.core.detections import Detections
from scopecli.core.errors import ScopeError
from scopecli.core.grid import FULL_FRAME, TileGrid
from scopecli.core.truth import FrameTruth
from scopecli.evaluate.metrics import discovery
from scopecli.policies.base import SKIP, Policy
from scopecli.policies.floor import BUDGET_SLACK, Floor
from scopecli.policies.observation import Glance, grey
from scopecli.policies.registry import make_policy
from scopecli.policies.scout import FEATURES, ScoutModel, ScoutPolicy, TileFeatures
from scopecli.tracking.motion import FlowMotion
from scopecli.tracking.tracker import Tracker


class _Wants(Policy):
    """Asks for a look at `tile` on frames where `when(i)` (a greedy, fixated or silent policy)."""

    name = "wants"

    def __init__(self, tile=0, when=lambda i: True):
        self.tile, self.when = tile, when

    def plan(self, frame_index, observation):
        return (self.tile if not callable(self.tile) else self.tile(frame_index),) if self.when(frame_index) else SKIP


def _run(policy, grid, frames, cut_at=()):
    policy.reset(grid)
    plans = []
    for i in range(frames):
        if i in cut_at:
            policy.new_scene()
        plans.append(policy(i, None))
    return plans


def _tiles(plan):
    """A plan's tile looks, without the whole-frame look."""
    return [k for k in plan if k != FULL_FRAME]


def _gaps(plans, tiles):
    """Per tile, the longest run of frames between its looks (from the start, to the end)."""
    last, worst = [-1] * tiles, [0] * tiles
    for i, p in enumerate(plans):
        for k in _tiles(p):
            worst[k], last[k] = max(worst[k], i - last[k]), i
    return [max(w, len(plans) - at) for w, at in zip(worst, last)]


@pytest.mark.parametrize("grid", [TileGrid(1920, 1080, 2, 3), TileGrid(3840, 2160, 4, 6), TileGrid(1024, 540, 1, 2)])
@pytest.mark.parametrize("budget", [0.05, 0.1, 0.25, 0.6])
@pytest.mark.parametrize("kind", ["greedy", "silent", "random"])
def test_a_budget_holds_any_policy_to_its_calls_a_frame_and_no_tile_waits_past_the_floor(grid, budget, kind):
    rng = np.random.default_rng(0)
    n = len(grid)
    inner = {"greedy": _Wants(0), "silent": _Wants(0, lambda i: False),
             "random": _Wants(lambda i: int(rng.integers(n)), lambda i: rng.random() < 0.5)}[kind]
    frames = 2000
    plans = _run(Floor(inner, None, budget=budget), grid, frames)
    calls = sum(len(p) for p in plans) / frames
    assert abs(calls - budget) <= 0.1 * budget
    head = plans[0]  # the first frame: its look and an extra call, the whole frame or, on two tiles, the other
    assert sorted(head) == [0, 1] if n == 2 and _tiles(head) else FULL_FRAME in head and len(_tiles(head)) <= 1
    assert all(len(_tiles(p)) <= 1 and FULL_FRAME not in p for p in plans[1:])
    gap = BUDGET_SLACK * n / budget
    assert max(_gaps(plans, n)) <= gap + n / budget + 1  # overdue tiles take the next paid looks, in turn


def test_round_robin_at_a_budget_spends_it_in_turn_and_a_silent_policy_keeps_a_call_saved():
    grid = TileGrid(1920, 1080, 2, 3)
    rr = _run(make_policy("round-robin", budget=0.1), grid, 120)
    # the first frame: a tile and the whole frame, the whole look owed; then the next tile in
    # turn each time the account holds a call, every 10 frames: 12 calls in 120 frames
    assert rr[0] == (FULL_FRAME, 0)
    assert [(i, _tiles(p)) for i, p in enumerate(rr) if p][1:] == [(10 * k, [(k - 1) % 6]) for k in range(2, 12)]
    silent = _run(Floor(_Wants(0, lambda i: False), None, budget=0.1), grid, 120)
    # asked for nothing, the floor waits for two calls: the same turn, a call behind, 11 calls
    assert silent[0] == (FULL_FRAME,)
    assert [(i, _tiles(p)) for i, p in enumerate(silent) if p][1:] == [(10 * k, [(k - 2) % 6]) for k in range(2, 12)]


@pytest.mark.parametrize("frames,budget", [(20, 0.05), (20, 0.25), (7, 0.1), (200, 0.05), (300, 0.05), (301, 0.1)])
def test_a_run_makes_no_more_calls_than_the_budget_past_the_first_frames_two(frames, budget):
    greedy = _run(Floor(_Wants(0), None, budget=budget), TileGrid(1920, 1080, 2, 3), frames)
    assert greedy[0] == (FULL_FRAME, 0)  # the first frame: a tile and the whole frame, the whole look owed
    # at most max(2, 1 + budget x (frames - 1)): never over round-robin's ceil(budget x frames) but for those two
    assert sum(map(len, greedy)) <= max(2, math.ceil(budget * frames - 1e-9))


def test_a_policy_spends_its_budget_where_it_asks_and_when():
    grid = TileGrid(1920, 1080, 2, 3)
    # it asks for tile 4 from frame 35 on: the look comes at once (a saved call), not on the schedule
    plans = _run(Floor(_Wants(4, lambda i: i >= 35), None, budget=0.1), grid, 200)
    assert plans[35] == (4,)
    looks = [_tiles(p)[0] for p in plans if _tiles(p)]
    assert looks.count(4) > len(looks) / 2  # most of its calls where it asks ...
    assert set(looks) == set(range(6))  # ... and the floor still visits every tile


def test_at_a_cut_the_frame_is_seen_whole_and_every_tile_in_turn_within_the_budget():
    grid = TileGrid(1920, 1080, 2, 3)
    plans = _run(Floor(_Wants(0), None, budget=0.25), grid, 400, cut_at={100})
    assert [i for i, p in enumerate(plans) if FULL_FRAME in p] == [0, 100]  # the cut's outside the budget
    tiles = [_tiles(p) for p in plans]
    after = [p[0] for p in tiles[100:] if p][:6]
    assert sorted(after) == list(range(6))  # every tile first, the policy's wish after
    assert abs(sum(len(p) for p in tiles) / 400 - 0.25) <= 0.025


def test_on_two_tiles_the_extra_call_of_the_first_frame_and_a_cut_is_the_other_tile_at_full_resolution():
    grid = TileGrid(1280, 720, 1, 2)
    plans = _run(Floor(_Wants(0), None, budget=0.25), grid, 200, cut_at={100})
    assert sorted(plans[0]) == [0, 1] and sorted(plans[100]) == [0, 1]  # all of the frame, as tile looks see it
    assert all(FULL_FRAME not in p for p in plans)
    assert sum(map(len, plans)) <= max(2, math.ceil(0.25 * 200)) + 1  # the cut's call outside the budget
    silent = _run(Floor(_Wants(0, lambda i: False), None, budget=0.25), grid, 20)
    assert silent[0] == (FULL_FRAME,)  # no tile look of its own: one call sees both tiles, downsampled


@pytest.mark.parametrize("budget", [0.05, 0.25])
def test_a_folder_of_unrelated_stills_sees_every_image_whole(budget):
    grid = TileGrid(3840, 2160, 4, 6)
    stills = 40
    plans = _run(Floor(_Wants(3), None, budget=budget), grid, stills, cut_at=set(range(1, stills)))
    assert all(FULL_FRAME in p for p in plans[1:])  # each still seen at least as full-frame sees it
    assert sum(len(p) - 1 for p in plans[1:]) <= 1 + budget * (stills - 1)  # the tiles still on the budget
    one = _run(Floor(_Wants(0, lambda i: False), None, budget=budget), TileGrid(640, 512, 1, 1), stills,
               cut_at=set(range(1, stills)))
    assert one[1:] == [(0,)] * (stills - 1)  # one tile: it is the whole frame, looked at once


def test_the_default_on_a_real_time_lapse_scores_level_with_full_frame(tmp_path):
    """DJI_0005: 26 frames of a hovering drone, seconds apart, the ground following from one
    to the next. Looks that find its tracks' boxes empty make every frame a cut, seen whole
    (`Tracker.stale`): left to the budget's turns, the cars arriving between frames waited
    for their tile, and the default scored AP@0.5 0.12 against full-frame's 0.86."""
    from click.testing import CliRunner

    from scopecli.cli import main

    data = need(SHARED / "data" / "aerial-cars" / "dji" / "DJI_0005")
    out = tmp_path / "eval"
    result = CliRunner().invoke(main, ["eval", "--data", str(data), "--policy", "scout", "--policy", "full-frame",
                                       "--no-ideal-recall", "-q", "-o", str(out)])
    assert result.exit_code == 0, result.output
    rows = {r["policy"]: r for r in json.loads((out / "eval.json").read_text())["pipeline"]}
    assert rows["scout"]["AP50"] >= rows["full-frame"]["AP50"] - 0.02 and rows["full-frame"]["AP50"] > 0.8, rows
    assert rows["scout"]["detector_calls_per_frame"] < 1.5  # the whole look and a tile a frame at most
    assert rows["scout"]["cuts"] >= 20  # of 26: the first two frames follow, and the third is a cut of its own


def test_the_default_on_real_fast_traffic_scores_within_0_015_of_full_frame(tmp_path):
    """KIT MOS: one car in six moves 8 px a frame or more, many about their length. New tracks
    the flow loses are looked for by their image (`FlowMotion._search`), so the default's four
    frames between looks keep them: with 16 guesses for LK in its place the default scored
    AP@0.5 0.909 against full-frame's 0.975, a quarter of the calls."""
    from click.testing import CliRunner

    from scopecli.cli import main

    out = tmp_path / "eval"
    result = CliRunner().invoke(main, ["eval", "--data", str(need(KIT_MOS)), "--policy", "scout",
                                       "--policy", "full-frame", "--no-ideal-recall", "-q", "-o", str(out)])
    assert result.exit_code == 0, result.output
    rows = {r["policy"]: r for r in json.loads((out / "eval.json").read_text())["pipeline"]}
    assert rows["scout"]["AP50"] >= rows["full-frame"]["AP50"] - 0.015 and rows["full-frame"]["AP50"] > 0.95, rows
    assert rows["scout"]["detector_calls_per_frame"] <= 0.26


@pytest.mark.parametrize("spec", ["tiles", "full-frame", "round-robin:4", "interval:5"])
def test_a_fixed_schedule_refuses_a_budget(spec):
    with pytest.raises(ScopeError, match="fixed cost"):
        make_policy(spec, budget=0.1)


@pytest.mark.parametrize("budget", [0.0, 1.5, -1.0])
def test_a_budget_outside_0_to_1_is_refused(budget):
    with pytest.raises(ScopeError, match="--budget"):
        make_policy("round-robin", budget=budget)


def _tracker_on(frames):
    tracker = Tracker(FlowMotion())
    for f in frames:
        tracker.advance(f)
    return tracker


def _texture(h, w, seed=0):
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.integers(0, 255, (h, w, 3), np.uint8), (0, 0), 2)


def test_scout_sees_new_ground_where_the_camera_moves_and_forgets_it_where_it_looks():
    world = _texture(1080, 2400)
    grid = TileGrid(1920, 1080, 2, 3)
    features, tracker = TileFeatures(), Tracker(FlowMotion())
    features.reset(grid)
    never = FEATURES.index("never")
    x = None
    for step in range(12):  # the camera pans right: new ground enters at the right edge
        frame = np.ascontiguousarray(world[:, 20 * step: 20 * step + 1920])
        tracker.advance(frame)
        x = features(Glance(tracker, grey(frame)))
        if step == 0:
            features.looked(tuple(range(6)))  # everything seen once
    right, left = x[[2, 5], never], x[[0, 3], never]
    assert (right > 0.05).all() and (left == 0).all()
    age = FEATURES.index("age")
    assert (x[[0, 3], age] > 0).all()
    features.looked((2,))
    x = features(Glance(tracker, grey(frame)))
    assert x[2, never] == 0 and x[2, age] < x[5, age]


def test_scout_values_ground_no_look_has_seen_at_the_density_of_the_ground_seen():
    grid = TileGrid(1920, 1080, 2, 3)
    frame = _texture(1080, 1920)
    features, tracker = TileFeatures(), Tracker(FlowMotion())
    features.reset(grid)
    unseen = FEATURES.index("unseen")
    tracker.advance(frame)
    assert (features(Glance(tracker, grey(frame)))[:, unseen] == 0).all()  # nothing seen: no density yet
    features.looked((0,))
    boxes = np.array([[40 + 120 * k, 100, 90 + 120 * k, 130] for k in range(4)], np.float32)
    tracker.update(Detections(boxes, np.ones(4), np.zeros(4)), [grid.tiles[0]])
    tracker.advance(frame)
    x = features(Glance(tracker, grey(frame)))
    seen = features.membership[0] > 0
    density = 4 / seen.sum()
    for k in (2, 5):  # never looked at, nothing of them seen through another tile
        assert x[k, unseen] == pytest.approx(np.log1p(features.membership[k].sum() * density), rel=1e-5)
    assert x[0, unseen] == 0 and x[1, unseen] == pytest.approx(np.log1p(features.membership[1].sum() * density), rel=1e-5)


def test_a_scout_model_reads_the_features_it_names_and_refuses_unknown_ones(tmp_path):
    rng = np.random.default_rng(4)
    names = ("births", "age")  # a model of other features, in another order
    w = rng.normal(size=(2, 1)).astype(np.float32)
    model = ScoutModel(np.zeros(2, np.float32), np.ones(2, np.float32), [(w, np.ones(1, np.float32))], 1.0,
                       features=names)
    path = tmp_path / "scout.json"
    path.write_text(model.to_json())
    x = rng.normal(size=(6, len(FEATURES))).astype(np.float32)
    cols = [FEATURES.index(n) for n in names]
    want = np.expm1(np.maximum(x[:, cols] @ w[:, 0] + 1, 0))
    assert ScoutModel.load(path).features == names
    np.testing.assert_allclose(ScoutModel.load(path).predict(x), want, rtol=1e-5)
    d = json.loads(path.read_text())
    path.write_text(json.dumps({**d, "features": ["births", "speed"]}))
    with pytest.raises(ScopeError, match="scout.json: not a scout model .*features among age, never"):
        ScoutModel.load(path)


def test_scout_feels_change_where_nothing_is_tracked_and_counts_births_and_tracks():
    grid = TileGrid(1920, 1080, 2, 3)
    base = _texture(1080, 1920)
    features, tracker = TileFeatures(), Tracker(FlowMotion())
    features.reset(grid)
    x = None
    for step in range(6):  # a dark car drives through tile 4 (bottom middle); nothing tracks it
        frame = base.copy()
        cv2.rectangle(frame, (700 + 15 * step, 800), (760 + 15 * step, 830), (20, 20, 20), -1)
        tracker.advance(frame)
        if step == 3:  # a track is born in tile 0
            tracker.update(Detections(np.array([[100, 100, 150, 130]], np.float32), np.ones(1), np.zeros(1)),
                           [(0, 0, 640, 540)])
        x = features(Glance(tracker, grey(frame)))
    change, births, tracks = (FEATURES.index(k) for k in ("change", "births", "tracks"))
    assert x[4, change] > 0.5 and np.delete(x[:, change], 4).max() < 0.01 * x[4, change]
    assert x[0, births] > 0 and np.delete(x[:, births], 0).max() == 0
    assert x[0, tracks] == pytest.approx(np.log1p(1)) and np.delete(x[:, tracks], 0).max() == 0


def test_scout_feels_a_small_car_move_on_a_4k_frame_and_not_a_tracked_one():
    """A 24x12 px car on a 3840x2160 frame: a hundredth of a 1/32-wide cell, felt at the grey's
    points. A car as small that a track follows is not felt."""
    grid = TileGrid(3840, 2160, 4, 6)
    base = _texture(2160, 3840)
    features, tracker = TileFeatures(), Tracker(FlowMotion())
    features.reset(grid)
    change = FEATURES.index("change")
    tracked = np.array([[2000, 1200, 2024, 1212]], np.float32)
    x = None
    for step in range(6):  # one car in tile 7 (row 1, column 1), one tracked in tile 15 (row 2, column 3)
        frame = base.copy()
        cv2.rectangle(frame, (800 + 6 * step, 700), (824 + 6 * step, 712), (20, 20, 20), -1)
        cv2.rectangle(frame, (2000 + 6 * step, 1200), (2024 + 6 * step, 1212), (20, 20, 20), -1)
        tracker.advance(frame)
        tracker.update(Detections(tracked + [6 * step, 0, 6 * step, 0], np.ones(1), np.zeros(1)), [grid.tiles[15]])
        x = features(Glance(tracker, grey(frame)))
    assert x[7, change] > 0.05 and np.delete(x[:, change], 7).max() < 0.05 * x[7, change]


def test_a_scout_model_survives_its_file_and_a_bad_file_is_one_line(tmp_path):
    rng = np.random.default_rng(1)
    n = len(FEATURES)
    model = ScoutModel(rng.normal(size=n).astype(np.float32), np.ones(n, np.float32),
                       [(rng.normal(size=(n, 4)).astype(np.float32), rng.normal(size=4).astype(np.float32)),
                        (rng.normal(size=(4, 1)).astype(np.float32), np.zeros(1, np.float32))], 1.5)
    path = tmp_path / "scout.json"
    path.write_text(model.to_json())
    x = rng.normal(size=(6, n)).astype(np.float32)
    assert np.allclose(ScoutPolicy(path).model.predict(x), model.predict(x))
    assert ScoutPolicy(path).threshold == 1.5 and ScoutPolicy(path, 3.0).name == "scout:3"
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"interface": "scout/2", "features": ["age"]}))
    with pytest.raises(ScopeError, match="bad.json: not a scout model"):
        ScoutPolicy(bad)
    old = json.loads(model.to_json())
    bad.write_text(json.dumps({**old, "interface": "scout/1"}))
    with pytest.raises(ScopeError, match=r"bad.json: not a scout model \(made for interface scout/1.*retrain it"):
        ScoutPolicy(bad)


@pytest.mark.parametrize("hidden", [(), (5,), (5, 3)])
def test_averaged_scout_members_are_one_network_giving_the_mean_of_their_outputs(hidden):
    pytest.importorskip("torch")
    from scopecli.training.train_scout import average

    rng = np.random.default_rng(2)
    n = len(FEATURES)
    sizes = [n, *hidden, 1]

    def member():
        return [(rng.normal(scale=0.3, size=(a, b)).astype(np.float32), rng.normal(scale=0.3, size=b).astype(np.float32)
                 + (2.0 if b == 1 else 0.0)) for a, b in zip(sizes[:-1], sizes[1:])]

    members = [member() for _ in range(3)]
    mean, std = rng.normal(size=n).astype(np.float32), np.full(n, 2.0, np.float32)
    x = rng.normal(size=(50, n)).astype(np.float32)
    logs = [np.log1p(ScoutModel(mean, std, m, 1.0).predict(x)) for m in members]
    assert min(v.min() for v in logs) > 0  # no member's output clipped: the mean is of what they give
    together = ScoutModel(mean, std, average(members), 1.0)
    assert [w.shape for w, _ in together.layers] == [(a * (3 if i else 1), b * (3 if i < len(hidden) else 1))
                                                     for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:]))]
    assert np.allclose(np.log1p(together.predict(x)), np.mean(logs, 0), atol=1e-5)
    assert not np.allclose(np.log1p(together.predict(x)), logs[0], atol=1e-3)


def test_discovery_latency_counts_frames_from_first_label_to_first_tracked():
    box = np.array([[10, 10, 50, 50]], np.float32)
    truth = [FrameTruth(box, np.array([7]), np.array(["car"], dtype=object)) for _ in range(10)]
    miss, hit = Detections.empty(), Detections(box.copy(), np.ones(1), np.zeros(1), np.array([1]))
    tracks = [miss] * 4 + [hit] * 6
    out = discovery([truth], [tracks])
    assert out["tracked"] == pytest.approx(0.6) and out["latency_median"] == 4
    never = discovery([truth], [[miss] * 10])
    assert never["tracked"] == 0 and never["latency_median"] == 10  # never found: its whole life, and one more


def _synth_720p(root, seed: int, frames: int, objects: int = 30, video: bool = False):
    """A labelled synthetic 1280x720 scene (a 1x2 auto grid) written into `root`."""
    from click.testing import CliRunner

    from scopecli.cli import main

    result = CliRunner().invoke(main, ["synth", str(root), "--seed", str(seed), "--frames", str(frames), "--size",
                                       "1280x720", "--objects", str(objects), "--video" if video else "--no-video"])
    assert result.exit_code == 0, result.output
    return root


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    """A labelled synthetic sequence, 60 frames of 1280x720 (a 1x2 auto grid)."""
    return _synth_720p(tmp_path_factory.mktemp("clip"), 3, 60, video=True)


def _random_scout(path):
    rng = np.random.default_rng(2)
    n = len(FEATURES)
    model = ScoutModel(np.zeros(n, np.float32), np.ones(n, np.float32),
                       [(rng.normal(size=(n, 8)).astype(np.float32), np.zeros(8, np.float32)),
                        (rng.normal(size=(8, 1)).astype(np.float32), np.zeros(1, np.float32))], 0.5)
    path.write_text(model.to_json())
    return path


@pytest.mark.parametrize("policy", ["scout", "round-robin"])
def test_scope_detect_holds_a_budget(clip, tmp_path, policy):
    from click.testing import CliRunner

    from scopecli.cli import main

    video = clip / "procedural-3.mp4"
    args = ["detect", str(video), "-o", str(tmp_path / "out"), "--policy", policy, "--budget", "0.2", "-q", "--no-video"]
    if policy == "scout":  # a look gap given: scout runs on the clip's 1x2 tiles, short as their turn is
        args += ["--policy-model", str(_random_scout(tmp_path / "s.json")), "--max-look-gap", "20"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "out" / "procedural-3.summary.json").read_text())
    assert summary["settings"]["budget"] == 0.2
    assert abs(summary["detector_calls_per_frame"] - 0.2) <= 0.02
    assert summary["cuts"] == 0  # video: every frame follows the one before, no call outside the budget


def test_the_summary_records_the_budget_the_default_ran_at(clip, tmp_path):
    from click.testing import CliRunner

    from scopecli.cli import main

    result = CliRunner().invoke(main, ["detect", str(clip / "procedural-3.mp4"), "-o", str(tmp_path), "-q", "--no-video"])
    assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "procedural-3.summary.json").read_text())
    assert summary["policy"] == "scout" and summary["settings"]["budget"] == 0.25


def test_scope_detect_refuses_a_budget_for_a_fixed_schedule_before_writing(clip, tmp_path):
    from click.testing import CliRunner

    from scopecli.cli import main

    result = CliRunner().invoke(main, ["detect", str(clip / "procedural-3.mp4"), "-o", str(tmp_path / "out"),
                                       "--policy", "tiles", "--budget", "0.2"])
    assert result.exit_code == 2 and "fixed cost" in result.output
    assert len(result.output.strip().splitlines()) == 1 and not (tmp_path / "out").exists()


def test_scope_eval_budgets_compares_a_policy_with_round_robin_at_each_budget(clip, tmp_path):
    from click.testing import CliRunner

    from scopecli.cli import main

    out = tmp_path / "eval"
    result = CliRunner().invoke(main, ["eval", "--data", str(clip), "--policy", "scout", "--policy-model",
                                       str(_random_scout(tmp_path / "s.json")), "--budgets", "0.1,0.25", "-q",
                                       "--max-look-gap", "20", "-o", str(out)])
    assert result.exit_code == 0, result.output
    rows = json.loads((out / "eval.json").read_text())["budgets"]
    assert [(r["budget"], r["policy"]) for r in rows] == [(0.1, "round-robin"), (0.1, "scout"),
                                                          (0.25, "round-robin"), (0.25, "scout")]
    for r in rows:
        assert abs(r["detector_calls_per_frame"] - r["budget"]) <= 0.1 * r["budget"] + 1 / 60
        assert 0 <= r["ideal_tracked"] <= r["oracle_tracked"] + 0.05 and r["latency_p90"] >= r["latency_median"]
    assert rows[0]["gap_closed"] == 0  # round-robin is where the gap is measured from
    # a higher budget tracks more of the vehicles, sooner
    assert rows[2]["ideal_tracked"] > rows[0]["ideal_tracked"] and rows[2]["latency_p90"] <= rows[0]["latency_p90"]
    assert "| procedural-3 | 0.1 | scout |" in result.output


def test_scope_eval_budgets_gives_each_rows_lead_over_round_robin_and_the_policys_weakest_sequence(clip, tmp_path):
    from click.testing import CliRunner

    from scopecli.cli import main

    other = _synth_720p(tmp_path / "other", 4, 60)
    out = tmp_path / "eval"
    result = CliRunner().invoke(main, ["eval", "--data", str(clip), "--data", str(other), "--policy", "scout",
                                       "--policy-model", str(_random_scout(tmp_path / "s.json")), "--budgets", "0.1",
                                       "--max-look-gap", "20", "-q", "-o", str(out)])
    assert result.exit_code == 0, result.output
    rows = json.loads((out / "eval.json").read_text())["budgets"]
    assert [(r["sequence"], r["policy"]) for r in rows] == [
        ("procedural-3", "round-robin"), ("procedural-3", "scout"), ("procedural-4", "round-robin"),
        ("procedural-4", "scout"), ("all", "round-robin"), ("all", "scout"), (rows[-1]["sequence"], "scout")]
    for rr, policy in zip(rows[:-1:2], rows[1:-1:2]):
        assert rr["AP50_lead"] == 0 and policy["AP50_lead"] == pytest.approx(policy["AP50"] - rr["AP50"])
    worst = min(rows[1:4:2], key=lambda r: r["AP50_lead"])
    assert rows[-1] == {**worst, "sequence": f"weakest ({worst['sequence']})"}
    assert f"| weakest ({worst['sequence']}) | 0.1 | scout |" in result.output


@pytest.mark.slow
def test_scope_train_scout_runs_its_rounds_and_writes_a_model_scope_detect_runs(clip, tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("gymnasium")
    from click.testing import CliRunner

    from scopecli.cli import main

    val = _synth_720p(tmp_path / "val", 4, 40)
    run = tmp_path / "run"
    result = CliRunner().invoke(main, ["train", "--target", "scout", "--data", str(clip), "--val", str(val),
                                       "--output", str(run), "--rounds", "2", "--budgets", "0.1,0.25", "--epochs", "2",
                                       "--zoom-recall", "ideal", "-q"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.output)["checkpoint"] == str(run / "scout.json")
    rounds = (run / "metrics.csv").read_text().splitlines()
    assert rounds[0].startswith("round,samples,gain") and len(rounds) == 3
    model = ScoutModel.load(run / "scout.json")
    assert model.meta["round"] in (0, 1) and model.meta["data"] == ["procedural-3"] and model.meta["val"] == ["procedural-4"]
    # round 0 records 60 frames x 2 tiles per budget; round 1 as many again
    assert model.meta["samples"] == 2 * 2 * 60 * 2
    out = tmp_path / "out"
    detect = CliRunner().invoke(main, ["detect", str(clip / "procedural-3.mp4"), "-o", str(out), "--policy", "scout",
                                       "--policy-model", str(run / "scout.json"), "-q", "--no-video"])
    assert detect.exit_code == 0, detect.output
    assert abs(json.loads((out / "procedural-3.summary.json").read_text())["detector_calls_per_frame"] - 0.25) <= 0.03


@pytest.mark.slow
def test_zooms_a_real_detector_answers_are_computed_once_a_tile_and_count_only_what_it_finds(clip):
    """`--zoom-detector`: the shipped detector answers each tile of each frame once, in the
    pipeline's crop px, and a tile's target is at most the boxes it found there."""
    from types import SimpleNamespace

    pytest.importorskip("torch")
    from scopecli.data.datasets import open_dataset
    from scopecli.training.train_scout import Recorder, real_zooms, run

    seq = open_dataset(clip)[0]
    zooms = real_zooms("shipped", [seq])[seq.frames.path]
    detector, calls = zooms.detector, []
    zooms.detector = lambda crops: calls.append(len(crops)) or detector(crops)
    recorder = Recorder(seq.truth, None, np.random.default_rng(0), 0.0, zooms)
    tracks = run(seq, Floor(recorder, None, budget=0.25), None, 0, zooms)
    grid = recorder.grid
    assert len(grid) == 2 and sum(calls) == 60 * 2 and len(zooms.found) == 60 * 2  # every tile, once
    assert sum(len(t) for t in tracks) > 0
    run(seq, Floor(Recorder(seq.truth, None, np.random.default_rng(1), 0.0, zooms), None, budget=0.1), None, 0, zooms)
    assert sum(calls) == 60 * 2  # a second run is answered from what was kept
    y = np.stack(recorder.y)
    found = np.array([[len(zooms.found[f, k]) for k in range(2)] for f in range(60)])
    assert y.sum() > 0 and (y == y.round()).all() and (y <= found).all()
    x0, y0, x1, y1 = grid.tiles[1]
    frame = cv2.imread(str(seq.frames.files[7]))
    answer = zooms.answering(SimpleNamespace(index=7, last=(1,), grid=grid))([frame[y0:y1, x0:x1]])[0]
    direct = detector([frame[y0:y1, x0:x1]])[0]
    assert len(direct) and np.allclose(answer.xyxy, direct.xyxy, atol=1e-3)


def test_a_zoom_detector_that_is_no_model_is_one_line_and_writes_nothing(clip, tmp_path):
    pytest.importorskip("torch")
    from click.testing import CliRunner

    from scopecli.cli import main

    run = tmp_path / "run"
    result = CliRunner().invoke(main, ["train", "--target", "scout", "--data", str(clip), "--val", str(clip),
                                       "--output", str(run), "--zoom-detector", str(tmp_path / "none.onnx")])
    assert result.exit_code != 0 and not run.exists()
    assert result.output.strip().splitlines() == [f"scope: --zoom-detector {tmp_path / 'none.onnx'}: no such detector "
                                                  "model (or 'shipped')"]


def test_the_python_api_takes_a_budget(clip):
    import scopecli

    results = list(scopecli.track(clip / "procedural-3.mp4", policy="round-robin", budget=0.2))
    looks = [len(r.regions) for r in results]
    # the first frame: a tile and its extra call (owed), on 1x2 the other tile, so both at full
    # resolution; then a tile every 5 frames from frame 10
    assert sorted(results[0].regions) == [(0, 0, 720, 720), (560, 0, 1280, 720)]  # square tiles, overlapping
    assert len(looks) == 60 and sum(looks) == 12 and looks[10::5] == [1] * 10


@pytest.mark.parametrize("grid", [TileGrid(1920, 1080, 2, 3), TileGrid(3840, 2160, 4, 6), TileGrid(1024, 540, 1, 2)])
@pytest.mark.parametrize("budget", [0.05, 0.1, 0.25])
def test_round_robin_at_a_budget_makes_the_calls_of_its_budget_in_turn(grid, budget):
    """Each tile in turn, every 1 / budget frames: its calls, the first frame's whole look
    among them, are exactly the budget's."""
    frames = 1000
    plans = _run(make_policy("round-robin", budget=budget), grid, frames)
    assert sum(map(len, plans)) == round(budget * frames)
    looks = [k for p in plans for k in _tiles(p)]
    assert looks == [k % len(grid) for k in range(len(looks))]


def test_where_round_robins_turn_is_short_it_stands_in_for_scout_under_the_same_budget(tmp_path):
    """On 1080p's 2x3 at 0.25 round-robin sees each tile every 24 frames (at most
    `SHORT_TURN`): the default scout then plans exactly as round-robin at the budget, cuts
    included, and reads nothing; at 0.1 (60 frames) or with a look gap given, scout runs."""
    from scopecli.policies.floor import SHORT_TURN

    grid, model = TileGrid(1920, 1080, 2, 3), _random_scout(tmp_path / "s.json")
    assert len(grid) / 0.25 <= SHORT_TURN < len(grid) / 0.1
    scout, rr = make_policy("scout", model=model, budget=0.25), make_policy("round-robin", budget=0.25)
    assert scout.fit(grid) is grid and scout.fallback is not None and scout.fallback.name == "round-robin"
    rr.fit(grid)
    assert _run(scout, grid, 300, cut_at={90, 91, 200}) == _run(rr, grid, 300, cut_at={90, 91, 200})
    assert not scout.reads_tracker and not scout.needs_observation
    for runs_scout in (make_policy("scout", model=model, budget=0.1), make_policy("scout", model=model, budget=0.25,
                                                                                  max_look_gap=30)):
        runs_scout.fit(grid)
        runs_scout.reset(grid)
        assert runs_scout.fallback is None and runs_scout.reads_tracker


def test_scope_detect_records_round_robin_standing_in_for_scout(clip, tmp_path):
    from click.testing import CliRunner

    from scopecli.cli import main

    video = clip / "procedural-3.mp4"  # 1280x720: 1x2 tiles, a turn of 8 frames at 0.25
    result = CliRunner().invoke(main, ["detect", str(video), "-o", str(tmp_path), "--no-video"])
    assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "procedural-3.summary.json").read_text())
    assert summary["policy"] == "scout" and summary["fallback"] == "round-robin"
    assert "round-robin in the scout policy's place" in result.output


def test_scope_eval_names_round_robin_where_it_ran_in_scouts_place(clip, tmp_path):
    from click.testing import CliRunner

    from scopecli.cli import main

    out = tmp_path / "eval"  # the clip's 1x2 tiles at 0.25: a turn of 8 frames
    result = CliRunner().invoke(main, ["eval", "--data", str(clip), "--policy", "scout", "--budgets", "0.25", "-q",
                                       "-o", str(out)])
    assert result.exit_code == 0, result.output
    budgets = {r["policy"]: r for r in json.loads((out / "eval.json").read_text())["budgets"]}
    assert budgets["scout"]["fallback"] == "round-robin" and budgets["round-robin"]["fallback"] == ""
    assert budgets["scout"]["AP50"] == budgets["round-robin"]["AP50"]
    assert "| procedural-3 | 0.25 | scout | round-robin |" in result.output


def test_scope_eval_under_a_budget_gives_the_ideal_recall_table_its_fixed_baselines(clip, tmp_path):
    """The ideal-recall table adds round-robin:N and random at a key-frame ratio: fixed costs,
    which the policies' `--budget` is not for (it refused them, and the whole eval)."""
    from click.testing import CliRunner

    from scopecli.cli import main

    out = tmp_path / "eval"
    result = CliRunner().invoke(main, ["eval", "--data", str(clip), "--policy", "round-robin", "--budget", "0.1", "-q",
                                       "-o", str(out)])
    assert result.exit_code == 0, result.output
    recall = {r["policy"]: r for r in json.loads((out / "eval.json").read_text())["ideal_recall"]}
    assert {"round-robin", "round-robin:4", "oracle"} <= set(recall) and any(p.startswith("random") for p in recall)
    assert abs(recall["round-robin"]["keyframe_ratio"] - 0.1) < 0.03


def test_under_a_low_budget_the_auto_grid_keeps_its_tiles_and_a_given_grid_zooms_out(tmp_path):
    """The example fly-over (1080p) at 0.1 calls a frame plans on the auto grid's native 2x3
    (coarser tiles lose on long clips of real ground: README, Budgets); `--grid 1x2` plans on
    its two 1080x1080 tiles; either way the calls are the budget's."""
    from click.testing import CliRunner

    from scopecli.cli import main

    example = Path(__file__).resolve().parents[1] / "examples" / "city-flyover.mp4"
    for grid, expected in (("auto", "2x3"), ("1x2", "1x2")):
        out = tmp_path / grid
        result = CliRunner().invoke(main, ["detect", str(example), "-o", str(out), "--budget", "0.1", "--grid", grid,
                                           "--max-frames", "60", "--no-video"])
        assert result.exit_code == 0, result.output
        summary = json.loads((out / "city-flyover.summary.json").read_text())
        assert summary["grid"] == expected
        assert summary["detector_calls"] <= 1 + 0.1 * 59


def test_where_every_lead_is_level_the_weakest_row_is_the_sequence_scored_least_on(tmp_path):
    """Two 720p scenes at 0.25, where round-robin runs in scout's place: every lead is 0, so
    the `weakest` row names the scene scout scores least on, not the first one."""
    from click.testing import CliRunner

    from scopecli.cli import main

    data = tmp_path / "data"
    for seed, objects in ((3, 10), (4, 60)):
        _synth_720p(data, seed, 40, objects)
    out = tmp_path / "eval"
    result = CliRunner().invoke(main, ["eval", "--data", str(data), "--policy", "scout", "--budgets", "0.25", "-q",
                                       "--no-ideal-recall", "-o", str(out)])
    assert result.exit_code == 0, result.output
    rows = [r for r in json.loads((out / "eval.json").read_text())["budgets"] if r["policy"] == "scout"]
    scenes = {r["sequence"]: r for r in rows if r["sequence"].startswith("procedural")}
    assert len(scenes) == 2 and all(r["AP50_lead"] == 0 for r in scenes.values())
    assert len({r["AP50"] for r in scenes.values()}) == 2
    least = min(scenes, key=lambda name: scenes[name]["AP50"])
    assert [r["sequence"] for r in rows if r["sequence"].startswith("weakest")] == [f"weakest ({least})"]

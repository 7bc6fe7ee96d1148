import os

import numpy as np
import pytest
from conftest import scopenet_model

from scopecli.core.errors import ScopeError
from scopecli.core.grid import FULL_FRAME, TileGrid
from scopecli.policies import observation
from scopecli.policies.base import SKIP, Policy
from scopecli.policies.registry import make_policy
from scopecli.policies.scopenet import ScopeNetPolicy


def test_observation_is_downsampled_with_a_mark_at_each_tracked_centre():
    frame = np.zeros((1080, 1920, 3), np.uint8)
    obs = observation.render(frame, np.array([[940, 520, 980, 560]], np.float32), (640, 360))
    assert obs.shape == (360, 640, 3)
    ys, xs = np.nonzero((obs == observation.MARK_COLOR).all(2))
    assert (ys.min(), ys.max(), xs.min(), xs.max()) == (178, 181, 318, 321)  # 4x4 around (320, 180)


def test_other_aspects_are_letterboxed_and_marks_scale_with_the_observation():
    frame = np.full((480, 640, 3), 200, np.uint8)  # 4:3 into 16:9
    obs = observation.render(frame, np.array([[0, 0, 640, 480]], np.float32), (320, 180))
    assert obs[:, :30].max() == 0 and obs[:, -30:].max() == 0  # pillarbox bars
    assert obs[90, 160].tolist() == list(observation.MARK_COLOR)
    assert ((obs == observation.MARK_COLOR).all(2)).sum() == 4  # 2x2 at 320 wide


def test_fixed_schedules():
    grid = TileGrid(1920, 1080)
    rr = make_policy("round-robin:2")
    rr.reset(grid)
    assert [rr(i, None) for i in range(6)] == [(0,), SKIP, (1,), SKIP, (2,), SKIP]
    assert [rr(i, None) for i in range(0, 24, 2)] == [(k % 6,) for k in range(12)]  # every tile, twice, in turn
    every = make_policy("interval:3")
    every.reset(grid)
    assert [len(every(i, None)) for i in range(4)] == [6, 0, 0, 6]
    both = make_policy("tiles+full")
    both.reset(grid)
    assert both(0, None)[-1] == FULL_FRAME
    assert make_policy("full-frame")(5, None) == (FULL_FRAME,)


@pytest.mark.parametrize("spec", ["full-frame", "tiles", "tiles+full", "interval:5", "round-robin", "round-robin:4"])
def test_a_policy_is_named_as_it_was_asked_for(spec):
    assert make_policy(spec).name == spec  # the name summaries and eval tables show


def test_round_robin_without_an_interval_looks_on_every_frame():
    rr = make_policy("round-robin")
    rr.reset(TileGrid(1920, 1080))
    assert [rr(i, None) for i in range(7)] == [(0,), (1,), (2,), (3,), (4,), (5,), (0,)]


@pytest.mark.parametrize("spec,message", [
    ("tile", "unknown policy 'tile'; choose one of scout[:T], scopenet[:P], full-frame, tiles, tiles+full, interval:N, "
             "round-robin[:N]"),
    ("oracle", "unknown policy 'oracle'"),  # eval-only baselines need the ground truth
    ("interval", "policy 'interval' needs a frame interval, e.g. interval:5"),
    ("interval:0", "policy 'interval:0': the interval must be a positive integer"),
    ("round-robin:x", "policy 'round-robin:x': the interval must be a positive integer"),
    ("scopenet:2", "policy 'scopenet:2': the skip threshold must be a probability between 0 and 1, e.g. scopenet:0.7"),
    ("scopenet:1", "policy 'scopenet:1': the skip threshold must be a probability between 0 and 1"),
    ("tiles:3", "policy 'tiles:3' takes no argument; choose one of scout[:T], scopenet[:P], full-frame, tiles, tiles+full, "
                "interval:N, round-robin[:N]"),
])
def test_bad_policy_specs_say_what_is_wrong(spec, message):
    with pytest.raises(ScopeError) as caught:
        make_policy(spec, model=__file__)
    assert str(caught.value).startswith(message)


@pytest.mark.parametrize("spec", ["tile", "interval", "interval:0", "round-robin:x"])
def test_bad_policy_specs_are_one_line_errors(spec):
    with pytest.raises(ScopeError):
        make_policy(spec)


def test_scopenet_zooms_until_a_mark_appears_and_carries_its_state(tmp_path):
    bias = np.array([0, 0, 0, 3, 0, 0, 0], np.float32)  # tile 2 by default
    gain = np.zeros((7, 3), np.float32)
    gain[0, 0] = 2e5  # blue channel mean: a single magenta mark makes skip win
    policy = ScopeNetPolicy(scopenet_model(tmp_path / "p.onnx", bias, gain))
    policy.reset(TileGrid(1920, 1080))
    frame = np.zeros((1080, 1920, 3), np.uint8)
    empty = observation.render(frame, np.zeros((0, 4), np.float32), policy.obs_size)
    marked = observation.render(frame, np.array([[100, 100, 140, 140]], np.float32), policy.obs_size)
    assert policy(0, empty) == (2,)
    assert policy(1, marked) == SKIP
    assert policy.h[0, 0, 0] == 2.0  # h1 = h0 + 1, fed back twice
    policy.reset(TileGrid(1920, 1080))
    assert policy.h[0, 0, 0] == 0.0


def test_scopenet_refuses_another_grid_and_non_policy_models(tmp_path):
    policy = ScopeNetPolicy(scopenet_model(tmp_path / "p.onnx", np.zeros(7), np.zeros((7, 3))))
    with pytest.raises(ScopeError, match="trained for a 2x3 grid"):
        policy.reset(TileGrid(1920, 1080, 3, 3))
    from conftest import constant_model

    other = constant_model(tmp_path / "d.onnx", {"output": np.zeros((1, 84, 6), np.float32)})
    with pytest.raises(ScopeError, match="not a ScopeNet policy"):
        ScopeNetPolicy(other)


def test_scopenet_decides_skip_or_zoom_first_then_the_tile():
    from scopecli.policies.scopenet import decide

    # skip 0.3 beats every single tile (0.7 spread over six), yet a zoom is what the policy wants
    logits = np.log(np.array([0.3, 0.05, 0.05, 0.4, 0.1, 0.05, 0.05]))
    assert decide(logits) == (2,)
    assert decide(np.log(np.array([0.6, 0.3, 0.02, 0.02, 0.02, 0.02, 0.02]))) == SKIP


class _Scripted(Policy):
    """A stand-in learned policy: plays a fixed list of plans, then skips."""

    name = "scripted"

    def __init__(self, plans):
        self.plans = plans

    def reset(self, grid):
        self.grid = grid

    def __call__(self, frame_index, observation):
        return self.plans[frame_index] if frame_index < len(self.plans) else SKIP


def _looks(policy, frames=240):
    from scopecli.policies.floor import Floor

    floor = Floor(policy, gap=24)
    floor.reset(TileGrid(1920, 1080))
    return [floor(i, None) for i in range(frames)]


def _longest_gap(plans, tiles=6):
    worst = 0
    for k in range(tiles):
        seen = [i for i, p in enumerate(plans) if k in p]
        assert seen, f"tile {k} never visited"
        worst = max(worst, seen[0], *np.diff(seen), len(plans) - 1 - seen[-1])
    return worst


def test_look_floor_turns_a_policy_that_never_zooms_into_round_robin():
    plans = _looks(_Scripted([]))
    assert [p for p in plans[:12]] == [(0,), SKIP, SKIP, SKIP, (1,), SKIP, SKIP, SKIP, (2,), SKIP, SKIP, SKIP]
    assert sum(bool(p) for p in plans) == 240 // 4 and _longest_gap(plans) <= 24


@pytest.mark.parametrize("size,grid", [((1024, 540), (1, 2)), ((1920, 1080), (2, 3)), ((3840, 2160), (4, 6))])
def test_the_default_floor_is_round_robin_4_on_every_grid(size, grid):
    from scopecli.policies.floor import Floor

    floor = Floor(_Scripted([]), gap=None)
    floor.reset(TileGrid(*size, *grid))
    tiles = grid[0] * grid[1]
    plans = [floor(i, None) for i in range(8 * tiles)]
    assert sum(bool(p) for p in plans) == 2 * tiles  # a look every 4th frame, not more on a finer grid
    assert _longest_gap(plans, tiles) <= 4 * tiles


def test_at_a_new_scene_the_floor_looks_at_every_tile_and_starts_the_policy_afresh():
    from scopecli.policies.floor import Floor

    inner, resets = _Scripted([]), []
    inner.reset = resets.append
    floor = Floor(inner, gap=None)
    floor.reset(TileGrid(1920, 1080))
    before = [floor(i, None) for i in range(10)]
    floor.new_scene()
    cut, after = floor(10, None), [floor(i, None) for i in range(11, 40)]
    assert cut == tuple(range(6)) and len(resets) == 2  # every tile; the policy's state reset
    assert [i for i, p in enumerate(before) if p] == [0, 4, 8]
    # then the tiles fall due in turn again, each within the gap of the cut's look
    assert [(i, p) for i, p in enumerate(after, 11) if p][:6] == [(14, (0,)), (18, (1,)), (22, (2,)), (26, (3,)),
                                                                 (30, (4,)), (34, (5,))]


def test_look_floor_breaks_a_fixation_on_one_tile():
    plans = _looks(_Scripted([(0,)] * 240))
    assert _longest_gap(plans) <= 24
    assert all(p[0] == 0 for p in plans)  # every look the policy asked for is kept ...
    assert sum(len(p) == 2 for p in plans) == 5 * (240 // 24)  # ... and one more per other tile per gap


def test_look_floor_never_overrules_a_policy_that_looks_around():
    inner = [((i // 3) % 6,) if i % 3 == 0 else SKIP for i in range(240)]  # every tile every 18 frames
    assert _looks(_Scripted(inner)) == inner


def test_scopenet_stands_on_the_floor_and_gap_0_runs_it_alone(tmp_path):
    from scopecli.policies.floor import LOOK_EVERY, Floor

    path = scopenet_model(tmp_path / "p.onnx", np.array([9, 0, 0, 0, 0, 0, 0], np.float32), np.zeros((7, 3), np.float32))
    floored, bare = make_policy("scopenet", path), make_policy("scopenet", path, max_look_gap=0)
    assert isinstance(floored, Floor) and isinstance(bare, ScopeNetPolicy)
    assert floored.obs_size == (64, 36) and floored.path == path  # metadata reads through
    obs = np.zeros((36, 64, 3), np.uint8)
    every12 = make_policy("scopenet", path, max_look_gap=12, tile=(416, 416))
    assert every12.tile == (416, 416)  # the misfit test measures tiles against this detector
    for policy, looks in ((floored, 96 // LOOK_EVERY), (bare, 0), (every12, 96 // 2)):  # an always-skip model
        grid = policy.fit(TileGrid(1920, 1080))
        policy.reset(grid)
        assert sum(bool(policy(i, obs)) for i in range(96)) == looks


def test_the_policy_session_takes_the_providers_and_threads_asked_for(tmp_path):
    path = scopenet_model(tmp_path / "p.onnx", np.array([9, 0, 0, 0, 0, 0, 0], np.float32), np.zeros((7, 3), np.float32))
    policy = make_policy("scopenet", path, providers=["CPUExecutionProvider"], threads=2, max_look_gap=0)
    assert policy.session.get_providers() == ["CPUExecutionProvider"]
    assert policy.session.get_session_options().intra_op_num_threads == 2
    assert make_policy("scopenet", path, max_look_gap=0).session.get_session_options().intra_op_num_threads == 1


def test_scopenet_without_a_model_says_how_to_give_one(monkeypatch):
    from scopecli.policies import scopenet

    monkeypatch.setattr(scopenet, "shipped_policy", lambda: None)
    with pytest.raises(ScopeError, match=r"^policy 'scopenet' needs a model: pass --policy-model policy.onnx "
                                         r"\(none ships with this installation\)$"):
        make_policy("scopenet")


@pytest.mark.parametrize("size,grid,why", [((1024, 540), (1, 2), "tiles would be 341x341, upscaled 1.9x"),
                                           ((1764, 430), (1, 3), "1764x430 frames fill 44% of its 64x36 observation"),
                                           ((1080, 1920), (3, 2), "1080x1920 frames fill 31%")])
def test_frames_the_policy_was_not_made_for_get_round_robin_on_native_tiles(tmp_path, size, grid, why, caplog):
    import logging

    path = scopenet_model(tmp_path / "p.onnx", np.array([0, 0, 9, 0, 0, 0, 0], np.float32), np.zeros((7, 3), np.float32))
    policy = make_policy("scopenet", path)
    logging.getLogger("scope").addHandler(caplog.handler)
    try:
        planned = policy.fit(TileGrid(*size, 2, 3))
    finally:
        logging.getLogger("scope").removeHandler(caplog.handler)
    assert (planned.rows, planned.cols) == grid and why in caplog.text and "round-robin:4" in caplog.text
    assert (planned.width, planned.height) == size and planned.tiles[-1][2:] == size  # native tiles over the frame
    policy.reset(planned)
    assert not policy.needs_observation  # the learned policy does not run at all
    assert [policy(i, None) for i in range(9)] == [(0,), (), (), (), (1 % len(planned),), (), (), (), (2 % len(planned),)]
    fits = policy.fit(TileGrid(1920, 1080, 2, 3))  # 1080p: the learned policy, its own grid
    assert (fits.rows, fits.cols) == (2, 3)
    policy.reset(fits)
    assert policy.needs_observation and policy(0, np.zeros((36, 64, 3), np.uint8))[0] == 1  # the policy's own pick


def test_the_skip_threshold_moves_the_policy_along_its_compute_curve(tmp_path):
    from scopecli.policies.scopenet import decide

    logits = np.log(np.array([0.6, 0.3, 0.1, 0, 0, 0, 0]) + 1e-9)  # 60% sure a skip is right
    assert decide(logits) == SKIP
    assert decide(logits, threshold=0.7) == (0,)  # asks for more certainty to skip: looks
    path = scopenet_model(tmp_path / "p.onnx", np.zeros(7, np.float32), np.zeros((7, 3), np.float32))
    eager = make_policy("scopenet:0.7", path, max_look_gap=0)
    assert eager.threshold == 0.7 and eager.name == "scopenet:0.7"
    for bad in ("scopenet:1.5", "scopenet:often", "scopenet:0"):
        with pytest.raises(ScopeError, match="skip threshold must be a probability between 0 and 1"):
            make_policy(bad, path)


def test_eval_puts_each_threshold_beside_round_robin_at_its_key_frame_ratio(tmp_path):
    from scopecli.data.datasets import open_dataset
    from scopecli.data.synth import ProceduralScene, write_visdrone
    from scopecli.evaluate.runs import recall_rows
    from scopecli.pipeline import GridSpec

    write_visdrone(tmp_path, "s", ProceduralScene(640, 360, 12, seed=2, size_range=(14, 24), roads=True, frames_hint=24), 24,
                   video=False)
    seqs = open_dataset(tmp_path)
    skip_bias = np.array([0.4, 0, 0, 0, 0, 0, 0], np.float32)  # p(skip) about 0.2: zooms at 0.5, not at 0.1
    path = scopenet_model(tmp_path / "p.onnx", skip_bias, np.zeros((7, 3), np.float32))
    rows = recall_rows(seqs, ["scopenet:0.1", "scopenet"], lambda spec: GridSpec(2, 3), (64, 36), (0.5,),
                       {"model": path, "max_look_gap": 0})
    names = [r["policy"] for r in rows]
    assert names[:4] == ["scopenet:0.1", "round-robin:100", "scopenet", "round-robin:1"]  # never / always zooms
    assert rows[0]["keyframe_ratio"] == 0 and rows[2]["keyframe_ratio"] == 1


def test_a_policy_with_a_cell_map_runs_on_any_grid_and_zooms_where_its_best_cell_is(tmp_path):
    # logits always zoom, into tile 0 of the trained 2x3 grid; the cell map's best cell is
    # cell (row 2, column 4) of the 64x36 observation: x 32-40, y 16-24
    cells = np.zeros((5, 8), np.float32)
    cells[2, 4] = 5.0
    path = scopenet_model(tmp_path / "p.onnx", np.array([0, 9, 0, 0, 0, 0, 0], np.float32), np.zeros((7, 3)), cells=cells)
    floored, bare = make_policy("scopenet", path), make_policy("scopenet", path, max_look_gap=0)
    assert bare.any_grid
    strip = TileGrid(1284, 377, 1, 2)  # KIT's 3.4:1 frames on the auto grid: no fallback, the run's own tiles
    assert floored.fit(strip) is strip and floored.fallback is None
    obs = np.zeros((36, 64, 3), np.uint8)
    bare.reset(strip)
    assert bare(0, obs) == (1,)  # the right half holds the best cell
    bare.reset(TileGrid(1080, 1920, 3, 2))  # portrait, letterboxed to x 22-42: middle row, right column
    assert bare(0, obs) == (3,)
    bare.reset(TileGrid(1920, 1080, 2, 3))  # where it was trained: its own tile choice
    assert bare(0, obs) == (0,)


@pytest.mark.parametrize("flags, threads", [([], 1), (["--no-video"], min(2, os.cpu_count() or 1))])
def test_scope_detect_gives_the_policy_one_thread_beside_the_video_and_two_without(tmp_path, flags, threads):
    from scopecli import cli

    ctx = cli.detect.make_context("detect", ["clip.mp4", "-o", str(tmp_path), "--policy", "scopenet", *flags])
    _, options = cli.split_options({k: v for k, v in ctx.params.items() if k not in ("inputs", "output", "quiet")})
    stages, _ = cli.DetectJob(options, frozenset(), tmp_path).stages()
    policy = stages.make_policy()
    assert policy.session.get_session_options().intra_op_num_threads == threads
    assert stages.make_policy().session.get_session_options().intra_op_num_threads == threads  # every input's

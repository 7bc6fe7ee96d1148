"""The training environment's steps and rewards on hand-built tiny sequences."""

import numpy as np
import pytest

pytest.importorskip("gymnasium")

from scopecli.core.grid import TileGrid  # noqa: E402
from scopecli.core.truth import FrameTruth  # noqa: E402
from scopecli.policies import observation  # noqa: E402
from scopecli.training.env import ScopeEnv, Stage  # noqa: E402

# a 300x100 frame, 1x3 grid of 100x100 tiles; object 1 in tile 0, object 2 in tile 2
A = [10, 10, 30, 30]
B = [210, 10, 230, 30]


def stage(frames_truth, name="s"):
    truth = [FrameTruth(np.array(b, np.float32).reshape(-1, 4), np.array(i), np.array(["car"] * len(i), dtype=object))
             for b, i in frames_truth]
    frames = np.full((len(truth), 36, 108, 3), 90, np.uint8)
    return Stage(name, frames, truth, TileGrid(300, 100, 1, 3), observation.Letterbox.fit(300, 100, (108, 36)))


def env_of(*stages, **kw):
    env = ScopeEnv(list(stages), **kw)
    env.reset(seed=0)
    return env


TWO_OBJECTS = [([A, B], [1, 2])] * 4


def test_model_c_rewards_each_case():
    env = env_of(stage(TWO_OBJECTS))
    assert env.step(0)[1] == -1  # skip with objects untracked
    assert env.step(1)[1] == 1  # zoom catches object 1
    assert env.step(1)[1] == -2  # the same tile again: nothing new
    obs, reward, terminated, _, info = env.step(3)
    assert reward == 1 and terminated  # catches object 2; the only stage ends


def test_skip_is_rewarded_once_everything_is_tracked_and_tracking_follows_the_view():
    frames = [([A, B], [1, 2]), ([A, B], [1, 2]), ([A, B], [1, 2]), ([B], [2]), ([A, B], [1, 2])]
    env = env_of(stage(frames))
    env.step(1)
    _, _, _, _, info = env.step(3)
    assert info["tracked"] == 2 and info["objects"] == 2
    assert env.step(0)[1] == 1  # all tracked: skipping pays
    _, _, _, _, info = env.step(0)  # frame 3: object 1 left the view
    assert info["tracked"] == 1 and info["objects"] == 2
    assert env.step(0)[1] == -1  # object 1 came back, untracked


def test_thesis_reward_and_zoom_cost_knob():
    env = env_of(stage(TWO_OBJECTS), reward="thesis-1")
    assert env.step(0)[1] == 0
    assert env.step(1)[1] == 1  # 2 * 1 - 1
    assert env.step(1)[1] == -1
    cheap = env_of(stage(TWO_OBJECTS), zoom_cost=0.5)
    cheap.step(1)
    assert cheap.step(1)[1] == -0.5


def test_containment_threshold_decides_what_a_zoom_catches():
    half_out = [95, 10, 115, 30]  # 25% in tile 0, 75% in tile 1
    frames = [([half_out], [1])] * 2
    strict = env_of(stage(frames), containment=1.0)
    assert strict.step(2)[1] == -2
    loose = env_of(stage(frames), containment=0.7)
    assert loose.step(2)[1] == 1


def test_observation_marks_tracked_objects_and_stages_reset_tracking():
    env = ScopeEnv([stage(TWO_OBJECTS, "a"), stage(TWO_OBJECTS, "b")])
    obs, info = env.reset(seed=1)
    assert not (obs == observation.MARK_COLOR).all(2).any() and info["tracked"] == 0
    obs, *_ = env.step(1)
    marked = (obs == observation.MARK_COLOR).all(2)
    ys, xs = np.nonzero(marked)
    assert marked.any() and xs.max() < 36  # the mark of object 1, in the left third
    for _ in range(3):
        obs, _, terminated, _, info = env.step(0)
    assert not terminated and info["tracked"] == 0  # the second stage starts untracked
    assert env.observation_space.contains(obs) and env.action_space.n == 4

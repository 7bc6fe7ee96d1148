"""The shipped ScopeNet policy: its file and manifest, that it is the default, and that on a
scene it never saw it tracks more than round-robin at the same number of key-frames."""

import hashlib
import json
from pathlib import Path

import pytest

from scopecli.core.grid import TileGrid
from scopecli.evaluate import runs as ev
from scopecli.policies.registry import make_policy
from scopecli.policies.scopenet import shipped_policy

WEIGHTS = Path(__file__).resolve().parents[1] / "weights_export"
MANIFEST = WEIGHTS / "scopenet.manifest.json"


def test_installed_policy_is_the_one_in_weights_export_and_matches_its_manifest():
    manifest = json.loads(MANIFEST.read_text())
    path = shipped_policy()
    assert path is not None and path.stat().st_size <= 20e6
    assert hashlib.sha256(path.read_bytes()).hexdigest() == manifest["sha256"]
    assert hashlib.sha256((WEIGHTS / manifest["file"]).read_bytes()).hexdigest() == manifest["sha256"]
    assert "KIT AIS" in manifest["data"]["attribution"] and manifest["made_by"]
    assert {"ideal", "yolox"} <= set(manifest["metrics"])


def test_the_shipped_scopenet_loads_without_a_path():
    policy = make_policy("scopenet")
    assert (policy.rows, policy.cols) == (2, 3) and policy.obs_size == (640, 360)
    strip = TileGrid(1284, 377, 1, 2)  # it exports its cell map: it runs on any grid, no fallback
    assert policy.any_grid and policy.fit(strip) is strip and policy.fallback is None


@pytest.mark.slow
def test_on_an_unseen_scene_it_tracks_more_than_round_robin_at_its_key_frame_ratio(unseen):
    grid = TileGrid(1920, 1080, 2, 3)

    def run(spec: str, ratio: float = 0.25):
        return ev.ideal_recall(unseen, lambda world: ev.make_eval_policy(spec, world, ratio), grid,
                               thresholds=(0.5,))

    learned = run("scopenet")
    assert 0.02 < learned.keyframe_ratio < 0.5
    fixed = run(f"round-robin:{round(1 / learned.keyframe_ratio)}")
    assert learned.recall[0.5] > fixed.recall[0.5] + 0.03, (learned, fixed)

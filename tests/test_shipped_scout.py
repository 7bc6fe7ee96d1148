"""The shipped scout (weights_export/scout.json): installed, documented by its manifest, the
default policy, and better than round-robin at the same budget on a scene it never saw."""

import hashlib
import json
from pathlib import Path

import pytest

from scopecli.evaluate import runs as ev
from scopecli.evaluate.metrics import discovery
from scopecli.options import DEFAULT_POLICY
from scopecli.pipeline import GridSpec
from scopecli.policies.floor import DEFAULT_BUDGET, Floor
from scopecli.policies.registry import make_policy
from scopecli.policies.scout import ScoutPolicy, shipped_scout
from scopecli.tracking.motion import FlowMotion
from scopecli.tracking.tracker import Tracker

WEIGHTS = Path(__file__).resolve().parents[1] / "weights_export"
MANIFEST = WEIGHTS / "scout.manifest.json"


def test_the_shipped_scout_is_the_default_matches_its_manifest_and_holds_the_default_budget():
    assert DEFAULT_POLICY == "scout"
    manifest = json.loads(MANIFEST.read_text())
    path = shipped_scout()
    assert path is not None and hashlib.sha256(path.read_bytes()).hexdigest() == manifest["sha256"]
    assert manifest["made_by"] and "budgets" in manifest["metrics"] and manifest["data"]["held_out"]
    policy = make_policy("scout")
    assert isinstance(policy, Floor) and isinstance(policy.inner, ScoutPolicy) and policy.budget == DEFAULT_BUDGET


@pytest.mark.slow
def test_on_an_unseen_scene_it_tracks_more_than_round_robin_at_the_same_budget(unseen):
    """Ideal detector, real tracker: the share of true object-frames some track covers (as
    `scope eval --budgets` measures it: the floor's whole look finds nothing)."""
    def tracked(spec: str) -> tuple[float, float]:
        run = ev.run_policy([unseen], spec, None, lambda: Tracker(FlowMotion()), GridSpec(), (640, 360),
                            policy_options={"budget": 0.1}, whole_frame=False)
        return discovery([unseen.truth], run.tracks)["tracked"], run.stats.summary()["detector_calls_per_frame"]

    (scout, scout_calls), (fixed, fixed_calls) = tracked("scout"), tracked("round-robin")
    assert abs(scout_calls - 0.1) <= 0.01 and abs(fixed_calls - 0.1) <= 0.01
    assert scout > fixed + 0.02, (scout, fixed)

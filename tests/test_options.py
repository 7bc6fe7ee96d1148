"""The typed options a `scope detect` run is built from: one object, however it is made."""

import pickle
from dataclasses import FrozenInstanceError, fields
from pathlib import Path

import pytest

from scopecli import cli
from scopecli.api import tracker_of
from scopecli.options import DetectOptions, DetectorOptions, OutputOptions, ViewOptions


def options_of(args: list[str]) -> DetectOptions:
    ctx = cli.detect.make_context("detect", ["clip.mp4", "-o", "out", *args])
    return cli.split_options({k: v for k, v in ctx.params.items() if k not in ("inputs", "output", "quiet")})[1]


def test_the_command_lines_defaults_are_the_options_defaults():
    assert options_of([]) == DetectOptions()


def test_flags_and_a_yaml_config_make_the_same_options(tmp_path):
    config = tmp_path / "run.yaml"
    config.write_text("policy: round-robin\nbudget: 0.1\ngrid: 3x4\nconf: 0.3\nclasses: car,truck\nmax-lost: 10\n"
                      "video: false\nsave-frames: true\nstart: 2.5\n")
    flags = options_of(["--policy", "round-robin", "--budget", "0.1", "--grid", "3x4", "--conf", "0.3", "--classes",
                        "car,truck", "--max-lost", "10", "--no-video", "--save-frames", "--start", "2.5"])
    assert options_of(["--config", str(config)]) == flags
    assert flags.view == ViewOptions(policy="round-robin", budget=0.1, grid=(3, 4))
    assert flags.detection == DetectorOptions(conf=0.3, classes="car,truck")
    assert flags.tracking.max_lost == 10 and flags.source.start == 2.5
    assert "frames" in flags.output.outputs and not flags.output.video


def test_a_misspelt_option_fails_where_the_options_are_made():
    with pytest.raises(TypeError, match="max_lots"):
        DetectOptions.from_flat({"max_lots": 3})
    with pytest.raises(TypeError):
        DetectorOptions(confidence=0.5)


def test_options_are_frozen_and_travel_to_a_ray_worker_whole():
    options = options_of(["--policy", "interval:5", "--detector", "model.onnx", "--no-coco"])
    with pytest.raises(FrozenInstanceError):
        options.view.policy = "tiles"
    assert pickle.loads(pickle.dumps(options)) == options
    assert options.detection.detector == Path("model.onnx") and "coco" not in options.output.outputs


def test_flat_has_one_value_per_option_of_every_stage():
    flat = DetectOptions().flat()
    names = [f.name for stage in fields(DetectOptions) for f in fields(getattr(DetectOptions(), stage.name))]
    assert sorted(flat) == sorted(names) and len(names) == len(set(names))  # no name in two stages
    assert flat["outputs"] == OutputOptions().outputs
    assert DetectOptions.from_flat({k: v for k, v in flat.items() if k != "outputs"}) == DetectOptions()


def test_the_score_half_life_reaches_the_tracker_from_the_command_line():
    assert tracker_of(options_of([]).tracking).score_half_life == 120
    assert tracker_of(options_of(["--score-half-life", "0"]).tracking).score_half_life == 0

"""The shipped examples run as written."""

import json
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from scopecli import cli, configfile
from scopecli.core import boxes
from scopecli.data.datasets import open_dataset
from scopecli.data.synth import ProceduralScene, write_video
from scopecli.sources.frames import VideoSource

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


# what each shipped config asks for, written out by hand, and the key-frame share its policy
# gives on a 20-frame 1080p clip (the floor makes scopenet look at least every 24th frame per tile)
CONFIGS = {
    "full-frame.yaml": ({"policy": "full-frame"}, lambda r: r == 1.0),
    "interval.yaml": ({"policy": "interval:5"}, lambda r: r == 0.2),
    "round-robin.yaml": ({"policy": "round-robin:4", "grid": "auto", "tracker": "flow"}, lambda r: r == 0.25),
    "scopenet.yaml": ({"policy": "scopenet"}, lambda r: 0 < r < 1),
    "tiles.yaml": ({"policy": "tiles", "grid": "auto", "overlap": 0.1}, lambda r: r == 1.0),
}


def test_every_shipped_config_is_listed_here():
    assert sorted(p.name for p in (EXAMPLES / "configs").glob("*.yaml")) == sorted(CONFIGS)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_every_example_config_runs_detect_as_written(name, tmp_path, detector):
    from click.testing import CliRunner

    expected, ratio = CONFIGS[name]
    assert configfile.load(EXAMPLES / "configs" / name, cli.detect) == expected
    clip = tmp_path / "clip.mp4"
    write_video(str(clip), ProceduralScene(1920, 1080, 8, seed=1), 20)
    result = CliRunner().invoke(cli.main, ["detect", str(clip), "-o", str(tmp_path / "out"), "--config",
                                           str(EXAMPLES / "configs" / name), "--detector", str(detector), "-q",
                                           "--no-video", "--no-coco", "--no-visdrone"])
    assert result.exit_code == 0, result.output
    record = json.loads(result.stdout)
    assert {k: record["settings"][k] for k in expected} == expected and ratio(record["keyframe_ratio"])


@pytest.mark.slow
def test_folder_example_processes_every_video_and_resumes(tmp_path, detector):  # noqa: F811
    footage = tmp_path / "footage" / "day1"
    footage.mkdir(parents=True)
    for seed in (1, 2):
        write_video(str(footage / f"flight{seed}.mp4"), ProceduralScene(320, 240, 5, seed=seed), 8)
    out = tmp_path / "out"
    for _ in range(2):
        subprocess.run(["bash", str(EXAMPLES / "detect_folder.sh"), str(tmp_path / "footage"), str(out),
                        "--detector", str(detector), "--classes", "car", "-q"], check=True)
    lines = [json.loads(line) for line in Path(f"{out}.jsonl").read_text().splitlines()]
    assert sorted(r["status"] for r in lines) == ["skipped", "skipped"]  # second run resumed
    assert len(list(out.glob("*.mot.txt"))) == 2


@pytest.mark.slow
def test_the_procedural_example_is_remade_and_its_vehicles_tracked(tmp_path):
    """The documented `scope synth` command remakes the procedural clip exactly (and so gives
    its true boxes), and `scope detect` with every default tracks them."""
    made = subprocess.run(["scope", "synth", str(tmp_path / "truth"), "--seed", "11", "--frames", "288", "--fps", "24",
                           "--objects", "70", "--crf", "28", "--preset", "slow"], check=True, capture_output=True, text=True)
    assert json.loads(made.stdout)["frames"] == 288
    clip = EXAMPLES / "procedural.mp4"
    # the same frames: byte for byte with this libx264 build; another build may round differently
    remade = VideoSource(tmp_path / "truth" / "procedural-11.mp4")
    assert remade.count == 288 and all(cv2.PSNR(a, b) > 45 for a, b in zip(remade, VideoSource(clip)))
    assert clip.stat().st_size <= 2e6
    subprocess.run(["scope", "detect", str(clip), "-o", str(tmp_path / "out"), "-q"], check=True, capture_output=True)
    truth = open_dataset(tmp_path / "truth")[0].truth
    rows = np.loadtxt(tmp_path / "out" / "procedural.mot.txt", delimiter=",", ndmin=2)
    recall, precision = [], []
    for i, t in enumerate(truth[24:], 25):  # after the first second, once the policy has looked everywhere
        mine = rows[rows[:, 0] == i, 2:6].copy()
        mine[:, 2:] += mine[:, :2]
        if len(mine) and len(t.xyxy):
            overlap = boxes.iou(t.xyxy, mine)
            recall.append((overlap.max(1) >= 0.5).mean())
            precision.append((overlap.max(0) >= 0.5).mean())
    assert np.mean(recall) >= 0.7 and np.mean(precision) >= 0.8


@pytest.mark.slow
def test_the_city_example_is_remade_by_its_script_and_the_first_command_tracks_its_cars(tmp_path):
    """The README's first command, on the clip over a real drone image: its script (which needs
    ../shared) remakes it, and `scope detect` with every default finds its real, unlabelled
    cars, vehicle-sized and held from frame to frame, in well under a minute of run."""
    from tests.conftest import SHARED, need

    need(SHARED / "data" / "drift-sites" / "SiteB.jpg")
    clip = EXAMPLES / "city-flyover.mp4"
    repo = EXAMPLES.parent
    subprocess.run(["bash", str(EXAMPLES / "city-flyover.sh"), str(tmp_path / "work"), str(tmp_path / "remade.mp4")],
                   check=True, capture_output=True, cwd=repo)
    remade = VideoSource(tmp_path / "remade.mp4")
    assert remade.count == 240 and all(cv2.PSNR(a, b) > 45 for a, b in zip(remade, VideoSource(clip)))
    assert clip.stat().st_size <= 3e6
    assert "DRIFT" in (EXAMPLES / "ATTRIBUTION").read_text() and "CC BY 4.0" in (EXAMPLES / "ATTRIBUTION").read_text()
    done = subprocess.run(["scope", "detect", str(clip), "-o", str(tmp_path / "out"), "-q"], check=True,
                          capture_output=True, text=True)
    record = json.loads(done.stdout)
    assert record["status"] == "ok" and 0.15 <= record["detector_calls_per_frame"] <= 0.35
    rows = np.loadtxt(tmp_path / "out" / "city-flyover.mot.txt", delimiter=",", ndmin=2)
    per_frame = np.bincount(rows[:, 0].astype(int))[25:]  # after the first second
    assert np.median(per_frame) >= 15  # the frames show 30-60 cars, parked and on the road
    sides = np.maximum(rows[:, 4], rows[:, 5])
    assert 30 <= np.median(sides) <= 90  # cars 40-70 px long in the 4K image, seen at its own scale
    lives = np.bincount(rows[:, 1].astype(int))
    assert np.median(lives[lives > 0]) >= 24  # a car is held for a second or more, not found afresh

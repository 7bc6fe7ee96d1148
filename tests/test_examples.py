"""The shipped examples run as written."""

import json
import subprocess
from pathlib import Path

import pytest

from scopecli import cli, config
from scopecli.synth import ProceduralScene, write_video

from test_cli import detector  # noqa: F401  (fixture)

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.mark.parametrize("path", sorted((EXAMPLES / "configs").glob("*.yaml")), ids=lambda p: p.name)
def test_every_example_config_is_valid_for_detect(path):
    options = config.load(path, cli.detect)
    assert options["policy"]


def test_folder_example_processes_every_video_and_resumes(tmp_path, detector):  # noqa: F811
    footage = tmp_path / "footage" / "day1"
    footage.mkdir(parents=True)
    for seed in (1, 2):
        write_video(str(footage / f"flight{seed}.mp4"), ProceduralScene(320, 240, 5, seed=seed), 8)
    out = tmp_path / "out"
    for _ in range(2):
        subprocess.run(["bash", str(EXAMPLES / "detect_folder.sh"), str(tmp_path / "footage"), str(out), str(detector),
                        "--classes", "car", "-q"], check=True)
    lines = [json.loads(l) for l in Path(f"{out}.jsonl").read_text().splitlines()]
    assert sorted(r["status"] for r in lines) == ["skipped", "skipped"]  # second run resumed
    assert len(list(out.glob("*.mot.txt"))) == 2

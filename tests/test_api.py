"""The Python API: the README's example runs as written, and `track` gives what `scope detect` writes."""

import contextlib
import io
import os
import re
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import scopecli
from scopecli.cli import main

REPO = Path(__file__).resolve().parents[1]


def readme_example() -> str:
    section = (REPO / "README.md").read_text().split("## Python API", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


@pytest.mark.slow
def test_the_readme_example_runs_as_written():
    out = io.StringIO()
    here = os.getcwd()
    try:
        os.chdir(REPO)
        with contextlib.redirect_stdout(out):
            exec(readme_example(), {})
    finally:
        os.chdir(here)
    lines = out.getvalue().splitlines()
    vehicles = int(re.fullmatch(r"(\d+) vehicles tracked", lines[-1]).group(1))
    assert vehicles >= 30 and len(lines) >= 10  # its first 60 frames show about 40 cars; key-frames about 1 in 4


@pytest.mark.slow
def test_track_yields_what_scope_detect_writes(tmp_path):
    clip = REPO / "examples" / "procedural.mp4"
    result = CliRunner().invoke(main, ["detect", str(clip), "-o", str(tmp_path), "--max-frames", "40", "--start", "2",
                                       "--no-video", "--no-coco", "--no-visdrone", "-q"])
    assert result.exit_code == 0, result.output
    written = (tmp_path / "procedural.mot.txt").read_text().splitlines()
    rows = []
    frames = list(scopecli.track(clip, max_frames=40, start=2))
    for r in frames:
        for tid, (x, y, w, h), conf in zip(r.tracks.tracker_id, np.c_[r.tracks.xyxy[:, :2], r.tracks.xyxy[:, 2:] -
                                                                       r.tracks.xyxy[:, :2]], r.tracks.confidence):
            rows.append(f"{r.index + 1},{tid},{x:.2f},{y:.2f},{w:.2f},{h:.2f},{conf:.4f},-1,-1,-1")
    assert [r.index for r in frames] == list(range(48, 88))  # 2 s in at 24 fps, the clip's frame numbers
    assert rows == written and frames[0].image.shape == (1080, 1920, 3)
    assert sum(bool(r.regions) for r in frames) >= 5


def test_stopping_early_stops_the_run():
    frames = scopecli.track(REPO / "examples" / "procedural.mp4", policy="round-robin:4")
    first = [next(frames) for _ in range(3)]
    frames.close()  # the decode thread ends with it
    assert [r.index for r in first] == [0, 1, 2] and first[0].regions and not first[1].regions


def test_track_takes_the_options_scope_detect_builds():
    from scopecli.options import DetectOptions, SourceOptions, ViewOptions

    frames = [np.full((480, 640, 3), 90 + 10 * i, np.uint8) for i in range(6)]
    options = DetectOptions(view=ViewOptions(policy="round-robin:4"), source=SourceOptions(max_frames=5))
    results = list(scopecli.track(iter(frames), fps=10, options=options))
    assert [r.index for r in results] == [0, 1, 2, 3, 4]  # max_frames from the options, not the keywords
    assert [bool(r.regions) for r in results] == [True, False, False, False, True]  # round-robin:4 on one tile

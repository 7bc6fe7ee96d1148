"""`scope detect --workers N` on a real local Ray: the same files as a sequential run, a worker
killed mid-task retried, a bad input failing alone, files returned to the driver."""

from __future__ import annotations

import json
import os

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from conftest import free_port, records

from scopecli.cli import main
from scopecli.cluster import KILL_ONCE
from scopecli.core.detections import Detections
from scopecli.data.synth import ProceduralScene, write_video

pytestmark = pytest.mark.slow  # Ray, live streams and training runs: the full suite only

pytest.importorskip("ray", reason="Ray (the 'ray' extra, in the test extra) is not installed")

BOX_FILES = (".mot.txt", ".visdrone.txt", ".coco.json")


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
    root = tmp_path_factory.mktemp("clips")
    for seed in (1, 2, 3):
        write_video(str(root / f"flight{seed}.mp4"), ProceduralScene(320, 240, 6, seed=seed, size_range=(20, 30)), 20,
                    fps=10)
    (root / "notes.mp4").write_text("not a video")
    return root


def detect(args, detector, env=None):
    args = [str(a) for a in args]
    return CliRunner().invoke(main, ["detect", *args, "--policy", "round-robin:4", "--detector", str(detector), "-q"],
                              env=env)



@pytest.fixture(scope="module")
def sequential(clips, detector, tmp_path_factory):
    out = tmp_path_factory.mktemp("sequential")
    assert detect([*sorted(clips.glob("flight*.mp4")), "-o", out], detector).exit_code == 0
    return out


def same_box_files(a, b, names=("flight1", "flight2", "flight3")):
    return all((a / f"{n}{s}").read_bytes() == (b / f"{n}{s}").read_bytes() for n in names for s in BOX_FILES)


def test_workers_give_the_sequential_files_and_a_bad_input_fails_alone(clips, detector, sequential, tmp_path):
    inputs = [*sorted(clips.glob("flight*.mp4")), clips / "notes.mp4"]
    result = detect([*inputs, "-o", tmp_path, "--workers", "2"], detector)
    assert result.exit_code == 1  # the bad input
    by_input = {os.path.basename(r["input"]): r for r in records(result)}
    assert {k: r["status"] for k, r in by_input.items()} == {"flight1.mp4": "ok", "flight2.mp4": "ok", "flight3.mp4": "ok",
                                                           "notes.mp4": "failed"}
    assert "notes.mp4: not a readable video" in by_input["notes.mp4"]["error"]
    assert same_box_files(sequential, tmp_path)
    assert not list(tmp_path.glob("notes*")) and not list(tmp_path.glob(".*"))
    again = detect([*inputs[:3], "-o", tmp_path, "--workers", "2", "--skip-existing"], detector)
    assert [r["status"] for r in records(again)] == ["skipped"] * 3


def test_a_worker_killed_mid_task_is_retried_and_the_outputs_are_complete(clips, detector, sequential, tmp_path):
    marker = tmp_path / "killed"
    out = tmp_path / "out"
    result = detect([*sorted(clips.glob("flight*.mp4")), "-o", out, "--workers", "2"], detector,
                    env={KILL_ONCE: str(marker)})
    assert result.exit_code == 0, result.output
    assert marker.exists()  # one worker did die, three frames into its input
    assert [r["status"] for r in records(result)] == ["ok"] * 3
    assert same_box_files(sequential, out)
    assert not list(out.glob(".*"))  # what the killed worker had begun is gone


def test_returned_outputs_are_committed_by_the_driver(clips, detector, sequential, tmp_path, monkeypatch):
    monkeypatch.chdir(clips)  # inputs and -o given relative to here, as a shell user gives them
    result = detect(["flight1.mp4", "flight2.mp4", "flight3.mp4", "-o", tmp_path, "--workers", "2", "--return-outputs",
                     "--save-frames"], detector)
    assert result.exit_code == 0, result.output
    assert same_box_files(sequential, tmp_path)
    summary = json.loads((tmp_path / "flight2.summary.json").read_text())
    assert summary["outputs"]["mot"] == str(tmp_path / "flight2.mot.txt") and summary["status"] == "ok"
    assert summary["input"] == "flight2.mp4" and summary["source"]["path"] == str(clips / "flight2.mp4")
    assert len(list((tmp_path / "flight2").glob("*.jpg"))) == 20
    assert not list(tmp_path.glob(".*"))


def test_relative_inputs_and_output_mean_the_same_to_the_workers(clips, detector, sequential, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "in").symlink_to(clips)
    result = detect(["in/flight1.mp4", "in/flight2.mp4", "in/flight3.mp4", "-o", "out", "--workers", "2"], detector)
    assert result.exit_code == 0, result.output
    assert same_box_files(sequential, tmp_path / "out")


def test_return_outputs_without_a_cluster_is_refused(clips, detector, tmp_path):
    result = detect([clips / "flight1.mp4", "-o", tmp_path, "--return-outputs"], detector)
    assert result.exit_code == 2 and "--return-outputs goes with --workers or --ray" in result.stderr


def test_ctrl_c_on_the_driver_cancels_the_tasks_and_leaves_no_partial_files(detector, tmp_path):
    import signal
    import subprocess
    import time

    for seed in (1, 2):
        write_video(str(tmp_path / f"long{seed}.mp4"), ProceduralScene(320, 240, 6, seed=seed), 400, fps=10)
    out = tmp_path / "out"
    run = subprocess.Popen(["scope", "detect", str(tmp_path / "long1.mp4"), str(tmp_path / "long2.mp4"), "-o", str(out),
                            "--workers", "2", "--policy", "round-robin:4", "--detector", str(detector), "-q"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not (out.is_dir() and any(".partial-" in p.name for p in out.iterdir())) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert time.monotonic() < deadline, "no task started writing"
    run.send_signal(signal.SIGINT)
    stdout, stderr = run.communicate(timeout=120)
    assert run.returncode == 130, stderr
    assert "interrupted" in stderr and stdout == ""
    assert list(out.iterdir()) == []  # neither input finished: nothing of either, no temporary file


def test_a_long_video_split_across_workers_keeps_its_ids_across_the_borders(detector, tmp_path):
    """A 1280x720 clip (a 2x3 grid, so a segment's look schedule differs from the unsplit
    run's) in 3 segments: its tracks, scored against the true boxes, as good as unsplit."""
    from scopecli.data.datasets import open_dataset
    from scopecli.data.synth import write_visdrone
    from scopecli.evaluate.metrics import mot_metrics
    from scopecli.writers.encoder import Encoding

    scene = ProceduralScene(1280, 720, 12, seed=4, size_range=(30, 50), speed=2)
    write_visdrone(tmp_path / "data", "long", scene, 90, fps=10, encoding=Encoding(crf=18))
    truth = open_dataset(tmp_path / "data")[0].truth
    clip = tmp_path / "data" / "long.mp4"
    scores = {}
    for name, extra in (("whole", []), ("split", ["--workers", "2", "--segment-seconds", "3.3"])):
        result = CliRunner().invoke(main, ["detect", str(clip), "-o", str(tmp_path / name), "--policy", "round-robin:4",
                                           "-q", *extra])  # the shipped detector: real boxes
        assert result.exit_code == 0, result.output
        rows = np.loadtxt(tmp_path / name / "long.mot.txt", delimiter=",", ndmin=2)
        tracks = []
        for i in range(90):
            mine = rows[rows[:, 0] == i + 1]
            tracks.append(Detections(np.c_[mine[:, 2:4], mine[:, 2:4] + mine[:, 4:6]], mine[:, 6],
                                     np.zeros(len(mine)), mine[:, 1].astype(int)))
        scores[name] = mot_metrics([truth], [tracks])
        scores[name]["record"] = records(result)[0]
    assert scores["split"]["record"]["segments"] == 3 and scores["split"]["record"]["frames"] == 90
    assert scores["whole"]["IDF1"] > 0.6  # there is something to keep
    assert scores["split"]["IDF1"] >= scores["whole"]["IDF1"] - 0.02 and scores["split"]["MOTA"] >= scores["whole"]["MOTA"] - 0.02
    assert cv2.VideoCapture(str(tmp_path / "split" / "long.mp4")).get(cv2.CAP_PROP_FRAME_COUNT) == 90


@pytest.mark.parametrize("address, env, message", [
    ("127.0.0.1:{port}", None, "--ray 127.0.0.1:{port}: cannot connect to 127.0.0.1:{port} (Connection refused)"),
    ("auto", {"RAY_ADDRESS": ""}, "--ray auto: the RAY_ADDRESS environment variable is not set"),
    ("nonsense", None, "--ray nonsense: not an address (HOST:PORT or ray://HOST:PORT)"),
])
def test_a_cluster_address_that_does_not_answer_is_one_line_at_once(clips, detector, tmp_path, address, env, message):
    port = free_port()  # nothing listens there
    result = detect([clips / "flight1.mp4", "-o", tmp_path / "out", "--ray", address.format(port=port)], detector, env=env)
    assert result.exit_code == 2 and result.stderr.strip() == f"scope: {message.format(port=port)}"
    assert not (tmp_path / "out").exists()


def test_an_existing_cluster_runs_the_tasks(clips, detector, sequential, tmp_path):
    """`ray start --head` as a cluster would have it, and `--ray HOST:PORT` joining it."""
    import shutil
    import subprocess
    import tempfile

    port = free_port()  # for the head to listen on
    ray_cli = shutil.which("ray")
    assert ray_cli, "Ray's command line is not on PATH"
    temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # short: Ray's socket paths must fit 107 bytes
    started = subprocess.run([ray_cli, "start", "--head", f"--port={port}", "--num-cpus=2", "--include-dashboard=false",
                              "--disable-usage-stats", f"--temp-dir={temp}"], capture_output=True, text=True)
    assert started.returncode == 0, started.stderr
    try:
        result = detect([*sorted(clips.glob("flight*.mp4")), "-o", tmp_path / "out", "--ray", f"127.0.0.1:{port}"], detector)
        assert result.exit_code == 0, result.output
        assert same_box_files(sequential, tmp_path / "out")
    finally:
        subprocess.run([ray_cli, "stop", "--force"], capture_output=True)
        shutil.rmtree(temp, ignore_errors=True)


def test_a_long_video_whose_segment_fails_fails_alone_in_one_line(clips, detector, tmp_path):
    from scopecli.writers.encoder import Encoding

    whole = tmp_path / "whole.mp4"
    write_video(str(whole), ProceduralScene(320, 240, 6, seed=5, size_range=(20, 30)), 60, fps=10, encoding=Encoding(crf=10))
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(whole.read_bytes()[: whole.stat().st_size // 2])  # the index says 60 frames; half are there
    result = detect([cut, clips / "flight1.mp4", "-o", tmp_path / "out", "--workers", "2", "--segment-seconds", "2"],
                    detector)
    assert result.exit_code == 1
    by_input = {os.path.basename(r["input"]): r for r in records(result)}
    assert by_input["flight1.mp4"]["status"] == "ok"
    assert by_input["cut.mp4"]["status"] == "failed" and "cut.mp4: decoding stopped at frame" in by_input["cut.mp4"]["error"]
    assert "\n" not in by_input["cut.mp4"]["error"]
    assert not list((tmp_path / "out").glob("cut*")) and not list((tmp_path / "out").glob(".*"))


def test_a_long_thermal_video_split_across_workers_is_read_in_one_palette(tmp_path):
    """`--palette auto` decides a split video's palette once, by its first frame, as an unsplit
    run does: every segment is read as ironbow, though the later ones start on frames of
    another look, and the record says so."""
    ramp = np.tile(np.arange(256, dtype=np.uint8), (192, 1))
    frames = [cv2.applyColorMap(np.roll(ramp, 8 * i, axis=1), cv2.COLORMAP_INFERNO) for i in range(20)]
    frames += [np.dstack([np.roll(ramp, 8 * i, axis=1), np.full_like(ramp, 90), 255 - np.roll(ramp, 8 * i, axis=1)])
               for i in range(20)]  # vivid, but no palette's: as recorded, had a segment guessed on its own
    video = tmp_path / "thermal.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 10, (256, 192))
    for f in frames:
        writer.write(f)
    writer.release()
    result = CliRunner().invoke(main, ["detect", str(video), "-o", str(tmp_path / "out"), "--workers", "2",
                                       "--segment-seconds", "1.5", "--palette", "auto", "--policy", "full-frame"])
    assert result.exit_code == 0, result.output
    (record,) = records(result)
    assert record["segments"] >= 2 and record["palette"] == "ironbow" and record["frames"] == 40
    capture = cv2.VideoCapture(str(tmp_path / "out" / "thermal.mp4"))
    shown = []
    while (ok := capture.read())[0]:
        shown.append(ok[1].astype(int))
    assert len(shown) == 40
    assert all(np.median(np.abs(f[..., 0] - f[..., 2])) <= 2 for f in shown)  # every frame read back as grey
    again = tmp_path / "again.mp4"  # a path not yet named: each input is told once a process
    again.write_bytes(video.read_bytes())
    unread = CliRunner().invoke(main, ["detect", str(again), "-o", str(tmp_path / "as-recorded"), "--workers", "2",
                                       "--segment-seconds", "1.5", "--no-video"])
    assert unread.exit_code == 0 and "look like a thermal camera's ironbow palette" in unread.stderr

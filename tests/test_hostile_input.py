"""Bad and odd input as a hostile but realistic user gives it: configs, names, result files,
readers, models, videos, resumed batches, the Python API. Each is one clear line (or a run
that handles it) and loses nothing."""

import json
import os
import subprocess
import time

import av
import numpy as np
import pytest
from click.testing import CliRunner
from conftest import constant_model, records, write_video

from scopecli.cli import main
from scopecli.core.detections import Detections
from scopecli.core.errors import ScopeError
from scopecli.core.truth import FrameTruth
from scopecli.data.synth import ProceduralScene, write_visdrone


def detect(args, detector, input=None):
    args = [str(a) for a in args]
    result = CliRunner().invoke(main, ["detect", *args, "--policy", "round-robin:4", "--detector", str(detector), "-q"],
                                input=input)
    assert "Traceback" not in result.output
    return result


def test_a_yaml_alias_bomb_is_refused_at_once_in_one_line(tmp_path, detector):
    clip = write_video(tmp_path / "a.mp4", frames=2)
    inner = "&b0 [lol, lol, lol, lol, lol, lol, lol, lol, lol]"
    for i in range(1, 9):  # 9 ** 9 strings once expanded
        inner = f"&b{i} [{inner}, " + ", ".join([f"*b{i - 1}"] * 8) + "]"
    bomb = tmp_path / "bomb.yaml"
    bomb.write_text(f"classes: {inner}\n")
    start = time.monotonic()
    result = detect([clip, "-o", tmp_path / "o", "--config", bomb], detector)
    assert time.monotonic() - start < 10 and result.exit_code == 2
    assert "takes no anchors or aliases" in result.stderr and result.stderr.count("\n") == 1
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("text,message", [("max_frames: 2.7\n", "max_frames: 2.7 is not a whole number"),
                                          ("max_frames: true\n", "max_frames: True is not a whole number"),
                                          ("classes: [[car]]\n", "classes: a value or a list of values"),
                                          ("palette: arctic\n", "c.yaml: palette: 'arctic' is not one of none, black-hot"),
                                          ("tracker: sort\n", "c.yaml: tracker: 'sort' is not one of flow, csrt, kcf")])
def test_a_config_value_the_command_line_would_refuse_is_refused(tmp_path, detector, text, message):
    clip = write_video(tmp_path / "a.mp4", frames=2)
    cfg = tmp_path / "c.yaml"
    cfg.write_text(text)
    result = detect([clip, "-o", tmp_path / "o", "--config", cfg], detector)
    assert result.exit_code == 2 and message in result.stderr


def test_an_input_name_too_long_for_its_outputs_runs_under_a_shorter_one_beside_the_rest(tmp_path, detector):
    short = write_video(tmp_path / "short.mp4", frames=3)
    long = write_video(tmp_path / ("x" * 246 + ".mp4"), frames=3)
    result = detect([short, long, "-o", tmp_path / "o", "--no-video"], detector)
    assert result.exit_code == 0, result.stderr
    assert [r["status"] for r in records(result)] == ["ok", "ok"] and "too long for its output files" in result.stderr
    names = sorted(p.name for p in (tmp_path / "o").iterdir())
    assert "short.summary.json" in names and max(len(n.encode()) for n in names) <= 255
    assert sum(n.startswith("x" * 200) for n in names) == 4  # mot, visdrone, coco, summary


def test_stdin_lists_skip_comment_lines(tmp_path, detector):
    clip = write_video(tmp_path / "a.mp4", frames=2)
    result = detect(["-", "-o", tmp_path / "o", "--no-video"], detector, input=f"# flights of monday\n{clip}\n  # done\n")
    assert result.exit_code == 0 and [r["input"] for r in records(result)] == [str(clip)]


@pytest.mark.parametrize("category", [12, 999, -1])
def test_a_result_file_with_a_category_visdrone_has_not_is_one_line(tmp_path, category):
    data = tmp_path / "data"
    write_visdrone(data, "clip", ProceduralScene(320, 240, 4, seed=6, size_range=(20, 30), frames_hint=3), 3, video=False)
    results = tmp_path / "results"
    results.mkdir()
    (results / "clip.visdrone.txt").write_text(f"1,1,10,10,20,20,0.9,4,-1,-1\n2,1,10,10,20,20,0.9,{category},-1,-1\n")
    result = CliRunner().invoke(main, ["eval", "--data", str(data), "--results", str(results), "-q"])
    assert "Traceback" not in result.output and result.exit_code == 1
    assert f"clip.visdrone.txt:2: category {category} is not a VisDrone category" in result.stderr


def test_class_ids_the_names_do_not_hold_are_not_scored_as_another_class():
    from scopecli.evaluate.metrics import per_class_ap50

    truth = [FrameTruth([[0, 0, 10, 10], [20, 0, 30, 10]], [1, 2], ["car", "truck"])]
    names = ["car", "truck"]
    found = [Detections([[0, 0, 10, 10], [20, 0, 30, 10]], [0.9, 0.8], [0, -1])]  # -1 must not read as "truck"
    assert per_class_ap50(truth, found, names) == {"car": pytest.approx(1.0), "truck": 0.0}
    found = [Detections([[0, 0, 10, 10], [20, 0, 30, 10]], [0.9, 0.8], [0, 5])]  # past the names: no IndexError
    assert per_class_ap50(truth, found, names) == {"car": pytest.approx(1.0), "truck": 0.0}


def test_readers_refuse_a_binary_names_file_and_a_bad_seqinfo_in_one_line(tmp_path):
    from scopecli.data.datasets import open_dataset

    yolo = tmp_path / "yolo"
    yolo.mkdir()
    write_video(tmp_path / "unused.mp4", frames=1)
    import cv2

    cv2.imwrite(str(yolo / "a.jpg"), np.full((40, 60, 3), 90, np.uint8))
    (yolo / "a.txt").write_text("0 0.5 0.5 0.2 0.2\n")
    (yolo / "classes.names").write_bytes(b"\xff\xfe\x00car\x00")
    with pytest.raises(ScopeError, match="classes.names: class names, one a line must be UTF-8 text"):
        open_dataset(yolo)
    mot = tmp_path / "MOT-01"
    (mot / "img1").mkdir(parents=True)
    (mot / "gt").mkdir()
    cv2.imwrite(str(mot / "img1" / "000001.jpg"), np.full((40, 60, 3), 90, np.uint8))
    (mot / "gt" / "gt.txt").write_text("1,1,10,10,20,20,1,1,1\n")
    for ini, message in (("[Sequence]\nframeRate=abc\n", "frameRate 'abc' is not a number"),
                         ("frameRate=30\n", "not a MOTChallenge seqinfo.ini"),
                         ("[Sequence]\nframeRate=-5\n", "must be a positive number")):
        (mot / "seqinfo.ini").write_text(ini)
        with pytest.raises(ScopeError, match=message):
            open_dataset(mot)


def test_a_detector_that_declares_a_huge_input_is_a_bad_model_not_a_memory_error(tmp_path):
    clip = write_video(tmp_path / "a.mp4", frames=2)
    out = np.zeros((1, 6, 84), np.float32)
    huge = constant_model(tmp_path / "huge.onnx", {"output0": out}, input_shape=(1, 3, 100000, 100000))
    result = CliRunner().invoke(main, ["detect", str(clip), "-o", str(tmp_path / "o"), "--detector", str(huge), "-q"])
    assert result.exit_code == 2 and "declares a 100000x100000 input" in result.stderr
    assert "Traceback" not in result.output and not (tmp_path / "o").exists()


def _ts(path, size, frames, shade):
    with av.open(str(path), "w", format="mpegts") as out:
        stream = out.add_stream("mpeg2video", rate=10)
        stream.width, stream.height, stream.pix_fmt = *size, "yuv420p"
        for i in range(frames):
            image = np.full((size[1], size[0], 3), shade + i, np.uint8)
            out.mux(stream.encode(av.VideoFrame.from_ndarray(image, format="bgr24")))
        out.mux(stream.encode(None))
    return path.read_bytes()


def test_a_video_whose_frame_size_changes_midway_keeps_the_frames_before_as_partial(tmp_path, detector):
    joined = tmp_path / "joined.ts"
    joined.write_bytes(_ts(tmp_path / "a.ts", (640, 360), 8, 40) + _ts(tmp_path / "b.ts", (320, 240), 8, 90))
    result = detect([joined, "-o", tmp_path / "o", "--no-video"], detector)
    assert result.exit_code == 1
    (record,) = records(result)
    assert record["status"] == "partial" and "frame size changes" in record["error"] and 0 < record["frames"] <= 8
    coco = json.loads((tmp_path / "o" / "joined.coco.json").read_text())
    assert len(coco["images"]) == record["frames"] and {(i["width"], i["height"]) for i in coco["images"]} == {(640, 360)}


def test_skip_existing_runs_again_when_an_output_changed_since(tmp_path, detector):
    clip = write_video(tmp_path / "a.mp4", frames=4)
    out = tmp_path / "o"
    assert detect([clip, "-o", out, "--no-video", "--skip-existing"], detector).exit_code == 0
    summary = json.loads((out / "a.summary.json").read_text())
    assert set(summary["files"]) == {"a.mot.txt", "a.visdrone.txt", "a.coco.json"}
    assert records(detect([clip, "-o", out, "--no-video", "--skip-existing"], detector))[0]["status"] == "skipped"
    rows = (out / "a.mot.txt").read_bytes()
    (out / "a.mot.txt").write_bytes(b"")  # truncated by a crash, a full disk or a hand
    assert records(detect([clip, "-o", out, "--no-video", "--skip-existing"], detector))[0]["status"] == "ok"
    assert (out / "a.mot.txt").read_bytes() == rows


def test_a_training_run_that_cannot_start_leaves_no_run_folder(tmp_path):
    pytest.importorskip("torch")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    out = tmp_path / "run"
    result = CliRunner().invoke(main, ["train", "--data", str(tmp_path), "--trunk", str(bad), "--output", str(out), "-q"])
    assert result.exit_code == 2 and "bad.pt" in result.stderr and not out.exists()
    result = CliRunner().invoke(main, ["train", "--target", "detector", "--data", str(tmp_path), "--output", str(out), "-q"])
    assert result.exit_code == 2 and not out.exists()


@pytest.mark.slow
def test_the_sweep_after_a_cancel_waits_for_workers_that_are_still_exiting(tmp_path):
    from scopecli.batch import sweep_partials

    # a worker that is not this process's child (as Ray's are not the driver's): a detached sleep
    pid = int(subprocess.run(["sh", "-c", "sleep 1 >/dev/null 2>&1 & echo $!"], capture_output=True, text=True).stdout)
    left = tmp_path / f".a.mot.partial-{pid}.txt"
    left.write_text("1,1,0,0,1,1,1,-1,-1,-1\n")
    assert sweep_partials(tmp_path) == 0 and left.exists()  # its writer still runs: not touched
    assert sweep_partials(tmp_path, settle=10.0) == 1 and not left.exists()
    mine = tmp_path / f".b.mot.partial-{os.getpid()}.txt"
    mine.write_text("")
    assert sweep_partials(tmp_path, settle=0.5) == 0 and mine.exists()  # this process's own are not waited for


def test_track_takes_frames_the_caller_has_and_refuses_what_is_not_bgr(detector):
    import scopecli

    scene = ProceduralScene(320, 240, 5, seed=3, size_range=(20, 30), frames_hint=6)
    frames = [f.image for f in scene.frames(6)]
    got = list(scopecli.track(iter(frames), fps=10, detector=str(detector), policy="round-robin:4", max_frames=5))
    assert [r.index for r in got] == [0, 1, 2, 3, 4] and got[0].image.shape == (240, 320, 3)
    assert sum(len(r.regions) for r in got) > 0  # the detector ran on some of them
    for bad, message in (([frames[0][..., 0]], "frame 1 is a uint8 array of shape (240, 320)"),
                         ([frames[0].astype(np.float32)], "frame 1 is a float32 array"),
                         ([frames[0], frames[1][:100]], "frame 2 is 320x100, the first was 320x240"),
                         ([], "the iterable gave no frames")):
        with pytest.raises(ScopeError, match=message.replace("(", r"\(").replace(")", r"\)")):
            list(scopecli.track(bad, detector=str(detector), policy="round-robin:4"))

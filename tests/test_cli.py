"""`scope detect` end to end on files the tests write: shell habits, exit codes, bad inputs."""

import itertools
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from conftest import constant_model, records, write_video

from scopecli.cli import main
from scopecli.core.shipped import shipped_model
from scopecli.sources.frames import VideoSource


def run(args, detector, input=None):
    """`scope detect` with a fixed schedule unless args name a policy or a config: these tests
    are about inputs and outputs, and the learned default finds nothing to zoom into in noise."""
    args = list(map(str, args))
    fixed = [] if {"--policy", "--config"} & set(args) else ["--policy", "round-robin:4"]
    result = CliRunner().invoke(main, ["detect", *args, *fixed, "--detector", str(detector), "-q"], input=input)
    assert "Traceback" not in result.output
    return result



def error_lines(result):
    return [line for line in result.stderr.splitlines() if line.startswith("scope:")]


def test_stdin_list_writes_every_output_and_one_json_line_each(tmp_path, detector):
    a, b = write_video(tmp_path / "a.mp4"), write_video(tmp_path / "b.avi", fourcc="MJPG")
    out = tmp_path / "out"
    result = run(["-", "-o", out], detector, input=f"{a}\n\n{b}\n")
    assert result.exit_code == 0, result.stderr
    lines = records(result)
    assert [r["status"] for r in lines] == ["ok", "ok"] and lines[0]["frames"] == 12
    assert lines[0]["keyframe_ratio"] == pytest.approx(3 / 12)  # round-robin:4
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(f"{n}{s}" for n in "ab" for s in (".mot.txt", ".visdrone.txt", ".coco.json", ".mp4", ".summary.json"))
    assert json.loads((out / "a.summary.json").read_text())["status"] == "ok"
    assert (out / "a.mot.txt").read_text().startswith("1,")


def test_real_executable_reads_stdin_and_keeps_logs_off_stdout(tmp_path, detector):
    clip = write_video(tmp_path / "c.mp4", frames=4)
    proc = subprocess.run([sys.executable, "-m", "scopecli.cli", "detect", "-", "-o", str(tmp_path / "o"),
                           "--detector", str(detector), "--no-video"], input=f"{clip}\n", capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert [json.loads(line)["status"] for line in proc.stdout.splitlines()] == ["ok"]
    assert "frames" in proc.stderr  # the log line went to stderr


def test_skip_existing_resumes_a_batch(tmp_path, detector):
    clip = write_video(tmp_path / "a.mp4")
    out = tmp_path / "out"
    assert run([clip, "-o", out], detector).exit_code == 0
    before = (out / "a.mot.txt").stat().st_mtime_ns
    second = run([clip, "-o", out, "--skip-existing"], detector)
    assert [r["status"] for r in records(second)] == ["skipped"]
    assert (out / "a.mot.txt").stat().st_mtime_ns == before


def test_a_failed_input_gives_exit_1_and_the_rest_still_run(tmp_path, detector):
    good = write_video(tmp_path / "good.mp4")
    not_video = tmp_path / "notes.mp4"
    not_video.write_text("this is not a video")
    result = run([tmp_path / "missing.mp4", not_video, good, "-o", tmp_path / "out"], detector)
    assert result.exit_code == 1
    assert [r["status"] for r in records(result)] == ["failed", "failed", "ok"]
    errors = error_lines(result)
    assert "missing.mp4: no such file or folder" in errors[0]
    assert "notes.mp4: not a readable video" in errors[1]
    assert not list((tmp_path / "out").glob("notes*")) and not list((tmp_path / "out").glob(".*"))


def test_truncated_video_keeps_the_frames_done_and_is_marked_partial(tmp_path, detector):
    whole = write_video(tmp_path / "whole.avi", frames=30, fourcc="MJPG")
    cut = tmp_path / "cut.avi"
    cut.write_bytes(whole.read_bytes()[: whole.stat().st_size // 2])
    result = run([cut, "-o", tmp_path / "out"], detector)
    assert result.exit_code == 1
    (record,) = records(result)
    assert record["status"] == "partial" and "decoding stopped at frame" in record["error"]
    assert 5 < record["frames"] < 30
    summary = json.loads((tmp_path / "out" / "cut.summary.json").read_text())
    assert summary["status"] == "partial" and summary["frames"] == record["frames"]
    mot_frames = {int(line.split(",")[0]) for line in (tmp_path / "out" / "cut.mot.txt").read_text().splitlines()}
    assert max(mot_frames) == record["frames"]


def test_zero_frames_and_empty_folder(tmp_path, detector):
    empty_video = write_video(tmp_path / "empty.avi", frames=0, fourcc="MJPG")
    (tmp_path / "seq").mkdir()
    result = run([empty_video, tmp_path / "seq", "-o", tmp_path / "out"], detector)
    assert result.exit_code == 1
    errors = error_lines(result)
    assert len(errors) == 2 and "empty.avi" in errors[0] and "seq: folder holds no images" in errors[1]
    assert list((tmp_path / "out").iterdir()) == []


def test_frames_smaller_than_one_tile(tmp_path, detector):
    tiny = write_video(tmp_path / "tiny.mp4", size=(48, 32))
    result = run([tiny, "-o", tmp_path / "out", "--grid", "2x3"], detector)
    assert result.exit_code == 1 and "smaller than 32 px" in error_lines(result)[0]
    assert run([tiny, "-o", tmp_path / "out", "--policy", "full-frame"], detector).exit_code == 0
    assert run([tiny, "-o", tmp_path / "out2"], detector).exit_code == 0  # the default grid: one tile, the frame


def test_grayscale_inputs_are_read_as_colour(tmp_path, detector):
    seq = tmp_path / "grey"
    seq.mkdir()
    for i in range(3):
        cv2.imwrite(str(seq / f"{i + 1:07d}.png"), np.full((240, 320), 100 + i, np.uint8))
    grey_video = write_video(tmp_path / "grey.avi", fourcc="MJPG", grey=True)
    result = run([seq, grey_video, "-o", tmp_path / "out", "--policy", "tiles"], detector)
    assert result.exit_code == 0, result.stderr
    assert [r["frames"] for r in records(result)] == [3, 12]


def test_an_image_file_is_an_input_of_one_frame_named_after_it(tmp_path, detector):
    still, deep = tmp_path / "still.jpg", tmp_path / "thermal.tif"
    cv2.imwrite(str(still), np.full((240, 320, 3), 90, np.uint8))
    cv2.imwrite(str(deep), np.tile(np.linspace(20, 30, 320, dtype=np.float32), (240, 1)))
    (tmp_path / "broken.png").write_bytes(b"\x89PNG not really")
    out = tmp_path / "out"
    result = run([still, deep, tmp_path / "broken.png", "-o", out, "--policy", "full-frame"], detector)
    assert result.exit_code == 1
    assert [(r["status"], r.get("frames")) for r in records(result)] == [("ok", 1), ("ok", 1), ("failed", None)]
    assert error_lines(result) == [f"scope: {tmp_path / 'broken.png'}: not a readable image"]
    assert [len(json.loads((out / f"{n}.coco.json").read_text())["annotations"]) for n in ("still", "thermal")] == [1, 1]
    assert sorted(p.name for p in out.iterdir() if p.name.startswith("broken")) == []


def test_a_lone_still_seen_through_fewer_calls_than_tiles_says_how_to_see_every_tile(tmp_path, detector):
    still = tmp_path / "still.jpg"
    cv2.imwrite(str(still), np.full((1080, 1920, 3), 90, np.uint8))
    hint = "one frame, looked at with 2 of its 6 tiles' calls; --policy tiles looks at every tile"
    default = run([still, "-o", tmp_path / "default", "--policy", "scout", "--grid", "2x3", "--no-video"], detector)
    assert default.exit_code == 0 and f"{still}: {hint}" in default.stderr, default.stderr
    tiles = run([still, "-o", tmp_path / "tiles", "--policy", "tiles", "--grid", "2x3", "--no-video"], detector)
    assert tiles.exit_code == 0 and "one frame" not in tiles.stderr and records(tiles)[0]["detector_calls"] == 6
    video = run([write_video(tmp_path / "a.mp4", frames=2), "-o", tmp_path / "video", "--no-video"], detector)
    assert "one frame" not in video.stderr


def test_the_run_log_counts_one_frame_and_many_in_english(tmp_path, detector):
    still = tmp_path / "still.jpg"
    cv2.imwrite(str(still), np.full((240, 320, 3), 90, np.uint8))
    video = write_video(tmp_path / "a.mp4", frames=3)
    result = CliRunner().invoke(main, ["detect", str(still), str(video), "-o", str(tmp_path / "out"), "--no-video",
                                       "--policy", "full-frame", "--detector", str(detector)])
    assert result.exit_code == 0, result.stderr
    assert f"{still}: 1 frame, " in result.stderr and f"{video}: 3 frames, " in result.stderr, result.stderr


EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "city-flyover.mp4"


def test_frames_too_far_apart_to_track_between_say_how_to_see_every_tile_and_a_video_does_not(tmp_path, detector):
    stills = tmp_path / "stills"
    stills.mkdir()
    # the example fly-over two seconds apart: the ground does not follow, each frame after the first is a cut
    for i, frame in enumerate(itertools.islice(VideoSource(EXAMPLE), 0, 240, 60)):
        cv2.imwrite(str(stills / f"{i + 1:07d}.jpg"), frame)
    default = run([stills, "-o", tmp_path / "default", "--grid", "2x3", "--no-video"], detector)
    record = records(default)[0]
    assert default.exit_code == 0 and record["cuts"] == 3, default.stderr
    hint = (f"{stills}: 3 of its 4 frames are cuts (unrelated stills, or frames too far apart to track between), "
            f"each seen whole, downsampled: {record['detector_calls']} calls where its 6 tiles a frame make 24; "
            "--policy tiles looks at every tile")
    assert hint in default.stderr, default.stderr
    tiles = run([stills, "-o", tmp_path / "tiles", "--policy", "tiles", "--grid", "2x3", "--no-video"], detector)
    assert tiles.exit_code == 0 and "are cuts" not in tiles.stderr and records(tiles)[0]["detector_calls"] == 24
    video = tmp_path / "video"
    video.mkdir()
    for i, frame in enumerate(itertools.islice(VideoSource(EXAMPLE), 8)):  # consecutive frames follow
        cv2.imwrite(str(video / f"{i + 1:07d}.jpg"), frame)
    followed = run([video, "-o", tmp_path / "followed", "--grid", "2x3", "--no-video"], detector)
    assert records(followed)[0]["cuts"] == 0 and "are cuts" not in followed.stderr


def test_image_folder_with_mixed_sizes_names_the_odd_file(tmp_path, detector):
    seq = tmp_path / "seq"
    seq.mkdir()
    for i, size in enumerate([(240, 320), (240, 320), (200, 320)]):
        cv2.imwrite(str(seq / f"{i + 1:07d}.jpg"), np.full((*size, 3), 90, np.uint8))
    result = run([seq, "-o", tmp_path / "out"], detector)
    assert result.exit_code == 1
    assert "0000003.jpg: frame is 320x200 but the sequence started at 320x240" in error_lines(result)[0]
    assert records(result)[0]["frames"] == 2


def test_model_and_option_errors_exit_2_with_one_line(tmp_path, detector):
    clip = write_video(tmp_path / "a.mp4", frames=2)
    classifier = constant_model(tmp_path / "cls.onnx", {"prob": np.zeros((1, 1000), np.float32)})
    cases = [
        (["--detector", classifier], "match no known detector layout"),
        (["--classes", "car,bicycle"], "unknown class name 'bicycle'"),
        (["--policy", "zoom"], "unknown policy 'zoom'"),
        (["--grid", "2by3"], "--grid"),
    ]
    for extra, message in cases:
        result = CliRunner().invoke(main, ["detect", str(clip), "-o", str(tmp_path / "o"), "--detector", str(detector),
                                           *map(str, extra)])
        assert result.exit_code == 2, (extra, result.output)
        assert len(error_lines(result)) == 1 and message in result.stderr
        assert "Traceback" not in result.output


def test_unwritable_output_folder(tmp_path, detector):
    clip = write_video(tmp_path / "a.mp4", frames=2)
    a_file = tmp_path / "taken"
    a_file.write_text("")
    for out, message in [(a_file, "exists and is not a folder"), (Path("/proc/scope-out"), "not writable")]:
        result = run([clip, "-o", out], detector)
        assert result.exit_code == 2 and message in result.stderr


def test_yaml_config_sets_options_flags_override_and_bad_keys_are_named(tmp_path, detector):
    clip = write_video(tmp_path / "a.mp4", frames=6)
    cfg = tmp_path / "c.yaml"
    cfg.write_text("policy: tiles\nclasses: [car]\nvideo: false\n")
    result = run([clip, "-o", tmp_path / "o", "--config", cfg], detector)
    assert result.exit_code == 0 and records(result)[0]["policy"] == "tiles"
    assert not (tmp_path / "o" / "a.mp4").exists()
    result = run([clip, "-o", tmp_path / "o2", "--config", cfg, "--policy", "interval:3"], detector)
    assert records(result)[0]["policy"] == "interval:3"

    cfg.write_text("trackr: csrt\n")
    result = run([clip, "-o", tmp_path / "o3", "--config", cfg], detector)
    assert result.exit_code == 2 and "unknown key 'trackr'; did you mean 'tracker'?" in result.stderr
    cfg.write_text("policy: [tiles\n")
    result = run([clip, "-o", tmp_path / "o3", "--config", cfg], detector)
    assert result.exit_code == 2 and "not valid YAML at line 2" in result.stderr
    assert result.stderr.count("\n") == 1  # one line, no usage block


def test_help_has_examples():
    result = CliRunner().invoke(main, ["detect", "--help"])
    assert result.exit_code == 0 and "scope detect - -o out/ --skip-existing" in result.output


def test_inputs_with_the_same_name_do_not_overwrite_each_other(tmp_path, detector):
    for day in ("day1", "day2"):
        (tmp_path / day).mkdir()
        write_video(tmp_path / day / "DJI_0001.mp4", frames=3)
    out = tmp_path / "out"
    result = run([str(tmp_path / "day*" / "DJI_0001.mp4"), "-o", out, "--no-video"], detector)
    assert result.exit_code == 0
    assert sorted(p.name for p in out.glob("*.summary.json")) == ["DJI_0001.summary.json", "day2_DJI_0001.summary.json"]


def test_unavailable_execution_provider_is_a_usage_error(tmp_path, detector):
    clip = write_video(tmp_path / "a.mp4", frames=2)
    result = run([clip, "-o", tmp_path / "o", "--providers", "NoSuchExecutionProvider"], detector)
    assert result.exit_code == 2 and "execution provider NoSuchExecutionProvider not available" in result.stderr


def test_scopenet_policy_runs_end_to_end_on_the_tracker_marks(tmp_path, detector):
    from conftest import scopenet_model

    bias = np.array([0, 0, 0, 3, 0, 0, 0], np.float32)  # zoom into tile 2 (top right) ...
    gain = np.zeros((7, 3), np.float32)
    gain[0, :2] = [2e5, -2e5]  # ... until a magenta mark (blue, no green) appears: then skip
    policy = scopenet_model(tmp_path / "policy.onnx", bias, gain)
    clip = tmp_path / "grey"  # lossless neutral grey: blue == green, so only marks move the logits
    clip.mkdir()
    for i in range(12):
        cv2.imwrite(str(clip / f"{i + 1:07d}.png"), np.full((180, 320, 3), 128, np.uint8))  # 16:9, as the policy
    result = run([clip, "-o", tmp_path / "o", "--policy", "scopenet", "--policy-model", policy, "--max-look-gap", "0"],
                 detector)  # the policy alone: no floor
    assert result.exit_code == 0, result.stderr
    (record,) = records(result)
    assert record["keyframe_ratio"] == pytest.approx(1 / 12, abs=1e-3) and record["detector_calls"] == 1
    first = np.loadtxt(tmp_path / "o" / "grey.mot.txt", delimiter=",", ndmin=2)[0]
    assert first[0] == 1 and 200 <= first[2] + first[4] / 2 <= 320  # the car found in tile 2 (x 200..320)


def test_the_cli_works_without_the_optional_extras_installed():
    """`pip install .` has no torch or gymnasium: every command must still load and say what
    it needs instead of crashing."""
    code = """
import importlib.abc, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ('torch', 'gymnasium', 'onnx'):
            raise ImportError('blocked: ' + name)
sys.meta_path.insert(0, Block())
import importlib.util
importlib.util.find_spec = lambda name, *a: None if name.split('.')[0] in ('torch', 'gymnasium', 'onnx') else _find(name, *a)
"""
    code = "import importlib.util\n_find = importlib.util.find_spec\n" + code + """
from click.testing import CliRunner
from scopecli.cli import main
from scopecli.core.shipped import shipped_model
for cmd in ('detect', 'synth', 'eval', 'train', 'export-onnx'):
    assert CliRunner().invoke(main, [cmd, '--help']).exit_code == 0, cmd
r = CliRunner().invoke(main, ['train', '--data', 'x'])
assert r.exit_code == 2 and "pip install 'scope[train]'" in r.output, r.output
print('ok')
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr


def test_options_are_checked_before_any_input_is_read(tmp_path, detector):
    from conftest import scopenet_model

    clip = write_video(tmp_path / "a.mp4", frames=2)
    policy = scopenet_model(tmp_path / "policy.onnx", np.zeros(7, np.float32), np.zeros((7, 3), np.float32))
    latin1 = tmp_path / "latin1.yaml"
    latin1.write_bytes("policy: t\xe9les\n".encode("latin-1"))
    cases = [
        (["--obs-size", "0x0"], "'--obs-size': '0x0': each side must be at least 16"),
        (["--grid", "3x3", "--policy", "scopenet", "--policy-model", policy], "--grid 3x3: the policy"),
        (["--obs-size", "320x180", "--policy", "scopenet", "--policy-model", policy], "takes 64x36 observations"),
        (["--labels", tmp_path / "nope.names"], "'--labels': File"),
        (["--config", latin1], "latin1.yaml: not UTF-8 text"),
    ]
    for extra, message in cases:
        out = tmp_path / "never"
        result = CliRunner().invoke(main, ["detect", str(clip), "-o", str(out), "--detector", str(detector), *map(str, extra)])
        assert result.exit_code == 2, (extra, result.output)
        assert result.stderr.count("\n") == 1 and message in result.stderr, (extra, result.stderr)
        assert not out.exists()  # refused before anything was written
    warned = CliRunner().invoke(main, ["detect", str(clip), "-o", str(tmp_path / "o"), "--detector", str(detector),
                                       "--policy", "tiles", "--policy-model", str(policy), "-q"])
    assert warned.exit_code == 0 and "--policy-model" in warned.stderr and "not used by this policy" in warned.stderr


def test_train_and_synth_options_are_checked_before_any_work(tmp_path):
    cases = [
        (["train", "--data", str(tmp_path), "--updates", "0"], "'--updates': 0 is not in the range x>=1"),
        (["train", "--data", str(tmp_path), "--model", "Z"], "'--model': 'Z' is not one of 'A', 'B', 'C', 'D'"),
        (["train", "--data", str(tmp_path), "--resume", str(tmp_path / "gone.pt")], "'--resume': File"),
        (["synth", str(tmp_path / "s"), "--names", str(tmp_path / "gone.names")], "'--names': File"),
        (["synth", str(tmp_path / "s"), "--size", "8x8"], "each side must be at least 16"),
    ]
    for args, message in cases:
        result = CliRunner().invoke(main, args)
        assert result.exit_code == 2 and result.stderr.count("\n") == 1 and message in result.stderr, (args, result.output)
    assert not (tmp_path / "s").exists()


def _fake_distribution(site, name):
    """A real installed-package record, as pip leaves one (dist-info with METADATA)."""
    info = site / f"{name.replace('-', '_')}-4.10.0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 4.10.0\n")


@pytest.mark.slow
def test_a_second_opencv_package_is_named_with_the_fix(tmp_path, detector):
    site = tmp_path / "site"
    _fake_distribution(site, "opencv-python")
    clip = write_video(tmp_path / "a.mp4", frames=2)
    env = {**__import__("os").environ, "PYTHONPATH": f"{site}:{Path(__file__).resolve().parents[1]}"}
    proc = subprocess.run([sys.executable, "-m", "scopecli.cli", "detect", str(clip), "-o", str(tmp_path / "o"),
                           "--detector", str(detector), "--policy", "round-robin:4", "-q"],
                          env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "several OpenCV packages are installed (opencv-python, opencv-contrib-python-headless)" in proc.stderr
    fix = "pip uninstall -y opencv-python opencv-contrib-python-headless && pip install opencv-contrib-python-headless"
    assert fix in proc.stderr


def test_contrib_trackers_missing_from_cv2_is_a_usage_error_with_the_fix(tmp_path, detector):
    clip = write_video(tmp_path / "a.mp4", frames=2)
    code = f"""
import sys, cv2
del cv2.TrackerCSRT_create  # what a plain opencv-python wheel's cv2 looks like
from scopecli.cli import main
from scopecli.core.shipped import shipped_model
sys.argv = ['scope', 'detect', {str(clip)!r}, '-o', {str(tmp_path / 'o')!r}, '--detector', {str(detector)!r}, '--tracker', 'csrt']
main()
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert "--tracker csrt needs OpenCV's contrib trackers" in proc.stderr
    assert "pip install opencv-contrib-python-headless" in proc.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("flags,message", [
    (["--device", "gpu"], "--device gpu: unknown device; choose one of cpu, cuda, tensorrt, openvino, directml, coreml"),
    (["--device", "cpu:1"], "--device cpu:1: cpu takes no device number"),
    (["--device", "cuda:x"], None),  # no CUDA here: refused for that, or for the number where CUDA is installed
    (["--device", "cpu", "--providers", "CPUExecutionProvider"], "--device and --providers both choose where models run"),
])
def test_a_device_that_cannot_be_used_is_one_line_and_nothing_is_written(tmp_path, flags, message):
    clip = write_video(tmp_path / "a.mp4", frames=2)
    result = CliRunner().invoke(main, ["detect", str(clip), "-o", str(tmp_path / "out"), *flags])
    assert result.exit_code == 2 and len(result.stderr.strip().splitlines()) == 1
    assert message is None or message in result.stderr
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").iterdir())


def test_the_cpu_device_runs_both_models_on_the_cpu(tmp_path):
    from scopecli.detectors.onnx import OnnxDetector
    from scopecli.detectors.session import device_providers
    from scopecli.policies.registry import make_policy

    assert device_providers("cpu") == ["CPUExecutionProvider"]
    detector = OnnxDetector(shipped_model(), providers=device_providers("cpu"))
    policy = make_policy("scopenet", providers=device_providers("cpu"), max_look_gap=0)
    assert detector.session.get_providers() == policy.session.get_providers() == ["CPUExecutionProvider"]
    clip = write_video(tmp_path / "a.mp4", frames=3)
    result = CliRunner().invoke(main, ["detect", str(clip), "-o", str(tmp_path / "out"), "--device", "cpu", "-q"])
    assert result.exit_code == 0 and json.loads(result.stdout)["status"] == "ok"


def _mot(path):
    """Frame number -> the sorted boxes of that frame in a MOT file."""
    rows = [line.split(",") for line in path.read_text().splitlines()]
    return {f: sorted(tuple(float(v) for v in r[2:6]) for r in rows if int(r[0]) == f) for f in {int(r[0]) for r in rows}}


@pytest.mark.slow
def test_a_part_of_a_video_keeps_the_videos_frame_numbers_and_its_frames(tmp_path):
    from scopecli.data.synth import ProceduralScene
    from scopecli.data.synth import write_video as render

    clip = tmp_path / "clip.mp4"
    render(str(clip), ProceduralScene(640, 360, 12, seed=2, frames_hint=30), 30, fps=10)
    common = ["--policy", "tiles", "--no-video", "--no-coco", "--no-visdrone", "-q"]
    whole = CliRunner().invoke(main, ["detect", str(clip), "-o", str(tmp_path / "whole"), *common])
    part = CliRunner().invoke(main, ["detect", str(clip), "-o", str(tmp_path / "part"), "--start", "1", "--end", "2",
                                     "--policy", "tiles", "--no-coco", "--no-visdrone", "-q"])
    assert whole.exit_code == 0 and part.exit_code == 0, part.output
    assert json.loads(part.stdout)["frames"] == 10
    full, cut = _mot(tmp_path / "whole" / "clip.mot.txt"), _mot(tmp_path / "part" / "clip.mot.txt")
    assert set(cut) <= set(range(11, 21)) and 11 in cut  # frames 10..19 of the video, numbered as in it
    # the part's first boxes are that frame's detections; the whole run has them too (its other
    # boxes are tracks carried from earlier frames): the detector saw the same frame
    assert len(cut[11]) >= 5 and set(cut[11]) <= set(full[11])
    assert not set(cut[11]) <= set(full[10]) and not set(cut[11]) <= set(full[12])
    cap = cv2.VideoCapture(str(tmp_path / "part" / "clip.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 10
    first = CliRunner().invoke(main, ["detect", str(clip), "-o", str(tmp_path / "first"), "--max-frames", "5", *common])
    assert json.loads(first.stdout)["frames"] == 5 and set(_mot(tmp_path / "first" / "clip.mot.txt")) <= set(range(1, 6))


def test_a_part_that_holds_no_frames_is_refused(tmp_path):
    clip = write_video(tmp_path / "a.mp4", frames=10)  # 1 s at 10 fps
    usage = CliRunner().invoke(main, ["detect", str(clip), "-o", str(tmp_path / "o"), "--start", "2", "--end", "1"])
    assert usage.exit_code == 2 and "--end 1 must come after --start 2" in usage.stderr
    late = CliRunner().invoke(main, ["detect", str(clip), "-o", str(tmp_path / "o"), "--start", "5", "-q"])
    assert late.exit_code == 1 and "starts at frame 50, but it has 10 frames" in late.stderr

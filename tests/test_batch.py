"""The batch runner's promises about the user's files, on real files and real processes:
never write over an input or a file scope did not write, unique names, skipping only what is
really done, all-or-nothing outputs on a full disk, signals, threads joined on every path."""

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from conftest import constant_model, records, write_video

from scopecli.batch import sweep_partials
from scopecli.cli import main
from scopecli.core import files
from scopecli.pipeline import prefetch

SUFFIXES = (".mot.txt", ".visdrone.txt", ".coco.json", ".mp4", ".summary.json")


def detect(args, detector, **kwargs):
    result = CliRunner().invoke(main, ["detect", *map(str, args), "--policy", "round-robin:4",
                                       "--detector", str(detector), "-q"], **kwargs)
    assert "Traceback" not in result.output, result.output
    return result



def scope_process(args, detector, **kwargs):
    """The real executable in its own process (signals, exit codes, stderr as a terminal sees it)."""
    return [sys.executable, "-m", "scopecli.cli", "detect", *map(str, args), "--detector", str(detector),
            *kwargs.get("extra", [])]


def test_an_output_that_would_replace_an_input_stops_the_batch_before_any_frame(tmp_path, detector, monkeypatch):
    clip = write_video(tmp_path / "flight.mp4", frames=4)
    before = clip.read_bytes()
    monkeypatch.chdir(tmp_path)
    result = detect(["flight.mp4", "-o", "."], detector)
    assert result.exit_code == 2
    assert result.stderr.count("\n") == 1 and "flight.mp4 would replace an input" in result.stderr
    assert clip.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["flight.mp4"]  # nothing written at all
    # without the video nothing collides: the box files go beside the input
    assert detect(["flight.mp4", "-o", ".", "--no-video"], detector).exit_code == 0
    assert clip.read_bytes() == before and (tmp_path / "flight.mot.txt").exists()


def test_files_scope_did_not_write_are_never_replaced(tmp_path, detector):
    (tmp_path / "day1").mkdir()
    clip = write_video(tmp_path / "day1" / "clip.mp4", frames=4)
    out = tmp_path / "out"
    out.mkdir()
    (out / "clip.mot.txt").write_text("my own notes\n")
    result = detect([clip, "-o", out], detector)
    assert result.exit_code == 0
    assert (out / "clip.mot.txt").read_text() == "my own notes\n"
    assert records(result)[0]["outputs"]["mot"] == str(out / "day1_clip.mot.txt")  # <parent>_<name>


def test_output_names_are_unique_in_a_batch_and_against_the_folder(tmp_path, detector):
    for folder in "abcd":
        (tmp_path / folder).mkdir()
    inputs = [write_video(tmp_path / "c" / "b_clip.mp4", 3), write_video(tmp_path / "a" / "clip.mp4", 3),
              write_video(tmp_path / "b" / "clip.mp4", 3)]
    out = tmp_path / "out"
    first = detect([*inputs, "-o", out, "--no-video"], detector)
    assert first.exit_code == 0
    summaries = {p.name: json.loads(p.read_text())["source"]["path"] for p in out.glob("*.summary.json")}
    assert len(summaries) == 3 and sorted(summaries.values()) == sorted(str(p.resolve()) for p in inputs)
    stamps = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}

    other = write_video(tmp_path / "d" / "clip.mp4", 3)  # another clip.mp4, a later run
    second = detect([other, "-o", out, "--no-video", "--skip-existing"], detector)
    (record,) = records(second)
    assert record["status"] == "ok"  # not "skipped": a different input is never already done
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir() if p.name in stamps} == stamps
    assert json.loads(Path(record["outputs"]["summary"]).read_text())["source"]["path"] == str(other.resolve())

    again = detect([*inputs, other, "-o", out, "--no-video", "--skip-existing"], detector)
    assert [r["status"] for r in records(again)] == ["skipped"] * 4  # the same names again


@pytest.mark.slow
def test_skip_existing_skips_only_what_is_done_with_the_same_settings(tmp_path, detector):
    clip = write_video(tmp_path / "a.mp4", frames=4)
    out = tmp_path / "out"

    def status(*extra, model=detector):
        result = detect([clip, "-o", out, "--skip-existing", *extra], model)
        return records(result)[0]["status"]

    assert status() == "ok"
    assert status() == "skipped"
    assert status("--conf", "0.3") == "ok"  # options changed: redone
    assert status("--conf", "0.3") == "skipped"
    (out / "a.mp4").unlink()
    assert status("--conf", "0.3") == "ok"  # a requested output was missing
    out_layout = np.zeros((1, 6, 84), np.float32)
    out_layout[0, :, 40] = [32, 32, 12, 8, 0.9, 0.1]
    retrained = constant_model(tmp_path / "det.onnx", {"output0": out_layout},  # same name and boxes, other bytes
                               metadata={"names": "{0: 'car', 1: 'truck'}", "version": "2"})
    assert status("--conf", "0.3", model=retrained) == "ok"  # another model (sha256)
    os.utime(clip, ns=(time.time_ns(), time.time_ns() + 10**9))
    assert status("--conf", "0.3", model=retrained) == "ok"  # the input changed
    summary = json.loads((out / "a.summary.json").read_text())
    summary["status"] = "partial"
    (out / "a.summary.json").write_text(json.dumps(summary))
    assert status("--conf", "0.3", model=retrained) == "ok"


def test_the_current_folder_as_an_image_sequence_is_named_after_the_folder(tmp_path, detector, monkeypatch):
    seq = tmp_path / "uav0001"
    seq.mkdir()
    for i in range(3):
        cv2.imwrite(str(seq / f"{i + 1:07d}.png"), np.full((240, 320, 3), 90, np.uint8))
    monkeypatch.chdir(seq)
    result = detect([".", "-o", tmp_path / "out"], detector)
    assert result.exit_code == 0, result.stderr
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted(f"uav0001{s}" for s in SUFFIXES)


def test_frames_too_wide_for_the_encoder_keep_the_box_files(tmp_path, detector):
    seq = tmp_path / "wide"
    seq.mkdir()
    for i in range(2):
        cv2.imwrite(str(seq / f"{i + 1:07d}.png"), np.full((200, 17000, 3), 90, np.uint8))
    result = CliRunner().invoke(main, ["detect", str(seq), "-o", str(tmp_path / "out"), "--policy", "round-robin",
                                       "--detector", str(detector), "--video-width", "0"])  # the frames' own size
    assert result.exit_code == 0, result.output
    assert "cannot take 17000x200 frames" in result.stderr and "writing no video" in result.stderr
    (record,) = records(result)
    assert "video" not in record["outputs"] and record["frames"] == 2
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted(f"wide{s}" for s in SUFFIXES if s != ".mp4")
    # by default the video is scaled to 1920 px wide, which the encoder takes
    result = CliRunner().invoke(main, ["detect", str(seq), "-o", str(tmp_path / "scaled"), "--policy", "round-robin",
                                       "--detector", str(detector)])
    (record,) = records(result)
    video = cv2.VideoCapture(record["outputs"]["video"])
    assert (video.get(cv2.CAP_PROP_FRAME_WIDTH), video.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (1920, 22)


@pytest.fixture
def small_disk(tmp_path):
    """A real 256 KiB file system (tmpfs) where root may mount one; else None."""
    mount = tmp_path / "disk"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mount)], capture_output=True)
    if done.returncode != 0:
        yield None
        return
    yield mount
    subprocess.run(["umount", "-l", str(mount)], capture_output=True)


class _FullDisk:
    """Stands in for the writers' `open` where no small file system can be mounted: the
    writes of all files together raise ENOSPC past `limit` bytes, as a full disk does."""

    def __init__(self, limit: int) -> None:
        self.limit, self.used = limit, 0

    def __call__(self, path, mode="r", *args, **kwargs):
        handle = open(path, mode, *args, **kwargs)
        if "w" not in mode:
            return handle
        disk, write = self, handle.write

        def limited(text):
            disk.used += len(text)
            if disk.used > disk.limit:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return write(text)

        handle.write = limited
        return handle


def test_a_full_disk_fails_one_input_cleanly_and_the_batch_goes_on(tmp_path, detector, small_disk, monkeypatch):
    big = write_video(tmp_path / "big.mp4", frames=80)  # its annotated video does not fit
    small = write_video(tmp_path / "small.mp4", frames=3, flat=True)
    out, extra = small_disk, []
    if out is None:  # no tmpfs here: the disk fills at a chosen byte instead
        out, extra = tmp_path / "out", ["--no-video"]
        out.mkdir()
        monkeypatch.setattr(files, "open", _FullDisk(20_000), raising=False)
        big = write_video(tmp_path / "big.mp4", frames=200)
    result = CliRunner().invoke(main, ["detect", str(big), str(small), "-o", str(out), "--policy", "tiles",
                                       "--detector", str(detector), "-q", *extra])
    assert "Traceback" not in result.output, result.output
    assert result.exit_code == 1
    failed, done = records(result)
    assert failed["status"] == "failed" and "No space left on device" in failed["error"] and failed["outputs"] == {}
    assert [line for line in result.stderr.splitlines() if "big" in line] == [f"scope: {failed['error']}"]
    names = sorted(p.name for p in out.iterdir())
    assert not [n for n in names if n.startswith("big") or n.startswith(".")]  # nothing of it, no partial files
    assert done["status"] == "ok" and all(Path(p).exists() for p in done["outputs"].values())


def test_partial_files_of_dead_processes_are_swept_and_live_ones_kept(tmp_path):
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    stale = tmp_path / f".a.mot.partial-{gone.pid}.txt"
    live = tmp_path / f".b.mot.partial-{os.getppid()}.txt"  # the process that runs these tests' parent
    for p in (stale, live):
        p.write_text("x")
    frames = tmp_path / f".a.partial-{gone.pid}"  # a --save-frames folder
    frames.mkdir()
    (frames / "0000001.jpg").write_bytes(b"x")
    assert sweep_partials(tmp_path) == 2
    assert not stale.exists() and not frames.exists() and live.exists()


def _wait_for(pattern_dir: Path, proc: subprocess.Popen, timeout: float = 60) -> None:
    end = time.time() + timeout
    while time.time() < end and proc.poll() is None:
        if pattern_dir.is_dir() and any(".partial-" in p.name for p in pattern_dir.iterdir()):
            return
        time.sleep(0.01)
    raise AssertionError("the run never started writing")


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_mid_run_exits_130_and_leaves_no_partial_files(tmp_path, detector, sig):
    clip = write_video(tmp_path / "long.mp4", frames=400, size=(640, 480))
    for delay in (0.0, 0.1, 0.4):  # the signal lands in different stages of different frames
        out = tmp_path / f"out{delay}"
        proc = subprocess.Popen(scope_process([clip, "-o", out, "-q", "--policy", "tiles"], detector),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        _wait_for(out, proc)
        time.sleep(delay)
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=60)
        assert proc.returncode == 130, stderr
        assert "interrupted" in stderr and "Traceback" not in stderr and stdout == ""
        assert list(out.iterdir()) == []


@pytest.mark.slow
def test_the_last_input_failing_on_its_first_frame_exits_1_not_abort(tmp_path, detector):
    """The decode thread was left running when the last input failed at once; at exit the
    process then aborted (exit 134, SIGABRT) in about half the runs."""
    good, tiny = write_video(tmp_path / "good.mp4", frames=3), write_video(tmp_path / "tiny.mp4", size=(48, 32))
    args = [good, tiny, "-o", tmp_path / "out", "-q", "--policy", "round-robin:4", "--grid", "2x3"]  # 2x3: tiles too small
    codes = [subprocess.run(scope_process(args, detector), capture_output=True).returncode for _ in range(4)]
    assert codes == [1] * 4


def test_prefetch_closes_the_source_and_ends_its_thread_however_the_consumer_stops():
    import threading

    closed = []

    def frames():
        try:
            for i in range(1000):
                yield np.full((4, 4), i)
        finally:
            closed.append(threading.current_thread().name)

    stream = prefetch(frames())
    assert next(stream)[0, 0] == 0
    stream.close()  # the consumer stops after one frame
    assert closed == ["scope-decode"]  # the source was closed by its own thread ...
    assert not [t for t in threading.enumerate() if t.name == "scope-decode"]  # ... which has ended


@pytest.mark.slow
def test_error_lines_never_share_a_line_with_the_progress_bar(tmp_path, detector):
    whole = write_video(tmp_path / "whole.avi", frames=60, fourcc="MJPG")
    cut = tmp_path / "cut.avi"
    cut.write_bytes(whole.read_bytes()[: whole.stat().st_size // 2])
    proc = subprocess.run(scope_process([cut, tmp_path / "missing.mp4", "-o", tmp_path / "out", "--policy", "tiles"],
                                        detector), capture_output=True, text=True)
    assert proc.returncode == 1
    shown = [line.rsplit("\r", 1)[-1] for line in proc.stderr.split("\n")]  # what a terminal keeps of each line
    messages = [line for line in shown if "scope:" in line]
    assert any("decoding stopped" in m for m in messages) and any("missing.mp4" in m for m in messages)
    assert all(m.startswith("scope: ") for m in messages), messages


def test_save_frames_writes_the_images_the_coco_file_names_unannotated(tmp_path, detector):
    from scopecli.sources.frames import VideoSource

    clip = write_video(tmp_path / "clip.mp4", frames=4)
    out = tmp_path / "out"
    args = [clip, "-o", out, "--save-frames", "--video-width", "0"]  # a video at the frames' size draws in place
    assert detect(args, detector).exit_code == 0
    coco = json.loads((out / "clip.coco.json").read_text())
    names = [image["file_name"] for image in coco["images"]]
    assert names == [f"clip/{i:07d}.jpg" for i in range(1, 5)]
    for name, frame in zip(names, VideoSource(clip)):
        saved = cv2.imread(str(out / name))
        assert cv2.PSNR(saved, frame) > 35  # the frame as decoded (JPEG 95), no boxes or badge on it
    # run again: scope's own folder is replaced; a folder of that name scope did not write is kept
    (out / "clip" / "0000001.jpg").write_bytes(b"old")
    assert detect(args, detector).exit_code == 0
    assert cv2.imread(str(out / "clip" / "0000001.jpg")) is not None
    other = tmp_path / "other"
    (other / "clip").mkdir(parents=True)
    (other / "clip" / "mine.txt").write_text("keep")
    result = detect([clip, "-o", other, "--save-frames"], detector)
    assert result.exit_code == 0 and (other / "clip" / "mine.txt").read_text() == "keep"
    renamed = f"{tmp_path.name}_clip"  # <parent>_<name>: the first free name
    assert json.loads((other / f"{renamed}.coco.json").read_text())["images"][0]["file_name"] == f"{renamed}/0000001.jpg"
    assert (other / renamed / "0000001.jpg").is_file()

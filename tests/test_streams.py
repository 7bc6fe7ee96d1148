"""Network streams and cameras, read from real local servers: an HTTP file server, one that
drops the connection midway, and an endless live MPEG-TS stream ended by Ctrl-C."""

from __future__ import annotations

import http.server
import json
import signal
import subprocess
import threading
import time
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from conftest import free_port, records

from scopecli.cli import main
from scopecli.data.synth import ProceduralScene, write_video
from scopecli.sources import frames as sources
from scopecli.sources.frames import expand_inputs, is_stream, source_name

pytestmark = pytest.mark.slow  # Ray, live streams and training runs: the full suite only


class Handler(http.server.SimpleHTTPRequestHandler):
    """Serves the test's folder; `/drop/NAME` sends half of NAME on the first request and
    then closes the connection (a lost link), the whole file after; `/live.ts` loops a
    transport stream without end or length, as a live feed does."""

    requests: dict[str, int] = {}

    def log_message(self, *args: object) -> None:
        pass

    def do_GET(self) -> None:
        root = Path(self.directory)
        if self.path.startswith("/drop/"):
            data = (root / self.path[6:]).read_bytes()
            Handler.requests[self.path] = Handler.requests.get(self.path, 0) + 1
            first = Handler.requests[self.path] == 1
            self.send_response(200)
            self.send_header("Content-Type", "video/mp4")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data[: len(data) // 2] if first else data)
            if first:
                self.close_connection = True
            return
        if self.path == "/live.ts":
            data = (root / "live.ts").read_bytes()
            self.send_response(200)
            self.send_header("Content-Type", "video/mp2t")
            self.end_headers()
            try:
                while True:
                    for k in range(0, len(data), 188 * 64):
                        self.wfile.write(data[k:k + 188 * 64])
                        time.sleep(0.01)
            except (BrokenPipeError, ConnectionResetError):
                return
        super().do_GET()


@pytest.fixture()
def server(tmp_path):
    root = tmp_path / "served"
    root.mkdir()
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), lambda *a: Handler(*a, directory=str(root)))
    httpd.daemon_threads = True
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    yield root, f"http://127.0.0.1:{httpd.server_address[1]}"
    httpd.shutdown()
    httpd.server_close()


def clip(path: Path, frames: int = 30) -> Path:
    """A real H.264 clip of moving vehicles, as `scope synth` writes them."""
    write_video(str(path), ProceduralScene(320, 240, 6, seed=2, size_range=(20, 30)), frames, fps=10)
    return path


def detect(args, detector, quiet=True):
    args = [str(a) for a in args] + (["-q"] if quiet else [])
    return CliRunner().invoke(main, ["detect", *args, "--policy", "round-robin:4", "--detector", str(detector)])



def test_a_video_served_over_http_gives_the_files_the_local_file_gives(server, tmp_path, detector):
    root, url = server
    clip(root / "flight.mp4")
    assert detect([root / "flight.mp4", "-o", tmp_path / "local"], detector).exit_code == 0
    result = detect([f"{url}/flight.mp4?token=a1", "-o", tmp_path / "http"], detector)
    assert result.exit_code == 0, result.output
    (record,) = records(result)
    assert record["status"] == "ok" and record["source"] == {"path": f"{url}/flight.mp4?token=a1"}
    for suffix in (".mot.txt", ".visdrone.txt", ".coco.json"):
        assert (tmp_path / "http" / f"flight{suffix}").read_bytes() == (tmp_path / "local" / f"flight{suffix}").read_bytes()
    assert cv2.VideoCapture(str(tmp_path / "http" / "flight.mp4")).get(cv2.CAP_PROP_FRAME_COUNT) == 30


def test_credentials_in_a_url_are_never_written_or_logged(server, tmp_path, detector):
    root, url = server
    clip(root / "flight.mp4", frames=6)
    secret = url.replace("http://", "http://pilot:s3cret@")
    result = detect([f"{secret}/flight.mp4", f"{secret}/missing.mp4", "-o", tmp_path / "o"], detector, quiet=False)
    assert result.exit_code == 1  # the missing one failed, alone
    ok, failed = records(result)
    assert ok["status"] == "ok" and ok["input"] == url.replace("http://", "http://***@") + "/flight.mp4"
    assert failed["status"] == "failed" and "***@" in failed["error"]
    written = result.output + "".join(p.read_text() for p in (tmp_path / "o").glob("*.json"))
    assert "s3cret" not in written and "pilot" not in written and "***@" in written


def test_a_dropped_connection_is_reconnected_and_resumes_at_the_frame_it_lost(server, tmp_path, detector, monkeypatch):
    root, url = server
    clip(root / "flight.mp4")
    assert detect([root / "flight.mp4", "-o", tmp_path / "local"], detector).exit_code == 0
    monkeypatch.setattr(sources, "RECONNECT_WAIT", 0.05)
    Handler.requests.clear()
    result = detect([f"{url}/drop/flight.mp4", "-o", tmp_path / "http", "--reconnect", "2"], detector, quiet=False)
    assert result.exit_code == 0, result.output
    assert "flight.mp4: lost at frame" in result.stderr and "reconnecting in 0.05 s (1 of 2)" in result.stderr
    assert records(result)[0]["frames"] == 30
    local = (tmp_path / "local" / "flight.mot.txt").read_bytes()
    assert (tmp_path / "http" / "flight.mot.txt").read_bytes() == local


def test_without_reconnects_a_dropped_connection_keeps_the_frames_done_as_partial(server, tmp_path, detector):
    root, url = server
    clip(root / "flight.mp4")
    Handler.requests.clear()
    result = detect([f"{url}/drop/flight.mp4", "-o", tmp_path / "http", "--reconnect", "0"], detector)
    assert result.exit_code == 1
    (record,) = records(result)
    assert record["status"] == "partial" and 0 < record["frames"] < 30
    assert f"decoding stopped at frame {record['frames']} of 30 (connection lost" in record["error"]
    summary = json.loads((tmp_path / "http" / "flight.summary.json").read_text())
    assert summary["status"] == "partial"


def test_an_unreachable_stream_fails_alone_in_one_line(tmp_path, detector):
    port = free_port()  # nothing listens there
    good = clip(tmp_path / "good.mp4", 6)
    result = detect([f"http://127.0.0.1:{port}/x.mp4", good, "-o", tmp_path / "out"], detector)
    assert result.exit_code == 1
    bad, ok = records(result)
    assert bad["status"] == "failed" and ok["status"] == "ok"
    assert bad["error"].startswith(f"http://127.0.0.1:{port}/x.mp4: not a readable stream (cannot connect: ")
    assert "\n" not in bad["error"]
    assert sorted(p.name for p in (tmp_path / "out").iterdir())[0].startswith("good.")


def test_a_live_stream_runs_until_ctrl_c_and_keeps_its_outputs(server, tmp_path, detector):
    root, url = server
    with av.open(str(root / "live.ts"), "w", format="mpegts") as out:  # 4 s of 10 fps, looped by the server
        stream = out.add_stream("libx264", rate=Fraction(10), options={"preset": "ultrafast", "g": "10"})
        stream.width, stream.height, stream.pix_fmt = 320, 240, "yuv420p"
        for frame in ProceduralScene(320, 240, 6, seed=2, size_range=(20, 30)).frames(40):
            out.mux(stream.encode(av.VideoFrame.from_ndarray(frame.image, format="bgr24")))
        out.mux(stream.encode(None))
    out_dir = tmp_path / "out"
    run = subprocess.Popen(["scope", "detect", f"{url}/live.ts", "-o", str(out_dir), "--policy", "round-robin:4",
                            "--detector", str(detector), "-q"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    # the box rows reach their temporary file every 2 s while the stream runs
    while not any(p.stat().st_size for p in out_dir.glob(".live.mot.partial-*")) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert time.monotonic() < deadline, "no box rows reached the disk while the stream ran"
    run.send_signal(signal.SIGINT)
    stdout, stderr = run.communicate(timeout=60)
    assert run.returncode == 130, stderr
    assert "outputs were kept" in stderr and "removed" not in stderr  # what it says is what it did
    (record,) = [json.loads(line) for line in stdout.splitlines()]
    assert record["status"] == "ok" and record["ended"] == "interrupted" and record["frames"] > 10
    rows = np.loadtxt(out_dir / "live.mot.txt", delimiter=",", ndmin=2)
    assert rows[:, 0].max() <= record["frames"] and len(rows)
    video = cv2.VideoCapture(str(out_dir / "live.mp4"))
    assert video.get(cv2.CAP_PROP_FRAME_COUNT) == record["frames"]
    assert not list(out_dir.glob(".*"))  # committed: no temporary file left


def test_a_live_rtsp_stream_is_read_as_it_comes(tmp_path, detector):
    rtsp = pytest.importorskip("rtsp", reason="the RTSP test server (rtsp-rs, in the test extra) is not installed")
    port = free_port()  # nothing listens there
    server = rtsp.Server(f"127.0.0.1:{port}")
    server.start()
    encoder = av.CodecContext.create("libx264", "w")
    encoder.width, encoder.height, encoder.pix_fmt = 320, 240, "yuv420p"
    encoder.framerate, encoder.time_base = Fraction(10), Fraction(1, 10)
    encoder.options = {"preset": "ultrafast", "tune": "zerolatency", "x264-params": "repeat-headers=1:keyint=10"}
    images = [f.image for f in ProceduralScene(320, 240, 6, seed=2, size_range=(20, 30)).frames(20)]
    stop = threading.Event()

    def camera() -> None:  # a drone's feed: 10 frames a second, as they are shot
        for i in range(10_000):
            if stop.is_set():
                return
            frame = av.VideoFrame.from_ndarray(images[i % len(images)], format="bgr24").reformat(format="yuv420p")
            frame.pts = i
            for packet in encoder.encode(frame):
                server.send_frame(bytes(packet), 9000)  # 90 kHz ticks per frame
            time.sleep(0.1)

    threading.Thread(target=camera, daemon=True).start()
    try:
        result = detect([f"rtsp://127.0.0.1:{port}/stream", "-o", tmp_path / "out", "--max-frames", "15"], detector)
    finally:
        stop.set()
        server.stop()
    assert result.exit_code == 0, result.output
    (record,) = records(result)
    assert record["status"] == "ok" and record["frames"] == 15 and "ended" not in record
    rows = np.loadtxt(tmp_path / "out" / "stream.mot.txt", delimiter=",", ndmin=2)
    assert set(rows[:, 0].astype(int)) <= set(range(1, 16)) and rows[:, 0].max() > 10


def test_a_camera_that_is_not_there_is_one_line(tmp_path, detector):
    result = detect(["--camera", "7", "-o", tmp_path / "out"], detector)
    assert result.exit_code == 1
    (record,) = records(result)
    assert record["input"] == "camera:7" and record["status"] == "failed"
    assert record["error"] == "camera:7: cannot open camera 7 (no such device, or it is in use)"


def test_stream_inputs_are_told_from_paths_and_named_after_their_last_part():
    assert is_stream("rtsp://user:pw@192.168.1.10:8554/live") and is_stream("camera:0") and is_stream("HTTP://a/b.mp4")
    assert not is_stream("flight.mp4") and not is_stream("C:/footage/flight.mp4") and not is_stream("camera:x")
    assert not is_stream("ftp2://x/y")
    assert source_name("rtsp://user:pw@192.168.1.10:8554/live") == "live"
    assert source_name("http://host/path/flight.mp4?token=a/b") == "flight"
    assert source_name("rtsp://10.0.0.1:554") == "10.0.0.1_554"
    assert source_name("udp://@:1234") == "1234"
    assert source_name("camera:2") == "camera2"
    assert expand_inputs(["http://host/clip.mp4?x=[1]"]) == ["http://host/clip.mp4?x=[1]"]  # no glob on a URL

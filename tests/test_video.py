"""The mp4 encoder (PyAV) read back by OpenCV and by scope's own source, and the video source."""

from __future__ import annotations

import json

import av
import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from conftest import write_video

from scopecli.cli import main
from scopecli.core.errors import DecodeError, ScopeError
from scopecli.sources.frames import VideoSource
from scopecli.writers.encoder import CODECS, Encoding, Mp4Encoder, VideoEncoderError


def frames(n: int = 12, size=(320, 240)) -> list[np.ndarray]:
    """Smooth moving content, as video is: a blurred noise field panning right."""
    rng = np.random.default_rng(1)
    field = cv2.GaussianBlur(rng.integers(0, 255, (size[1], size[0] + 4 * n, 3), dtype=np.uint8), (0, 0), 3)
    return [np.ascontiguousarray(field[:, 4 * i:4 * i + size[0]]) for i in range(n)]


def encode(path, images, encoding=Encoding(), fps=10.0):
    encoder = Mp4Encoder(path, fps, images[0].shape[1], images[0].shape[0], encoding)
    for image in images:
        encoder.write(image)
    encoder.close()
    return path


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    return cv2.PSNR(a, b)


@pytest.mark.parametrize("codec, tag", [("h264", "avc1"), ("av1", "av01"), ("mpeg4", "mp4v")])
def test_each_codec_writes_an_mp4_opencv_reads_back_frame_for_frame(tmp_path, codec, tag):
    images = frames()
    path = encode(tmp_path / f"{codec}.mp4", images, Encoding(codec))
    cap = cv2.VideoCapture(str(path))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 12 and cap.get(cv2.CAP_PROP_FPS) == pytest.approx(10)
    decoded = [cap.read()[1] for _ in range(12)]
    assert not cap.read()[0]
    assert min(psnr(a, b) for a, b in zip(images, decoded)) > 30  # each frame is its own, in order
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        assert stream.codec_tag == tag and stream.codec_context.pix_fmt == "yuv420p" and stream.frames == 12
    head = path.read_bytes()[:4096]
    assert 0 < head.find(b"moov") < 100  # +faststart: the index leads, so a browser plays it as it loads


@pytest.mark.parametrize("codec", list(CODECS))
def test_colours_survive_the_encoder_in_the_right_planes(tmp_path, codec):
    # saturated patches: swapped chroma planes (YV12 for I420) or a wrong matrix shows at once
    colours = [(0, 0, 255), (0, 255, 0), (255, 0, 0), (0, 255, 255), (255, 0, 255), (128, 128, 128)]
    image = np.zeros((96, 64 * len(colours), 3), np.uint8)
    for i, bgr in enumerate(colours):
        image[:, 64 * i:64 * (i + 1)] = bgr
    back = next(iter(VideoSource(encode(tmp_path / f"{codec}.mp4", [image] * 3, Encoding(codec)))))
    for i, bgr in enumerate(colours):
        seen = back[16:80, 64 * i + 16:64 * i + 48].reshape(-1, 3).mean(0)
        assert np.abs(seen - bgr).max() < 8, (bgr, seen)


def test_h264_quality_and_speed_settings_trade_size_as_documented(tmp_path):
    images = frames(20)
    size = {}
    for name, encoding in {"crf18": Encoding(crf=18), "crf23": Encoding(), "crf35": Encoding(crf=35),
                           "medium": Encoding(preset="medium"), "ratecap": Encoding(bitrate=50_000)}.items():
        size[name] = encode(tmp_path / f"{name}.mp4", images, encoding).stat().st_size
    assert size["crf18"] > size["crf23"] > size["crf35"]
    assert size["medium"] < size["crf23"]  # same quality, a slower preset: smaller
    assert 0.5 < size["ratecap"] / (50_000 * 2 / 8) < 1.5  # 50 kbit/s for these 2 s: 12.5 kB (measured 13.3)
    assert size["ratecap"] < 0.7 * size["crf23"]
    quality = {}
    for name in ("crf18", "crf35"):
        cap = cv2.VideoCapture(str(tmp_path / f"{name}.mp4"))
        quality[name] = np.mean([psnr(image, cap.read()[1]) for image in images])
    assert quality["crf18"] > quality["crf35"] + 3


def test_encoders_refuse_frames_they_cannot_take_with_one_line_and_no_file(tmp_path):
    for codec, width in (("h264", 16386), ("mpeg4", 8200)):
        side = CODECS[codec].max_side
        with pytest.raises(VideoEncoderError, match=rf"^the {codec} encoder cannot take {width}x64 frames "
                                                    rf"\(it takes even sides up to {side} px\)$"):
            Mp4Encoder(tmp_path / "wide.mp4", 10, width, 64, Encoding(codec))
    with pytest.raises(VideoEncoderError, match=r"cannot take 321x240 frames"):
        Mp4Encoder(tmp_path / "odd.mp4", 10, 321, 240)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("encoding, message", [
    (dict(codec="h265"), "--codec h265: not one of h264, av1, mpeg4"),
    (dict(crf=52), "--crf 52: h264 takes 0 to 51"),
    (dict(codec="mpeg4", crf=1), "--crf 1: mpeg4 takes 2 to 31"),
    (dict(preset="fastest"), "--preset fastest: h264 takes ultrafast, superfast"),
    (dict(codec="av1", preset="ultrafast"), "--preset ultrafast: av1 takes 13, 12"),
    (dict(codec="mpeg4", preset="slow"), "--preset slow: mpeg4 takes no preset"),
])
def test_bad_encoder_settings_are_one_line_each(encoding, message):
    with pytest.raises(ScopeError, match="^" + message.replace("(", r"\(")):
        Encoding(**encoding)


def test_encoder_options_are_what_ffmpeg_is_given():
    assert Encoding().options() == {"preset": "ultrafast", "crf": "23"}
    assert Encoding("av1", crf=40, preset="8").options() == {"preset": "8", "crf": "40"}
    assert Encoding("mpeg4").options() == {"qmin": "4", "qmax": "4"}
    assert Encoding(bitrate=2_800_000).options() == {"preset": "ultrafast", "b": "2800000"}


def test_detect_writes_the_codec_asked_for_and_refuses_bad_settings(tmp_path, detector):
    clip = write_video(tmp_path / "a.mp4", frames=6)
    runner = CliRunner()
    base = ["detect", str(clip), "--detector", str(detector), "--policy", "full-frame", "-q"]
    result = runner.invoke(main, [*base, "-o", str(tmp_path / "av1"), "--codec", "av1", "--crf", "45"])
    assert result.exit_code == 0, result.output
    with av.open(str(tmp_path / "av1" / "a.mp4")) as container:
        assert container.streams.video[0].codec_context.name in ("libdav1d", "libaom-av1", "av1")
        assert container.streams.video[0].frames == 6
    record = json.loads(result.stdout.splitlines()[-1])
    assert record["settings"]["codec"] == "av1" and record["settings"]["crf"] == 45
    bad = runner.invoke(main, [*base, "-o", str(tmp_path / "bad"), "--preset", "fastest"])
    assert bad.exit_code == 2 and "--preset fastest: h264 takes ultrafast" in bad.stderr
    assert not (tmp_path / "bad").exists() or not list((tmp_path / "bad").iterdir())


def test_synth_writes_h264_and_its_bitrate_caps_the_file(tmp_path):
    runner = CliRunner()
    for name, extra in (("free", []), ("capped", ["--bitrate", "200"])):
        result = runner.invoke(main, ["synth", str(tmp_path), "--name", name, "--frames", "20", "--size", "640x360",
                                      "--objects", "10", *extra])
        assert result.exit_code == 0, result.output
    with av.open(str(tmp_path / "free.mp4")) as container:
        assert container.streams.video[0].codec_context.name == "h264"
    assert (tmp_path / "capped.mp4").stat().st_size < 0.6 * (tmp_path / "free.mp4").stat().st_size


def test_the_source_decodes_what_opencv_decodes_pixel_for_pixel(tmp_path):
    path = encode(tmp_path / "a.mp4", frames(10))
    source = VideoSource(path)
    assert (source.width, source.height, source.fps, source.count) == (320, 240, 10.0, 10)
    cap = cv2.VideoCapture(str(path))
    ours = list(source)
    assert len(ours) == 10 and all(np.array_equal(a, cap.read()[1]) for a in ours)
    part = list(VideoSource(path).part(3, 6))  # frame-exact parts: frames 3, 4 and 5
    assert len(part) == 3 and all(np.array_equal(a, b) for a, b in zip(part, ours[3:6]))


def turned(path, images, degrees: int):
    """An h264 mp4 of `images` whose display matrix tells players to turn it `degrees`
    counter-clockwise, as a phone or gimbal camera held on its side records."""
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=10, options={"crf": "10"})
        stream.width, stream.height, stream.pix_fmt = images[0].shape[1], images[0].shape[0], "yuv420p"
        if not hasattr(stream, "set_display_rotation"):
            pytest.skip(f"PyAV {av.__version__} cannot write a display matrix (Stream.set_display_rotation)")
        stream.set_display_rotation(degrees)
        for image in images:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(image, format="bgr24")))
        container.mux(stream.encode())
    return path


@pytest.mark.parametrize("degrees, turn", [(90, cv2.ROTATE_90_COUNTERCLOCKWISE), (180, cv2.ROTATE_180),
                                           (270, cv2.ROTATE_90_CLOCKWISE)])
def test_a_video_with_a_display_rotation_is_read_turned_as_players_show_it(tmp_path, degrees, turn):
    images = frames(8)
    path = turned(tmp_path / "side.mp4", images, degrees)
    source = VideoSource(path)
    assert source.rotation == degrees
    assert (source.width, source.height) == ((240, 320) if degrees != 180 else (320, 240))
    ours = list(source)
    cap = cv2.VideoCapture(str(path))  # OpenCV turns frames by the display matrix too (CAP_PROP_ORIENTATION_AUTO)
    assert len(ours) == 8 and all(np.array_equal(a, cap.read()[1]) for a in ours)
    assert all(a.shape == (source.height, source.width, 3) for a in ours)
    assert min(psnr(a, cv2.rotate(b, turn)) for a, b in zip(ours, images)) > 35
    part = list(VideoSource(path).part(2, 4))
    assert all(np.array_equal(a, b) for a, b in zip(part, ours[2:4], strict=True))
    assert VideoSource(encode(tmp_path / "upright.mp4", images)).rotation == 0


def test_detect_writes_a_turned_video_upright_and_records_the_turn(tmp_path, detector):
    path = turned(tmp_path / "side.mp4", frames(6), 90)
    result = CliRunner().invoke(main, ["detect", str(path), "--detector", str(detector), "--policy", "full-frame",
                                       "-o", str(tmp_path / "out"), "-q"])
    assert result.exit_code == 0, result.output
    record = json.loads(result.stdout.splitlines()[-1])
    assert record["rotation"] == 90
    with av.open(str(tmp_path / "out" / "side.mp4")) as container:
        video = container.streams.video[0]
        assert (video.codec_context.width, video.codec_context.height, video.frames) == (240, 320, 6)
        assert next(container.decode(video)).rotation == 0  # written upright: no player turns it again
    coco = json.loads((tmp_path / "out" / "side.coco.json").read_text())
    assert coco["images"][0]["width"] == 240 and coco["images"][0]["height"] == 320


def test_a_cut_mp4_keeps_its_frames_and_says_where_decoding_stopped(tmp_path):
    path = encode(tmp_path / "whole.mp4", frames(30), Encoding(crf=10))
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size * 2 // 3])  # the index leads: the head still opens
    source = VideoSource(cut)
    got = []
    with pytest.raises(DecodeError, match=r"cut.mp4: decoding stopped at frame \d+ of 30 \(truncated or corrupt\)"):
        for image in source:
            got.append(image)
    assert 5 < len(got) < 30

"""The mp4 encoder every video `scope` writes goes through (annotated videos, `scope synth`).

PyAV's FFmpeg carries libx264 and SVT-AV1, so the default is H.264 in yuv420p with the index at
the front of the file (`+faststart`): the mp4 plays in browsers and web viewers as it loads.
OpenCV's FFmpeg has no H.264 encoder; its MPEG-4 part 2 stays available as `mpeg4` for old
players. Preset ultrafast encodes 1080p about as fast as MPEG-4 part 2 with files a fifth
smaller (`benchmarks/bench_video.py`); slower presets trade speed for size.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np

from scopecli.core.errors import ScopeError

os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole configuration to stderr otherwise

X264_PRESETS = ("ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow", "slower", "veryslow")


@dataclass(frozen=True)
class Codec:
    encoder: str  # FFmpeg's encoder
    quality: tuple[str, int, int, int]  # the encoder option --crf sets: name, lowest, highest, default
    presets: tuple[str, ...]  # what --preset takes, fastest first; empty: no presets
    preset: str | None  # the default preset
    max_side: int  # the widest frame the encoder takes


CODECS: dict[str, Codec] = {
    "h264": Codec("libx264", ("crf", 0, 51, 23), X264_PRESETS, "ultrafast", 16384),
    "av1": Codec("libsvtav1", ("crf", 1, 63, 35), tuple(str(p) for p in range(13, -1, -1)), "10", 16384),
    # MPEG-4 part 2 has no constant-quality mode: --crf is its fixed quantiser
    "mpeg4": Codec("mpeg4", ("q", 2, 31, 4), (), None, 8191),
}


class VideoEncoderError(ScopeError):
    """The encoder refused these frames (their size): a property of the input, not the disk."""


@dataclass(frozen=True)
class Encoding:
    """How to encode: codec, quality (--crf, lower is better), speed (--preset), or an average
    bit rate in bit/s in place of constant quality."""

    codec: str = "h264"
    crf: int | None = None
    preset: str | None = None
    bitrate: int | None = None

    def __post_init__(self) -> None:
        if self.codec not in CODECS:
            raise ScopeError(f"--codec {self.codec}: not one of {', '.join(CODECS)}")
        codec = CODECS[self.codec]
        _, low, high, _ = codec.quality
        if self.crf is not None and not low <= self.crf <= high:
            raise ScopeError(f"--crf {self.crf}: {self.codec} takes {low} to {high}")
        if self.preset is not None and self.preset not in codec.presets:
            takes = ", ".join(codec.presets) if codec.presets else "no preset"
            raise ScopeError(f"--preset {self.preset}: {self.codec} takes {takes}")

    def options(self) -> dict[str, str]:
        """The encoder's options."""
        codec = CODECS[self.codec]
        name, _, _, default = codec.quality
        options = {"preset": self.preset or codec.preset} if codec.presets else {}
        if self.bitrate:
            options["b"] = str(int(self.bitrate))
        elif name == "q":  # a fixed quantiser: its lowest and highest bound, the same
            options["qmin"] = options["qmax"] = str(self.crf or default)
        else:
            options[name] = str(self.crf if self.crf is not None else default)
        return options


class Mp4Encoder:
    """BGR frames in, an mp4 out. Write errors (a full disk) raise `OSError` from `write` or
    `close`, as FFmpeg reports them."""

    def __init__(self, path: Path, fps: float, width: int, height: int, encoding: Encoding = Encoding(),
                 threads: int = 0) -> None:
        """`threads`: the encoder's own threads (0: FFmpeg's choice, about one per core)."""
        codec = CODECS[encoding.codec]
        if max(width, height) > codec.max_side or width % 2 or height % 2:
            raise VideoEncoderError(f"the {encoding.codec} encoder cannot take {width}x{height} frames "
                                    f"(it takes even sides up to {codec.max_side} px)")
        self.path = path
        self.container = av.open(str(path), "w", format="mp4", options={"movflags": "+faststart"})
        try:
            self.stream = self.container.add_stream(codec.encoder, rate=Fraction(fps).limit_denominator(1001),
                                                    options=encoding.options())
            self.stream.width, self.stream.height, self.stream.pix_fmt = width, height, "yuv420p"
            self.stream.codec_context.thread_count = threads
            self.stream.codec_context.open()  # refusals surface here, not at the first frame
        except av.error.FFmpegError as exc:
            self.container.close()
            path.unlink(missing_ok=True)
            raise VideoEncoderError(f"the {encoding.codec} encoder cannot take {width}x{height} frames ({exc})") from None
        except BaseException:
            self.container.close()
            path.unlink(missing_ok=True)
            raise

    def write(self, image: np.ndarray) -> None:
        # BGR to yuv420p by OpenCV, not by FFmpeg, whose swscale has no fast path from bgr24:
        # a 1080p frame took 25 ms of CPU to encode with its conversion, 20 with OpenCV's, which
        # uses the same BT.601 studio-range matrix (within one level). I420's planes are
        # yuv420p's: Y, then U, then V. The frame wraps the array, no copy; FFmpeg keeps a
        # reference to it as long as it needs one.
        yuv = cv2.cvtColor(image, cv2.COLOR_BGR2YUV_I420)
        self.container.mux(self.stream.encode(av.VideoFrame.from_numpy_buffer(yuv, format="yuv420p")))

    def close(self) -> None:
        """Flush the frames the encoder holds and write the index."""
        try:
            self.container.mux(self.stream.encode(None))
        finally:
            self.container.close()

    def abort(self) -> None:
        try:
            self.container.close()
        except (av.error.FFmpegError, OSError):
            pass  # the file goes anyway
        self.path.unlink(missing_ok=True)


def concat_mp4(parts: list[Path], path: Path) -> int:
    """Join mp4 files of one encoding (segments encoded apart, each from a key frame) into one,
    packets copied, not re-encoded; the frame count."""
    with av.open(str(parts[0])) as first:
        template = first.streams.video[0]
        out = av.open(str(path), "w", format="mp4", options={"movflags": "+faststart"})
        stream = out.add_stream_from_template(template)
    frames, offset = 0, 0
    try:
        for part in parts:
            with av.open(str(part)) as source:
                video = source.streams.video[0]
                end = offset
                for packet in source.demux(video):
                    if packet.dts is None:  # the flush packet at the end
                        continue
                    packet.pts, packet.dts = packet.pts + offset, packet.dts + offset
                    end = max(end, packet.pts + packet.duration)
                    packet.stream = stream
                    out.mux(packet)
                    frames += 1
                offset = end
    finally:
        out.close()
    return frames

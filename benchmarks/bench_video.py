"""Video encoding and decoding on `scope synth` frames at 1080p and 4K: what the annotated
video and the frame source cost through each encoder and reader.

    python benchmarks/bench_video.py [--frames 120] [--repeats 3]

Prints, per size and encoder, frames per second, file size (MB per minute at 30 fps) and
quality (PSNR of the decoded frames against the rendered ones, dB), and the decode speed of
OpenCV's reader and of scope's (`VideoSource`, PyAV) on that file (median of `--repeats`
decodes, the two readers taking turns). The encoders: OpenCV's own writer (MPEG-4 part 2 at
its default rate), `Mp4Encoder` with FFmpeg's BGR-to-yuv420p conversion in place of OpenCV's,
then scope's own `Mp4Encoder` settings. Each runs alone, so these are upper
bounds for the writer thread and the decode thread.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import av
import cv2
import numpy as np

from scopecli.data.synth import ProceduralScene
from scopecli.sources.frames import VideoSource
from scopecli.writers.encoder import Encoding, Mp4Encoder

ENCODINGS = {
    "mpeg4 (q 4)": Encoding("mpeg4"),
    "h264 ultrafast (default)": Encoding(),
    "h264 superfast": Encoding(preset="superfast"),
    "h264 veryfast": Encoding(preset="veryfast"),
    "h264 medium": Encoding(preset="medium"),
    "av1 preset 10": Encoding("av1"),
}


class SwscaleEncoder(Mp4Encoder):
    """The encoder as it was: BGR frames handed to FFmpeg, which converts them (swscale)."""

    def write(self, image: np.ndarray) -> None:
        self.container.mux(self.stream.encode(av.VideoFrame.from_ndarray(image, format="bgr24")))


def frames_of(width: int, height: int, count: int) -> list[np.ndarray]:
    scene = ProceduralScene(width, height, 100 if width < 3000 else 200, seed=1, roads=True, frames_hint=count)
    return [image for image, _ in scene.frames(count)]


def encode_opencv(path: Path, frames: list[np.ndarray], fps: float) -> float:
    h, w = frames[0].shape[:2]
    start = time.perf_counter()
    writer = cv2.VideoWriter(str(path), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for f in frames:
        writer.write(f)
    writer.release()
    return time.perf_counter() - start


def encode_scope(path: Path, frames: list[np.ndarray], fps: float, encoding: Encoding,
                 kind: type[Mp4Encoder] = Mp4Encoder) -> float:
    h, w = frames[0].shape[:2]
    start = time.perf_counter()
    encoder = kind(path, fps, w, h, encoding)
    for f in frames:
        encoder.write(f)
    encoder.close()
    return time.perf_counter() - start


def decode_opencv(path: Path) -> tuple[float, int]:
    start, n = time.perf_counter(), 0
    cap = cv2.VideoCapture(str(path))
    while cap.read()[0]:
        n += 1
    cap.release()
    return time.perf_counter() - start, n


def decode_scope(path: Path) -> tuple[float, int]:
    start = time.perf_counter()
    n = sum(1 for _ in VideoSource(path))
    return time.perf_counter() - start, n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--repeats", type=int, default=3, help="decodes of each file per reader (median)")
    args = parser.parse_args()
    print("| size | encoder | encode fps | MB per minute | PSNR dB | OpenCV decode fps | scope (PyAV) decode fps |")
    print("|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for w, h in ((1920, 1080), (3840, 2160)):
            frames = frames_of(w, h, args.frames)
            runs = [("OpenCV VideoWriter, mp4v", lambda p, frames=frames: encode_opencv(p, frames, 30.0)),
                    ("h264 ultrafast, FFmpeg's conversion from BGR",
                     lambda p, frames=frames: encode_scope(p, frames, 30.0, Encoding(), SwscaleEncoder))]
            runs += [(name, lambda p, e=e, frames=frames: encode_scope(p, frames, 30.0, e)) for name, e in ENCODINGS.items()]
            for k, (name, encode) in enumerate(runs):
                path = Path(tmp) / f"{w}-{k}.mp4"
                seconds = encode(path)
                mb_per_minute = path.stat().st_size / 1e6 * 30 * 60 / len(frames)
                decodes = [(decode_opencv(path), decode_scope(path)) for _ in range(args.repeats)]  # interleaved
                cv_s, av_s = (float(np.median([d[k][0] for d in decodes])) for k in (0, 1))
                cv_n, av_n = decodes[0][0][1], decodes[0][1][1]
                assert cv_n == av_n == len(frames), (name, cv_n, av_n)
                quality = np.mean([cv2.PSNR(a, b) for a, b in zip(frames, VideoSource(path))])
                print(f"| {w}x{h} | {name} | {len(frames) / seconds:.0f} | {mb_per_minute:.0f} | {quality:.1f} | "
                      f"{cv_n / cv_s:.0f} | {av_n / av_s:.0f} |", flush=True)


if __name__ == "__main__":
    main()

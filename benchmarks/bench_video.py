"""Video encoding and decoding, OpenCV against PyAV, on `scope synth` frames at 1080p and 4K:
what the annotated video and the frame source would cost through each.

    pip install av && python benchmarks/bench_video.py [--frames 120]

Prints, per size, frames per second and file size of each encoder (OpenCV's MPEG-4 part 2,
what scope writes today; PyAV's libx264 at three presets, yuv420p, CRF 23) and the decode
speed of each reader on the H.264 and MPEG-4 files. One thread each side of the pipeline
runs these on 2 cores, so these are upper bounds for the writer thread and the decode thread.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from scopecli.data.synth import ProceduralScene
from scopecli.writers.video import mp4_encoder


def frames_of(width: int, height: int, count: int) -> list[np.ndarray]:
    scene = ProceduralScene(width, height, 100 if width < 3000 else 200, seed=1, roads=True, frames_hint=count)
    return [image for image, _ in scene.frames(count)]


def encode_opencv(path: Path, frames: list[np.ndarray], fps: float) -> float:
    h, w = frames[0].shape[:2]
    start = time.perf_counter()
    writer = mp4_encoder(path, fps, w, h)
    for f in frames:
        writer.write(f)
    writer.release()
    return time.perf_counter() - start


def encode_pyav(path: Path, frames: list[np.ndarray], fps: float, preset: str, codec: str = "libx264") -> float:
    import av

    h, w = frames[0].shape[:2]
    start = time.perf_counter()
    with av.open(str(path), "w", options={"movflags": "+faststart"}) as out:
        stream = out.add_stream(codec, rate=int(round(fps)))
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        stream.options = {"preset": preset, "crf": "23"} if codec == "libx264" else {"preset": preset}
        for f in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(f, format="bgr24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    return time.perf_counter() - start


def decode_opencv(path: Path) -> tuple[float, int]:
    start, n = time.perf_counter(), 0
    cap = cv2.VideoCapture(str(path))
    while cap.read()[0]:
        n += 1
    cap.release()
    return time.perf_counter() - start, n


def decode_pyav(path: Path) -> tuple[float, int]:
    import av

    start, n = time.perf_counter(), 0
    with av.open(str(path)) as src:
        stream = src.streams.video[0]
        stream.thread_type = "AUTO"
        for frame in src.decode(stream):
            frame.to_ndarray(format="bgr24")
            n += 1
    return time.perf_counter() - start, n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=120)
    args = parser.parse_args()
    print("| size | encoder | encode fps | MB per minute | OpenCV decode fps | PyAV decode fps |")
    print("|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for w, h in ((1920, 1080), (3840, 2160)):
            frames = frames_of(w, h, args.frames)
            runs = [("OpenCV mp4v", lambda p: encode_opencv(p, frames, 30.0))]
            runs += [(f"PyAV libx264 {preset}", lambda p, preset=preset: encode_pyav(p, frames, 30.0, preset))
                     for preset in ("ultrafast", "superfast", "veryfast")]
            for k, (name, encode) in enumerate(runs):
                path = Path(tmp) / f"{w}-{k}.mp4"
                seconds = encode(path)
                mb_per_minute = path.stat().st_size / 1e6 * 30 * 60 / len(frames)
                (cv_s, cv_n), (av_s, av_n) = decode_opencv(path), decode_pyav(path)
                assert cv_n == av_n == len(frames), (name, cv_n, av_n)
                print(f"| {w}x{h} | {name} | {len(frames) / seconds:.0f} | {mb_per_minute:.0f} | {cv_n / cv_s:.0f} | "
                      f"{av_n / av_s:.0f} |")


if __name__ == "__main__":
    main()

"""`scope detect` side by side: the default pipeline on 1080p and 4K, policies on a 1080p
clip, and peak memory against clip length.

Part 1, the default (shipped policy and detector, all writers on), as a user runs it: `scope
detect` in a subprocess on `scope synth` clips, 1080p with 100 vehicles and 4K with 200,
each row `--repeats` times, interleaved, medians. fps and ms per stage come from the
summary, CPU ms per frame from the process (start-up included). With `--baseline DIR` (a
checkout of another version, e.g. `git worktree add /tmp/base v0.9`; repeat it for several),
its `scope detect` runs beside, in the same run; with `--detector FILE`, the default with that
detector (e.g. one `scope export-onnx --input-size` made) runs beside. Ceiling rows run the 1080p clip with no
policy network (round-robin:4) and without the video, to show what the other stages allow.
A GPU row runs when onnxruntime has the CUDA provider. In-process, the same clips with the
decode and flow threads, the decode thread alone and everything on the main thread
(interleaved; the same files), and each stage alone (`--stages`): CPU ms per
frame of decoding, the grey image and policy view (or scout's grey cells), the tracker
(carrying the true boxes of the first frame), the policy (scout also with OpenCV on one
thread: its cost on one core), one detector call on a tile and the annotated video, one after
the other on 30 frames of each clip.

Part 2, policies with YOLOX-Nano, in-process. Two groups of rows:
- "yolox": the real YOLOX-Nano on the crops, its own boxes to the tracker;
- "yolox cost, true boxes": YOLOX-Nano still runs on every crop (same compute), but the boxes
  handed to the tracker are the true ones inside the crop, so the tracker really carries
  ~100 objects: that is the load the speed targets are stated for.
The writers are `scope detect`'s defaults (box files and video). "overhead" is decode +
observation + policy + tracking + writing per frame. Fixed schedules need no observation;
the "+obs" row renders it anyway, to count it.

The subprocess rows run this checkout's CLI; the in-process rows run the `scopecli` Python
imports (`pip install -e .` makes it this checkout).

    python benchmarks/bench_detect.py [--frames 300] [--repeats 3] [--baseline DIR ...] [--detector FILE ...]
                                      [--stages] [--memory]
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import onnxruntime as ort

from scopecli import pipeline
from scopecli.core.grid import region
from scopecli.core.result import FrameResult
from scopecli.core.shipped import shipped_model
from scopecli.data.datasets import read_visdrone
from scopecli.data.synth import ProceduralScene, write_video
from scopecli.detectors.ideal import IdealDetector
from scopecli.detectors.onnx import OnnxDetector
from scopecli.options import DEFAULT_POLICY
from scopecli.policies import observation
from scopecli.policies.base import Recording
from scopecli.policies.registry import make_policy
from scopecli.sources.frames import VideoSource
from scopecli.tracking.motion import make_motion
from scopecli.tracking.tracker import Tracker
from scopecli.writers import WRITERS, Clip, VideoWriter, open_writers

REPO = Path(__file__).resolve().parents[1]
YOLOX = REPO.parent / "shared" / "models" / "yolox_nano" / "yolox_nano.onnx"


def in_process(clip: Path, out: Path, name: str, policy, detector, tracker: Tracker, grid: pipeline.GridSpec,
               names: list[str], ahead: int = 3, flow: bool | None = None,
               video_width: int | None = None) -> pipeline.RunStats:
    """One clip through the pipeline in this process, the writers `scope detect` runs by default
    (into `out`): the box files and the video, not `--save-frames`."""
    source = VideoSource(clip)
    targets = {k: out / f"{name}{w.suffix}" for k, w in WRITERS.items() if w.default}
    writers = open_writers(targets, Clip(name, names, source.width, source.height, source.fps, video_width))
    stats = pipeline.run(source, name, policy, detector, tracker, writers, grid, ahead=ahead, flow=flow)
    writers.commit()
    return stats


def run_row(clip: Path, spec: str, detector: OnnxDetector, truth: list | None, out: Path, observe: bool = False) -> dict:
    policy = Recording(make_policy(spec), observe)
    det = detector if truth is None else IdealDetector(truth, policy, cost=detector)
    name = f"{spec.replace(':', '_')}{'_obs' if observe else ''}{'_truth' if truth else ''}"
    tracks = []
    tracker = Tracker(make_motion("flow"))
    original_update = tracker.update

    def counting_update(*a, **k):
        result = original_update(*a, **k)
        tracks.append(len(result))
        return result

    tracker.update = counting_update
    s = in_process(clip, out, name, policy, det, tracker, pipeline.GridSpec(), detector.names).summary()
    ms = s["ms_per_frame"]
    overhead = sum(ms[k] for k in ("decode", "observe", "policy", "track", "write"))
    return {"policy": policy.name, "fps": s["fps"], "calls": s["detector_calls_per_frame"], "tracks": np.mean(tracks),
            "detect": ms["detect"], "overhead": overhead, **{k: ms[k] for k in ("decode", "observe", "track", "write")}}


def cli_row(clip: Path, out: Path, args: list[str], checkout: Path | None = None) -> dict:
    """One `scope detect` process (of `checkout`, else this one, whatever is installed) on the
    clip: its summary's fps and ms per stage, tracks per frame from its MOT file, and its CPU
    time per frame."""
    env = dict(os.environ, PYTHONPATH=str(checkout or REPO))
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    # run from the clip's folder: `python -m` puts the working directory first on the path,
    # and from a checkout that would be this version whatever PYTHONPATH says
    subprocess.run([sys.executable, "-m", "scopecli.cli", "detect", str(clip), "-o", str(out), "-q", *args],
                   check=True, stdout=subprocess.DEVNULL, env=env, cwd=clip.parent)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    summary = json.loads((out / f"{clip.stem}.summary.json").read_text())
    mot = np.loadtxt(out / f"{clip.stem}.mot.txt", delimiter=",", ndmin=2)
    cpu = (after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime) / summary["frames"] * 1000
    return {"fps": summary["fps"], "cpu": cpu, "calls": summary["detector_calls_per_frame"], "grid": summary["grid"],
            "tracks": len(mot) / summary["frames"], **summary["ms_per_frame"]}


def default_pipeline(tmp: Path, frames: int, repeats: int, baselines: list[Path], detectors: list[Path],
                     stages: bool) -> None:
    clips = {}
    for label, size, objects in (("1080p", "1920x1080", 100), ("4K", "3840x2160", 200)):
        subprocess.run([sys.executable, "-m", "scopecli.cli", "synth", str(tmp / label), "--seed", "11", "--size", size,
                        "--objects", str(objects), "--frames", str(frames), "--name", label],
                       check=True, stdout=subprocess.DEVNULL)
        clips[label] = tmp / label / f"{label}.mp4"
    rows = [("1080p", "default", [], None), ("4K", "default", [], None),
            ("4K", "default, full-size video (--video-width 0)", ["--video-width", "0"], None)]
    # what the rest of the pipeline allows: the same detector, tracker and writers with no policy
    # network (round-robin:4, the schedule the floor falls back to), then without the video
    rows += [("1080p", name, args, None) for name, args in (
        ("ceiling: round-robin:4", ["--policy", "round-robin:4"]),
        ("default, --no-video", ["--no-video"]),
        ("ceiling: round-robin:4, --no-video", ["--policy", "round-robin:4", "--no-video"]))]
    rows += [(label, f"baseline ({base.name})", [], base) for base in baselines for label in clips]
    rows += [(label, f"default, --detector {d.name}", ["--detector", str(d.resolve())], None) for d in detectors
             for label in clips]
    if "CUDAExecutionProvider" in ort.get_available_providers():
        rows += [(label, "default, GPU (CUDA provider)", ["--providers", "CUDAExecutionProvider,CPUExecutionProvider"],
                  None) for label in clips]
    else:
        print("GPU rows skipped: this onnxruntime has no CUDA execution provider "
              f"(it has {', '.join(ort.get_available_providers())})\n")
    results: dict[int, list[dict]] = {i: [] for i in range(len(rows))}
    for r in range(repeats):  # interleaved: machine noise spreads over every row alike
        for i, (label, _, args, checkout) in enumerate(rows):
            out = tmp / f"out-{i}-{r}"
            results[i].append(cli_row(clips[label], out, args, checkout))
    print(f"Default `scope detect` (shipped policy and detector, all writers on), {frames} frames, medians of "
          f"{repeats} interleaved runs; ms per stage are the main thread's\n")
    print("| clip | run | fps | CPU ms / frame | grid | detector calls / frame | tracks / frame | policy | detect | "
          "track | observe | decode wait | write wait |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for i, (label, name, _, _) in enumerate(rows):
        m = {k: float(np.median([x[k] for x in results[i]])) for k in results[i][0] if k != "grid"}
        print(f"| {label} | {name} | {m['fps']:.1f} | {m['cpu']:.0f} | {results[i][0]['grid']} | {m['calls']:.2f} | "
              f"{m['tracks']:.0f} | {m['policy']:.1f} | {m['detect']:.1f} | {m['track']:.1f} | {m['observe']:.1f} | "
              f"{m['decode']:.1f} | {m['write']:.1f} |", flush=True)
    print()
    for label, clip in clips.items():
        ahead(label, clip, tmp, repeats)
    if stages:
        alone = {label: stages_alone(clip, tmp) for label, clip in clips.items()}
        print("\nEach stage alone, one after the other, CPU ms per frame (all threads of the process)\n")
        print(f"| stage | {' | '.join(alone)} |\n|---|{'---|' * len(alone)}")
        for stage in next(iter(alone.values())):
            cells = [f"{a[stage]:.1f}" if isinstance(a[stage], float) else str(a[stage]) for a in alone.values()]
            print(f"| {stage} | {' | '.join(cells)} |", flush=True)


def stages_alone(clip: Path, tmp: Path, frames: int = 30) -> dict[str, float | int]:
    """The default pipeline's stages one by one on the first `frames` frames of `clip`, with
    its true boxes as the tracks: CPU ms per frame of each (the stage's own threads too)."""
    def cpu(work, items) -> float:
        start, n = time.process_time(), 0
        for n, item in enumerate(items, 1):  # noqa: B007 (n: the count after the loop)
            work(item)
        return (time.process_time() - start) / n * 1000

    def one_core(work, items) -> float:
        """`cpu` with OpenCV on one thread: a stage's cost on one core (on maps as small as
        scout's, OpenCV's thread pool costs more CPU than the work it shares)."""
        threads = cv2.getNumThreads()
        cv2.setNumThreads(1)
        try:
            return cpu(work, items)
        finally:
            cv2.setNumThreads(threads)

    decode = cpu(lambda frame: None, itertools.islice(VideoSource(clip), frames))  # frames dropped: decoding alone
    source = VideoSource(clip)
    images = list(itertools.islice(source, frames))
    truth = read_visdrone(clip.parent, clip.stem).truth
    detector = OnnxDetector(shipped_model())
    policy = make_policy("scopenet", tile=detector.tile)
    grid = policy.fit(pipeline.GridSpec(tile=detector.tile).build(source.width, source.height, clip.stem))
    policy.reset(grid)
    scout = make_policy("scout", tile=detector.tile)
    x0, y0, x1, y1 = region(grid, 0)
    views = [observation.render(image, t.xyxy) for image, t in zip(images, truth)]
    tracker = Tracker(make_motion("flow"))
    greys = [tracker.motion.prepare(image) for image in images]
    tracker.advance(images[0], greys[0])
    tracker.update(truth[0], [])
    # what scout reads of the tracker on each frame (its tracks, camera motion) and its grey
    # cells (made on the decode thread), kept so that scout's own work is timed alone
    states = []
    for image, grey, t in zip(images, greys, truth):
        tracker.advance(image, grey)
        tracker.update(t, [])
        state = SimpleNamespace(motion=SimpleNamespace(prev=grey, camera=tracker.motion.camera.copy()),
                                tracks=tracker.tracks[np.arange(len(tracker.tracks))], lost=tracker.lost.copy(),
                                frame=image)
        states.append(observation.Glance(state, observation.grey(image, grey)))

    def scout_run(timer) -> float:
        scout.reset(grid)
        return timer(lambda i: scout(i, states[i]), range(len(states)))

    tracker = Tracker(make_motion("flow"))
    tracker.advance(images[0], greys[0])
    tracker.update(truth[0], [])
    writer = VideoWriter(tmp / f"alone-{clip.stem}.mp4", detector.names, source.width, source.height, source.fps, 1920)
    row = {"objects tracked": len(truth[0]), "decode": decode,
           "grey work image and policy view": cpu(lambda im: (tracker.motion.prepare(im), observation.downsample(im)),
                                                  images),
           "grey work image and scout's grey": cpu(lambda im: observation.grey(im, tracker.motion.prepare(im)), images),
           "tracker, the main thread's part (flow and association)":
               cpu(lambda i: (tracker.advance(images[i], greys[i]), tracker.update(None)), range(1, len(images))),
           "policy: scopenet (on its view)": cpu(lambda i: policy(i, views[i]), range(len(views))),
           "policy: scout (its maps and features, from the tracker and grey)": scout_run(cpu),
           "policy: scout, OpenCV on one thread": scout_run(one_core),
           "detector, one tile call": cpu(lambda im: detector([im[y0:y1, x0:x1]]), images[:20]),
           # last: it draws on the frames
           "annotate and encode the video (at most 1920 wide)":
               cpu(lambda i: writer.write(FrameResult(i, images[i], truth[i], [])), range(len(images)))}
    writer.abort()
    return row


def ahead(label: str, clip: Path, tmp: Path, repeats: int) -> None:
    """The same pipeline in-process, interleaved: the frame-only work on the decode thread and
    the next frame's flow on the flow thread, the decode thread alone (the default on fewer
    than `pipeline.FLOW_THREAD_CORES` cores), or everything on the main thread."""
    detector = OnnxDetector(shipped_model())
    ways = {"decode and flow threads": (3, True), "decode thread": (3, False), "main thread only": (0, False)}
    fps: dict[str, list[float]] = {way: [] for way in ways}
    for r in range(repeats):
        for way in (list(ways) if r % 2 == 0 else list(ways)[::-1]):
            out = tmp / f"ahead-{label}-{ways[way][0]}-{ways[way][1]}-{r}"
            out.mkdir()
            stats = in_process(clip, out, "clip", make_policy(DEFAULT_POLICY, tile=detector.tile), detector,
                               Tracker(make_motion("flow")), pipeline.GridSpec(tile=detector.tile), detector.names,
                               *ways[way], video_width=1920)
            fps[way].append(stats.summary()["fps"])
    base = np.array(fps["decode and flow threads"])
    print(f"In-process, {label}, {pipeline.cores()} cores (the default: "
          f"{'decode and flow threads' if pipeline.cores() >= pipeline.FLOW_THREAD_CORES else 'decode thread'}): "
          + "; ".join(f"{way} {np.median(v):.1f} fps ({np.median(np.array(v) / base):.2f}x)" for way, v in fps.items()),
          flush=True)


def peak_rss_mb(clip: Path, out: Path) -> float:
    """Peak resident memory of one default `scope detect` process over the clip (all writers)."""
    code = ("import resource, subprocess, sys; subprocess.run(sys.argv[1:], check=True, stdout=subprocess.DEVNULL); "
            "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)")
    cmd = [sys.executable, "-c", code, sys.executable, "-m", "scopecli.cli", "detect", str(clip), "-o", str(out), "-q"]
    return int(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.strip()) / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=3, help="runs of each default-pipeline row (medians)")
    parser.add_argument("--baseline", type=Path, action="append", default=[],
                        help="a checkout of another version, run beside the default (repeatable)")
    parser.add_argument("--detector", type=Path, action="append", default=[],
                        help="another detector ONNX, the default pipeline with it run beside (repeatable)")
    parser.add_argument("--skip-policies", action="store_true", help="only the default pipeline (part 1)")
    parser.add_argument("--stages", action="store_true", help="also time each stage alone")
    parser.add_argument("--memory", action="store_true", help="also compare peak RSS on a 30 s and a 5 min clip")
    args = parser.parse_args()
    if not args.skip_policies and not YOLOX.exists():
        sys.exit(f"needs {YOLOX} (../shared beside the checkout), or --skip-policies")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        default_pipeline(tmp, args.frames, args.repeats, args.baseline, args.detector, args.stages)
        if not args.skip_policies:
            policies(tmp, args.frames)
        if args.memory:
            memory(tmp)


def policies(tmp: Path, frames: int) -> None:
    """Part 2: policies with YOLOX-Nano, in-process."""
    clip = tmp / "clip.mp4"
    scene = ProceduralScene(1920, 1080, n_objects=110, seed=5, size_range=(24, 48), speed=1.5, pan=(1.0, 0.5))
    truth = write_video(str(clip), scene, frames)
    detector = OnnxDetector(YOLOX, conf=0.25)
    rows = [run_row(clip, p, detector, None, tmp) for p in ("full-frame", "tiles", "interval:5", "round-robin", "round-robin:4")]
    rows += [run_row(clip, p, detector, truth, tmp) for p in ("tiles", "interval:5", "round-robin", "round-robin:4")]
    rows.append(run_row(clip, "round-robin:4", detector, truth, tmp, observe=True))
    print(f"1920x1080, {frames} frames, {np.mean([len(t.xyxy) for t in truth]):.0f} vehicles in view; "
          "YOLOX-Nano 416; 2 cores; the default writers\n")
    print("| boxes | policy | fps | detector calls / frame | tracks / frame | detect ms | overhead ms | "
          "decode | observe | track | write |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for i, r in enumerate(rows):
        kind = "yolox" if i < 5 else "yolox cost, true boxes"
        print(f"| {kind} | {r['policy']} | {r['fps']:.1f} | {r['calls']:.2f} | {r['tracks']:.0f} | {r['detect']:.1f} | "
              f"{r['overhead']:.1f} | {r['decode']:.1f} | {r['observe']:.1f} | {r['track']:.1f} | {r['write']:.1f} |")


def memory(tmp: Path) -> None:
    """Peak RSS of the default run on a 30 s and a 5 min 1080p clip."""
    print("\n| clip | frames | peak RSS MB |\n|---|---|---|")
    results = {}
    for label, frames in (("30 s", 900), ("5 min", 9000)):
        long_clip = tmp / f"mem_{frames}.mp4"
        write_video(str(long_clip), ProceduralScene(1920, 1080, n_objects=100, seed=6, speed=0.2, pan=(0.0, 0.0)), frames)
        results[label] = peak_rss_mb(long_clip, tmp / f"mem_{frames}")
        long_clip.unlink()
        print(f"| {label} | {frames} | {results[label]:.0f} |")
    print(f"\ndifference: {results['5 min'] - results['30 s']:.0f} MB")


if __name__ == "__main__":
    main()

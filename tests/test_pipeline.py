"""The frame loop on a real video: work done ahead (on the decode and flow threads) changes no output."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from scopecli import pipeline
from scopecli.core.shipped import shipped_model
from scopecli.data.synth import ProceduralScene, write_video
from scopecli.detectors.onnx import OnnxDetector
from scopecli.policies.registry import make_policy
from scopecli.sources.frames import VideoSource
from scopecli.tracking.motion import FlowMotion
from scopecli.tracking.tracker import Tracker
from scopecli.writers import WRITERS, Clip, open_writers
from scopecli.writers.encoder import Mp4Encoder


def _run(clip: Path, out: Path, ahead: int, policy: str, flow: bool | None = None) -> tuple[pipeline.RunStats, dict[str, Path]]:
    source = VideoSource(clip)
    out.mkdir()
    detector = OnnxDetector(shipped_model())
    targets = {k: out / f"clip{w.suffix}" for k, w in WRITERS.items()}
    writers = open_writers(targets, Clip("clip", detector.names, source.width, source.height, source.fps))
    stats = pipeline.run(source, "clip", make_policy(policy, tile=detector.tile), detector,
                         Tracker(FlowMotion()), writers, pipeline.GridSpec(tile=detector.tile), ahead=ahead, flow=flow)
    writers.commit()
    return stats, targets


@pytest.mark.slow
@pytest.mark.parametrize("policy", ["scopenet", "scout"])  # its view made ahead; its grey cells made ahead
def test_work_ahead_on_the_decode_and_flow_threads_gives_the_sequential_run_byte_for_byte(tmp_path, policy):
    # 1280x720 is wider than the flow's 960 px work image, so the grey image made ahead is a
    # resized one; the shipped policies and detector run on the auto 1x2 grid. With ahead=0 the
    # flow thread does not run either: each frame's flow starts after the last one's update.
    # The flow thread runs by default only on 4 cores or more: here it is asked for, and left out
    clip = tmp_path / "clip.mp4"
    write_video(str(clip), ProceduralScene(1280, 720, n_objects=40, seed=3, size_range=(24, 40), roads=True,
                                           frames_hint=60), 60)
    sequential, files = _run(clip, tmp_path / "inline", ahead=0, policy=policy)
    tracked = np.loadtxt(files["mot"], delimiter=",", ndmin=2)
    assert sequential.keyframes > 5 and len(np.unique(tracked[:, 1])) >= 10  # not a comparison of empty files
    for flow in (True, False):
        overlapped, ahead_files = _run(clip, tmp_path / f"ahead-{flow}", ahead=3, policy=policy, flow=flow)
        assert sequential.detector_calls == overlapped.detector_calls
        for kind in ("mot", "visdrone", "coco"):
            assert files[kind].read_bytes() == ahead_files[kind].read_bytes(), (kind, flow)
        frames = [cv2.VideoCapture(str(p)).get(cv2.CAP_PROP_FRAME_COUNT) for p in (files["video"], ahead_files["video"])]
        assert frames == [60, 60]


def test_each_frame_comes_with_the_next_and_a_source_error_after_the_frame_before_it():
    def frames():
        yield from (1, 2, 3)
        raise OSError("cut short")

    seen = []
    with pytest.raises(OSError, match="cut short"):
        for pair in pipeline.with_next(frames()):
            seen.append(pair)
    assert seen == [(1, 2), (2, 3), (3, None)]
    assert list(pipeline.with_next(iter([7]))) == [(7, None)] and list(pipeline.with_next(iter([]))) == []


@pytest.mark.slow
@pytest.mark.parametrize("policy", ["scopenet", "scout"])
def test_at_a_cut_every_track_ends_and_the_policy_looks_at_every_tile_or_the_whole_frame(tmp_path, policy):
    # two scenes in one real video: the shipped policies under their floor, the real tracker;
    # scopenet's floor looks at every tile of the cut's frame, scout's budget at the whole frame
    # (and at the first frame's)
    clip = tmp_path / "edited.mp4"
    encoder = Mp4Encoder(clip, 30, 1920, 1080)
    for seed in (3, 4):
        scene = ProceduralScene(1920, 1080, n_objects=40, seed=seed, size_range=(24, 40), roads=True, frames_hint=20)
        for _ in range(20):
            encoder.write(scene.step().image)
    encoder.close()
    detector = OnnxDetector(shipped_model())
    out = list(pipeline.results(VideoSource(clip), "edited", make_policy(policy, tile=detector.tile),
                                detector, Tracker(FlowMotion()), pipeline.GridSpec(tile=detector.tile)))
    if policy == "scopenet":
        assert [r.index for r in out if len(r.regions) == 6] == [20]  # 1080p: the 2x3 grid
    else:
        assert [r.index for r in out if (0, 0, 1920, 1080) in r.regions] == [0, 20]
    before = {int(i) for r in out[:20] for i in r.tracks.tracker_id}
    after = {int(i) for r in out[20:] for i in r.tracks.tracker_id}
    assert len(before) >= 10 and len(after) >= 10 and not before & after


@pytest.mark.parametrize("cpus, flow", [(1, False), (pipeline.FLOW_THREAD_CORES, True)])
def test_a_cluster_task_runs_the_flow_thread_by_the_cpus_it_was_given_not_the_machines(tmp_path, detector, cpus,
                                                                                    flow):
    """A Ray task sees every core of its machine but is given `--task-cpus`: a task of one CPU
    runs no flow thread beside its others, a task of enough runs one whatever this machine has."""
    import dataclasses
    import threading

    from scopecli.cli import DetectJob
    from scopecli.options import DetectOptions

    clip = tmp_path / "a.mp4"
    write_video(str(clip), ProceduralScene(320, 240, 6, seed=1, size_range=(20, 30)), 8, fps=10)
    options = DetectOptions()
    options = dataclasses.replace(options, detection=dataclasses.replace(options.detection, detector=str(detector)))
    (tmp_path / "out").mkdir()
    job = DetectJob(options, frozenset(), tmp_path / "out", quiet=True, cpus=cpus)
    runner = job.runner(*job.stages())
    seen: set[str] = set()
    runner.on_frame = lambda frames: seen.update(t.name for t in threading.enumerate())
    (item,) = runner.plan([str(clip)])
    assert runner.process(item)["status"] == "ok"
    assert any(name.startswith("scope-flow") for name in seen) is flow

"""`scope detect` on real aerial frames with a real detector, and a real Ctrl-C."""

import json
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from conftest import KIT_MOS, YOLOX, need

from scopecli.cli import main
from scopecli.core import boxes
from scopecli.data.synth import ProceduralScene, write_video


def yolo_boxes(label_file, width, height):
    rows = np.loadtxt(label_file, ndmin=2)
    cx, cy, w, h = rows[:, 1] * width, rows[:, 2] * height, rows[:, 3] * width, rows[:, 4] * height
    return np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], 1).astype(np.float32)


@pytest.mark.slow
def test_tiles_on_kit_ais_mos_tracks_the_labelled_cars(tmp_path):
    seq, model = need(KIT_MOS), need(YOLOX)
    result = CliRunner().invoke(main, ["detect", str(seq), "-o", str(tmp_path), "--detector", str(model),
                                       "--policy", "tiles", "--classes", "car,truck,bus", "--conf", "0.05",
                                       "--no-video", "-q"])
    assert result.exit_code == 0, result.output
    record = json.loads(result.stdout)
    assert record["frames"] == 20 and record["grid"] == "2x2"  # 684x547 frames, tiles of about the 416 input
    assert record["detector_calls_per_frame"] == 4
    tracks = np.loadtxt(tmp_path / "MOS.mot.txt", delimiter=",", ndmin=2)
    frames = sorted(seq.glob("*.png"))
    recall = []
    for i, image in enumerate(frames):
        h, w = cv2.imread(str(image)).shape[:2]
        truth = yolo_boxes(image.with_suffix(".txt"), w, h)
        rows = tracks[tracks[:, 0] == i + 1]
        found = np.concatenate([rows[:, 2:4], rows[:, 2:4] + rows[:, 4:6]], 1).astype(np.float32)
        best = boxes.iou(truth, found).max(1) if len(found) else np.zeros(len(truth))
        recall.append(np.mean(best >= 0.5))
    # Measured 0.46 (per-frame mean, IoU >= 0.5). YOLOX-Nano is a ground-level COCO model: from
    # this altitude it scores most cars below 0.3 on 274 px tiles, so the bar is a regression
    # guard with room for onnxruntime/OpenCV build differences, not a quality target.
    assert np.mean(recall) >= 0.35


@pytest.mark.slow
def test_ctrl_c_stops_cleanly_and_leaves_no_partial_files(tmp_path):
    need(YOLOX)
    clip = tmp_path / "long.mp4"
    write_video(str(clip), ProceduralScene(640, 360, n_objects=10, seed=2), 600)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "scopecli.cli", "detect", str(clip), "-o", str(out),
                             "--detector", str(YOLOX), "--policy", "tiles", "-q"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while time.time() < deadline and not (out.exists() and list(out.glob(".*partial*"))):
        time.sleep(0.1)
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "interrupted" in stderr and "Traceback" not in stderr
    assert list(out.iterdir()) == []

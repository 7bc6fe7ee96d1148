"""int8 quantisation of the shipped models against float: latency on one core and agreement.

onnxruntime's static quantisation (per channel), calibrated on real frames the models trained on.
- The policy (ScopeNet, convolutions, QDQ and operator forms): agreement (same action,
  correlation of the cell maps) on views of other frames, each with a random half of its
  vehicles marked as tracked.
- The detector (operator form, every layer but the prediction layers and the box decoding,
  which int8 cannot hold): AP@0.5 on the auto grid's tiles of the held-out MunichStreet02 and
  DJI-00760 frames, as `benchmarks/bench_detector.py` scores them, and ms a call on those tiles.
Needs ../shared beside the checkout and the `onnx` package (the train extra).

    python benchmarks/bench_quantize.py [--rounds 7] [--part policy|detector|both] [--detector-out int8.onnx]

(`--detector-out` keeps the int8 detector, for `bench_detector.py --baseline`.)
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from onnxruntime.quantization import CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType, quantize_static
from onnxruntime.quantization.shape_inference import quant_pre_process

from scopecli.core.shipped import POLICY, shipped_model
from scopecli.data.datasets import open_dataset
from scopecli.detectors.onnx import OnnxDetector, prepare
from scopecli.detectors.session import open_session
from scopecli.policies.observation import render

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "aerial-cars"
# check: the frames the detector was validated on (DJI_0005 0187, 0202-0204; MOS90-MOS93) and
# those of the policy's validation fly-overs (DJI_0005 0118, 0176); calibration: the rest of
# DJI_0005 and MOS74-MOS89, frames the detector trained on (weights_export/*.manifest.json)
CHECK = {"DJI_0005": ("0118", "0176", "0187", "0202", "0203", "0204"), "MOS": ("MOS90", "MOS91", "MOS92", "MOS93")}
VIEWS_PER_FRAME = 5


def views(check: bool, rng: np.random.Generator) -> list[np.ndarray]:
    """Policy inputs (1, 3, 360, 640) of DJI_0005 and KIT MOS frames, a random subset marked."""
    out = []
    for folder in (SHARED / "dji" / "DJI_0005", SHARED / "kit-ais" / "MOS"):
        seq = open_dataset(folder)[0]
        for image, truth in zip(seq.frames.files, seq.truth):
            if any(key in image.stem for key in CHECK[folder.name]) != check:
                continue
            frame = cv2.imread(str(image))
            for _ in range(VIEWS_PER_FRAME if check else 1):
                marked = truth.xyxy[rng.random(len(truth.xyxy)) < 0.5]
                out.append(render(frame, marked).transpose(2, 0, 1)[None].astype(np.float32) / 255)
    return out


def feed(obs: np.ndarray, hidden: int) -> dict[str, np.ndarray]:
    state = np.zeros((1, 1, hidden), np.float32)
    return {"observation": obs, "h0": state, "c0": state}


class Feed(CalibrationDataReader):
    """Calibration inputs, one feed dict at a time."""

    def __init__(self, feeds: list[dict[str, np.ndarray]]) -> None:
        self.feeds = iter(feeds)

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self.feeds, None)


def interleaved(sessions: dict, feeds: list[dict[str, np.ndarray]], rounds: int) -> dict[str, float]:
    """Median ms a call of each session on the same inputs, one after another each round, so
    that a machine slowing down weighs on all alike."""
    times: dict[str, list[float]] = {name: [] for name in sessions}
    for _ in range(rounds):
        for name, s in sessions.items():
            start = time.perf_counter()
            for f in feeds:
                s.run(None, f)
            times[name].append((time.perf_counter() - start) / len(feeds) * 1000)
    return {name: float(np.median(t)) for name, t in times.items()}


def policy_part(rounds: int, tmp: Path) -> None:
    model = shipped_model(POLICY)
    hidden = open_session(model, None, 1, "policy").get_inputs()[1].shape[2]
    rng = np.random.default_rng(0)
    calibration, check = views(False, rng), views(True, rng)
    prepared = tmp / "policy-prepared.onnx"
    quant_pre_process(str(model), str(prepared), skip_symbolic_shape=True)
    paths = {"float (shipped)": model}
    for name, form in (("int8, QDQ", QuantFormat.QDQ), ("int8, operators", QuantFormat.QOperator)):
        paths[name] = tmp / f"policy-{form.name}.onnx"
        quantize_static(str(prepared), str(paths[name]), Feed([feed(obs, hidden) for obs in calibration]),
                        quant_format=form, op_types_to_quantize=["Conv"], per_channel=True,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8)
    sessions = {name: open_session(path, None, 1, "policy") for name, path in paths.items()}
    outputs = {name: [s.run(None, feed(obs, hidden)) for obs in check] for name, s in sessions.items()}
    ms = interleaved(sessions, [feed(obs, hidden) for obs in check[:10]], rounds)
    reference = outputs["float (shipped)"]
    print(f"Policy: {len(calibration)} calibration views, {len(check)} check views; one core, medians of {rounds} rounds\n")
    print("| model | ms per call | same action | cell maps: lowest correlation |")
    print("|---|---|---|---|")
    for name, out in outputs.items():
        same = np.mean([a[0].argmax() == b[0].argmax() for a, b in zip(reference, out)])
        corr = min(np.corrcoef(a[5].ravel(), b[5].ravel())[0, 1] for a, b in zip(reference, out))
        print(f"| {name} | {ms[name]:.1f} | {same:.2f} | {corr:.3f} |")


def detector_calibration(detector: OnnxDetector) -> list[np.ndarray]:
    """The detector's inputs (1, 3, side, side) of the auto grid's tiles of frames it trained
    on (DJI_0005 and MOS, not `CHECK`'s)."""
    from scopecli.pipeline import GridSpec

    out = []
    for folder in (SHARED / "dji" / "DJI_0005", SHARED / "kit-ais" / "MOS"):
        for file in open_dataset(folder)[0].frames.files:
            if any(key in file.stem for key in CHECK[folder.name]):
                continue
            image = cv2.imread(str(file))
            grid = GridSpec(tile=detector.tile).build(image.shape[1], image.shape[0], "f", check=False)
            out += [prepare(image[y0:y1, x0:x1], detector.size, detector.family)[0][None] for x0, y0, x1, y1 in grid.tiles]
    return out


def detector_part(tmp: Path, keep: Path | None) -> None:
    import onnx
    from bench_detector import SETS, SWEPT, load, ms_per_call, tiles_ap

    model = shipped_model()
    float_det = OnnxDetector(model, conf=0.01, threads=1)
    name = float_det.input_name
    calibration = detector_calibration(float_det)[::4]  # every fourth tile
    prepared = tmp / "detector-prepared.onnx"
    quant_pre_process(str(model), str(prepared), skip_symbolic_shape=True)
    # int8 holds the network's layers; the prediction layers and the box decoding after them
    # (grids, exp, the score product) keep float: quantised, the scores all come out 0
    layers = ("/stem", "/dark", "/c3_", "/bu", "/lateral", "/reduce", "/levels")
    excluded = [n.name for n in onnx.load(str(prepared)).graph.node if not n.name.startswith(layers) or "_pred" in n.name]
    quantised = keep or tmp / "detector-int8.onnx"
    quantize_static(str(prepared), str(quantised), Feed([{name: x} for x in calibration]), quant_format=QuantFormat.QOperator,
                    per_channel=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                    nodes_to_exclude=excluded, calibrate_method=CalibrationMethod.Percentile)
    detectors = {"float (shipped)": float_det, "int8, operators": OnnxDetector(quantised, conf=0.01, threads=1)}
    frames = [f for s in SWEPT for f in load(SETS[s])]
    ms = ms_per_call(detectors, frames)
    print(f"\nDetector: {len(calibration)} calibration tiles; AP@0.5 on the tiles of {', '.join(SWEPT)} "
          f"({len(frames)} frames); one core, median of a whole call\n")
    print("| model | AP@0.5 | ms per call |")
    print("|---|---|---|")
    for label, detector in detectors.items():
        print(f"| {label} | {tiles_ap(detector, frames):.3f} | {ms[label]:.1f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=7, help="the policy's interleaved timing rounds (medians)")
    parser.add_argument("--part", choices=("policy", "detector", "both"), default="both", help="which model")
    parser.add_argument("--detector-out", type=Path, help="keep the int8 detector here")
    args = parser.parse_args()
    if not SHARED.is_dir():
        sys.exit(f"needs {SHARED} (../shared beside the checkout)")
    with tempfile.TemporaryDirectory() as tmp:
        if args.part in ("policy", "both"):
            policy_part(args.rounds, Path(tmp))
        if args.part in ("detector", "both"):
            detector_part(Path(tmp), args.detector_out)


if __name__ == "__main__":
    main()

"""int8 quantisation of the shipped policy against float: latency on one core and agreement.

onnxruntime's static quantisation (convolutions, per channel, QDQ and operator forms),
calibrated on marked views of real frames; agreement (same action, correlation of the cell
maps) on views of other frames, each with a random half of its vehicles marked as tracked.
Needs ../shared beside the checkout and the `onnx` package (the train extra).

    python benchmarks/bench_quantize.py [--rounds 7]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
from onnxruntime.quantization.shape_inference import quant_pre_process

from scopecli.core.shipped import POLICY, shipped_model
from scopecli.data.datasets import open_dataset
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


class Views(CalibrationDataReader):
    def __init__(self, items: list[np.ndarray], hidden: int) -> None:
        self.items, self.hidden = iter(items), hidden

    def get_next(self) -> dict[str, np.ndarray] | None:
        obs = next(self.items, None)
        return None if obs is None else feed(obs, self.hidden)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=7, help="interleaved timing rounds (medians)")
    args = parser.parse_args()
    if not SHARED.is_dir():
        sys.exit(f"needs {SHARED} (../shared beside the checkout)")
    model = shipped_model(POLICY)
    hidden = open_session(model, None, 1, "policy").get_inputs()[1].shape[2]
    rng = np.random.default_rng(0)
    calibration, check = views(False, rng), views(True, rng)
    with tempfile.TemporaryDirectory() as tmp:
        prepared = Path(tmp) / "prepared.onnx"
        quant_pre_process(str(model), str(prepared), skip_symbolic_shape=True)
        paths = {"float (shipped)": model}
        for name, form in (("int8, QDQ", QuantFormat.QDQ), ("int8, operators", QuantFormat.QOperator)):
            paths[name] = Path(tmp) / f"{form.name}.onnx"
            quantize_static(str(prepared), str(paths[name]), Views(calibration, hidden), quant_format=form,
                            op_types_to_quantize=["Conv"], per_channel=True, activation_type=QuantType.QUInt8,
                            weight_type=QuantType.QInt8)
        sessions = {name: open_session(path, None, 1, "policy") for name, path in paths.items()}
        outputs = {name: [s.run(None, feed(obs, hidden)) for obs in check] for name, s in sessions.items()}
        times: dict[str, list[float]] = {name: [] for name in sessions}
        for _ in range(args.rounds):  # interleaved: machine noise spreads over every row alike
            for name, s in sessions.items():
                start = time.perf_counter()
                for obs in check[:10]:
                    s.run(None, feed(obs, hidden))
                times[name].append((time.perf_counter() - start) / 10 * 1000)
    reference = outputs["float (shipped)"]
    print(f"{len(calibration)} calibration views, {len(check)} check views; one core, medians of {args.rounds} rounds\n")
    print("| model | ms per call | same action | cell maps: lowest correlation |")
    print("|---|---|---|---|")
    for name, out in outputs.items():
        same = np.mean([a[0].argmax() == b[0].argmax() for a, b in zip(reference, out)])
        corr = min(np.corrcoef(a[5].ravel(), b[5].ravel())[0, 1] for a, b in zip(reference, out))
        print(f"| {name} | {np.median(times[name]):.1f} | {same:.2f} | {corr:.3f} |")


if __name__ == "__main__":
    main()

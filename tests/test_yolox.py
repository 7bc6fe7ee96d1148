"""YOLOX-Nano in torch from the real COCO ONNX file, the stride each box is learnt at, and a
fine-tune through the real CLI that exports a model `scope detect` reads."""

import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from conftest import FASTESTDET, SHARED, YOLOX, need

torch = pytest.importorskip("torch")

from scopecli.cli import main  # noqa: E402
from scopecli.core.errors import ScopeError  # noqa: E402
from scopecli.data.synth import ProceduralScene, write_visdrone  # noqa: E402
from scopecli.detectors.decoders import decode_yolox  # noqa: E402
from scopecli.detectors.onnx import OnnxDetector  # noqa: E402


def test_the_torch_module_computes_what_the_coco_onnx_file_does_on_a_real_frame():
    """Every initializer lands on the right layer: the same scores and boxes as onnxruntime on
    the file itself, the class rows those of COCO car, truck and bus, BGR 0..255 folded in."""
    import onnxruntime as ort

    from scopecli.training.yolox_net import from_onnx

    frame = cv2.imread(str(need(SHARED / "data" / "aerial-cars" / "dji" / "DJI_0005" / "DJI_0005-0018.jpg")))
    tile = cv2.resize(frame[300:508, 600:808], (416, 416))  # zoomed in: COCO's sizes of cars
    raw = ort.InferenceSession(str(need(YOLOX)), providers=["CPUExecutionProvider"]).run(
        None, {"images": tile.transpose(2, 0, 1)[None].astype(np.float32)})[0][0]
    xyxy, scores = decode_yolox([raw], (416, 416))
    model = from_onnx(YOLOX, ("car", "truck", "bus")).eval()
    rgb = torch.from_numpy(np.ascontiguousarray(tile[:, :, ::-1])).permute(2, 0, 1)[None].float() / 255
    with torch.no_grad():
        ours = model.predict(rgb).numpy()[0].T  # (N, 4 + 3): cx, cy, w, h, scores
    np.testing.assert_allclose(ours[:, 4:], scores[:, [2, 7, 5]], atol=1e-5)
    found = scores[:, 2] > 0.05
    assert found.sum() >= 3  # it does see cars here
    np.testing.assert_allclose(ours[found, :2], (xyxy[found, :2] + xyxy[found, 2:]) / 2, atol=0.01)
    np.testing.assert_allclose(ours[found, 2:4], xyxy[found, 2:] - xyxy[found, :2], atol=0.01)


def test_a_detector_scope_exported_starts_a_run_as_it_is():
    """The shipped detector read back into torch, as `--pretrained` reads it: the architecture its
    metadata names, the same scores and boxes as onnxruntime on a real frame (its RGB / 255
    input and its one class kept as they are)."""
    import onnx
    import onnxruntime as ort

    from scopecli.core.shipped import shipped_model
    from scopecli.training.detector_net import build_detector

    path = shipped_model()
    arch = next(p.value for p in onnx.load(str(path)).metadata_props if p.key == "scope.arch")
    frame = cv2.imread(str(need(SHARED / "data" / "aerial-cars" / "dji" / "DJI-00760" / "DJI-00760-00001.jpg")))
    rgb = np.ascontiguousarray(frame[380:1020, 640:1280, ::-1].transpose(2, 0, 1))[None].astype(np.float32) / 255
    want = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"images": rgb})[0][0]
    with torch.no_grad():
        got = build_detector(arch, ("vehicle",), 0, path).eval().predict(torch.from_numpy(rgb)).numpy()[0]
    assert (want[4] > 0.5).sum() >= 5  # it sees vehicles here
    np.testing.assert_allclose(got[4], want[4], atol=1e-3)
    hit = want[4] > 0.5
    np.testing.assert_allclose(got[:4, hit], want[:4, hit], atol=0.05)


def test_a_scope_detector_of_other_classes_is_refused_by_name():
    from scopecli.core.shipped import shipped_model
    from scopecli.training.yolox_net import from_onnx

    with pytest.raises(ScopeError, match=r"classes \{0: 'vehicle'\}; --classes car,bus must name the same"):
        from_onnx(shipped_model(), ("car", "bus"))


def test_the_cli_offers_exactly_the_registered_architectures():
    from scopecli.training.detector_net import ARCHITECTURES
    from scopecli.training.hyperparameters import DETECTOR_ARCHS

    assert tuple(ARCHITECTURES) == DETECTOR_ARCHS


def test_relu_and_hardswish_yolox_have_no_silu_left_and_keep_the_weights():
    from scopecli.training.detector_net import build_detector

    silu = build_detector("yolox-nano", ("vehicle",), 0)
    assert any(isinstance(m, torch.nn.SiLU) for m in silu.modules())
    for arch, kind in (("yolox-nano-relu", torch.nn.ReLU), ("yolox-nano-hardswish", torch.nn.Hardswish)):
        other = build_detector(arch, ("vehicle",), 0)
        assert not any(isinstance(m, torch.nn.SiLU) for m in other.modules())
        assert sum(isinstance(m, kind) for m in other.modules()) == sum(isinstance(m, torch.nn.SiLU) for m in silu.modules())
        assert [tuple(p.shape) for p in silu.parameters()] == [tuple(p.shape) for p in other.parameters()]


def test_a_relu_student_distilled_from_the_shipped_detector_moves_towards_it_on_a_real_tile():
    """`--teacher`: the teacher against itself costs nothing; the shipped weights with ReLU
    swapped in disagree with it on a real tile, and a few steps on the distillation loss alone
    bring the student nearer the teacher."""
    from scopecli.core.shipped import shipped_model
    from scopecli.training.detector_net import build_detector, load_teacher
    from scopecli.training.train_detector import distill_loss

    frame = cv2.imread(str(need(SHARED / "data" / "aerial-cars" / "dji" / "DJI-00760" / "DJI-00760-00001.jpg")))
    x = torch.from_numpy(np.ascontiguousarray(frame[380:700, 640:960, ::-1].transpose(2, 0, 1)))[None].float() / 255
    student = build_detector("yolox-nano-relu", ("vehicle",), 0, shipped_model())
    teacher = load_teacher(shipped_model(), student)
    with torch.no_grad():
        t_logits, t_xyxy, _, _ = teacher.head(x)
    assert torch.sigmoid(t_logits).max() > 0.5  # the teacher sees vehicles here
    assert distill_loss(t_logits, t_xyxy, t_logits, t_xyxy)[0].item() == 0.0

    optimizer = torch.optim.Adam(student.parameters(), lr=3e-4)
    losses = []
    for _ in range(8):
        logits, xyxy, _, _ = student.head(x)
        loss, parts = distill_loss(logits, xyxy, t_logits, t_xyxy)
        losses.append(loss.item())
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert losses[0] > 0.5 and losses[-1] < 0.7 * losses[0], losses
    assert set(parts) == {"distill_cls", "distill_box"}


def test_a_teacher_must_be_a_yolox_nano_scope_exported_predicting_where_the_model_does():
    from scopecli.core.shipped import shipped_model
    from scopecli.training.detector_net import build_detector, load_teacher

    student = build_detector("yolox-nano-relu", ("vehicle",), 0)
    coco = r"yolox_nano.onnx: --teacher takes a YOLOX-Nano scope exported \(its scope.arch is missing"
    with pytest.raises(ScopeError, match=coco):
        load_teacher(need(YOLOX), student)
    with pytest.raises(ScopeError, match="vehicles.onnx: --teacher predicts 84 points where the model predicts 64"):
        load_teacher(shipped_model(), build_detector("vehicle-net", ("vehicle",), 16))


def test_a_file_that_is_not_yolox_nano_is_refused_in_one_line(tmp_path):
    from scopecli.training.yolox_net import from_onnx

    with pytest.raises(ScopeError, match="FastestDet.onnx: not a YOLOX-Nano graph"):
        from_onnx(need(FASTESTDET), ("vehicle",))
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    with pytest.raises(ScopeError, match="junk.onnx: not an ONNX model"):
        from_onnx(junk, ("vehicle",))


def test_each_box_is_learnt_at_the_stride_that_suits_its_size():
    from scopecli.training.train_detector import assign, level_of
    from scopecli.training.yolox_net import YoloxNano

    strides = torch.tensor([8.0, 8.0, 16.0, 32.0])
    sides = torch.tensor([[0, 0, 12, 8], [0, 0, 100, 60], [0, 0, 140, 60], [0, 0, 300, 200]], dtype=torch.float32)
    assert level_of(sides, strides).tolist() == [8, 8, 16, 32]
    assert level_of(sides, torch.full((3,), 8.0)).tolist() == [8, 8, 8, 8]  # one stride: everything there
    # on the real head: a small car's positives are stride-8 points, a bus's stride-16 ones
    from scopecli.core.truth import FrameTruth, Labelled

    _, _, points, strides = YoloxNano(("vehicle",)).head(torch.zeros(1, 3, 256, 256))
    view = Labelled(np.zeros((256, 256, 3), np.uint8), FrameTruth([[40, 40, 60, 52], [100, 100, 240, 150]], [1, 2],
                                                                  ["car", "bus"], class_id=[0, 0]))
    match, _, _ = assign(view, points, strides)
    assert set(strides[match == 0].tolist()) == {8.0} and set(strides[match == 1].tolist()) == {16.0}


def small_scene(folder, frames: int):
    """A few 320x256 frames of a rendered scene with ten vehicles of 16-30 px: data for a run of a few steps."""
    write_visdrone(folder, "a", ProceduralScene(320, 256, 10, seed=4, size_range=(16, 30), roads=True,
                                                frames_hint=frames), frames, video=False)
    return folder


@pytest.mark.slow
def test_fine_tuning_from_coco_through_the_cli_exports_a_one_class_detector(tmp_path):
    pretrained = need(YOLOX)
    data = small_scene(tmp_path / "data", 3)
    out = tmp_path / "run"
    result = CliRunner().invoke(main, ["train", "--target", "detector", "--arch", "yolox-nano", "--pretrained",
                                       str(pretrained), "--classes", "vehicle", "--data", str(data), "--output", str(out),
                                       "--epochs", "1", "--steps-per-epoch", "2", "--batch", "2", "--view", "96",
                                       "--input-size", "160", "--rotate", "1", "--oblique", "0.5", "-q"])
    assert result.exit_code == 0, result.output
    checkpoint = json.loads(result.stdout.strip().splitlines()[-1])["checkpoint"]
    model = tmp_path / "det.onnx"
    exported = CliRunner().invoke(main, ["export-onnx", checkpoint, "-o", str(model)])
    assert exported.exit_code == 0, exported.output
    det = OnnxDetector(model, conf=0.0)
    assert det.format == "ultralytics" and det.names == ["vehicle"] and det.size == (160, 160)
    assert len(det([np.zeros((160, 160, 3), np.uint8)])[0]) > 0  # boxes decoded, one class
    smaller = tmp_path / "det-128.onnx"
    exported = CliRunner().invoke(main, ["export-onnx", checkpoint, "-o", str(smaller), "--input-size", "128"])
    assert exported.exit_code == 0, exported.output
    assert OnnxDetector(smaller).size == (128, 128) and OnnxDetector(smaller).tile == (160, 160)  # its training's tile
    for bad, why in (("100", "multiple of 32"), ("0", "multiple of 32")):
        refused = CliRunner().invoke(main, ["export-onnx", checkpoint, "-o", str(tmp_path / "bad.onnx"), "--input-size", bad])
        assert refused.exit_code == 2 and why in refused.output and not (tmp_path / "bad.onnx").exists()


@pytest.mark.slow
def test_distilling_through_the_cli_logs_what_matching_the_teacher_costs(tmp_path):
    from scopecli.core.shipped import shipped_model
    from scopecli.training.checkpoints import load_checkpoint

    data = small_scene(tmp_path / "data", 2)
    out = tmp_path / "run"
    result = CliRunner().invoke(main, ["train", "--target", "detector", "--arch", "yolox-nano-relu", "--pretrained",
                                       str(shipped_model()), "--teacher", str(shipped_model()), "--classes", "vehicle",
                                       "--data", str(data), "--output", str(out), "--epochs", "1", "--steps-per-epoch",
                                       "2", "--batch", "2", "--view", "96", "--input-size", "160", "-q"])
    assert result.exit_code == 0, result.output
    row = (out / "metrics.csv").read_text().splitlines()
    logged = dict(zip(row[0].split(","), row[1].split(",")))
    assert float(logged["distill_cls"]) > 0 and float(logged["distill_box"]) > 0
    assert float(logged["loss"]) > float(logged["cls_loss"]) + float(logged["box_loss"])  # the teacher's share counts
    ckpt = load_checkpoint(out / "checkpoints" / "epoch-0001.pt", "checkpoint", ("detector",))
    assert ckpt["config"]["teacher"] == str(shipped_model()) and ckpt["arch"] == "yolox-nano-relu"


def test_pretrained_weights_are_for_yolox_nano_only(tmp_path):
    result = CliRunner().invoke(main, ["train", "--target", "detector", "--arch", "vehicle-net", "--pretrained",
                                       str(need(YOLOX)), "--data", str(tmp_path), "--output", str(tmp_path / "run"), "-q"])
    assert result.exit_code == 2 and "--pretrained starts a yolox-nano" in result.output


def test_the_shipped_detector_exported_for_a_smaller_input_cuts_the_same_tiles(tmp_path):
    """`export-onnx --input-size 512`: the same weights at a 512 input, its 640 px tile kept
    (`scope.tile`). `scope detect` on real 1080p frames still cuts 2x3 tiles, each resized
    into 512, and finds nearly the labelled vehicles the 640 input finds there."""
    from scopecli.core import boxes
    from scopecli.core.shipped import shipped_model
    from scopecli.data.datasets import open_dataset
    from scopecli.evaluate.metrics import tiled_detections

    small = tmp_path / "vehicles-512.onnx"
    result = CliRunner().invoke(main, ["export-onnx", str(shipped_model()), "-o", str(small), "--input-size", "512"])
    assert result.exit_code == 0, result.output
    full, fast = OnnxDetector(shipped_model()), OnnxDetector(small)
    assert fast.size == (512, 512) and fast.tile == full.tile == full.size == (640, 640)
    assert fast.names == full.names and fast.conf == full.conf
    seq = open_dataset(need(SHARED / "data" / "aerial-cars" / "dji" / "DJI-00760"))[0]
    frames = tmp_path / "frames"
    frames.mkdir()
    for file in seq.frames.files[:2]:
        (frames / file.name).write_bytes(file.read_bytes())
    run = CliRunner().invoke(main, ["detect", str(frames), "-o", str(tmp_path / "out"), "--detector", str(small),
                                    "--policy", "tiles", "--no-video", "-q"])
    assert run.exit_code == 0, run.output
    record = json.loads(run.stdout)
    assert record["grid"] == "2x3" and record["detector_calls_per_frame"] == 6  # 1920x1080: the 640 model's tiles
    images = [cv2.imread(str(f)) for f in seq.frames.files[:2]]
    found = {name: sum(len(boxes.match(t.xyxy, d.xyxy, 0.5)[0]) for t, d in
                       zip(seq.truth, tiled_detections(det, images, det.tile))) for name, det in (("640", full), ("512", fast))}
    assert found["640"] >= 30 and found["512"] >= 0.9 * found["640"], found


def test_only_a_yolox_nano_detector_is_exported_for_another_input(tmp_path):
    """A policy, or a detector this tool cannot rebuild in torch, is refused in one line and
    nothing is written."""
    from scopecli.core.shipped import shipped_model

    scopenet = shipped_model("scopenet.onnx")
    for source, why in ((scopenet, "scopenet.onnx: not an image detector"),
                        (need(FASTESTDET), "FastestDet.onnx: --input-size exports again a YOLOX-Nano scope exported")):
        out = tmp_path / "out.onnx"
        result = CliRunner().invoke(main, ["export-onnx", str(source), "-o", str(out), "--input-size", "320"])
        assert result.exit_code == 2 and why in result.output and not out.exists(), result.output


def test_blend_mixes_the_last_epoch_with_the_start_and_keeps_the_mix_validation_prefers(tmp_path):
    from scopecli.training.checkpoints import load_checkpoint
    from scopecli.training.detector_net import build_detector

    pretrained = need(YOLOX)
    data = small_scene(tmp_path / "data", 2)
    out = tmp_path / "run"
    args = ["train", "--target", "detector", "--arch", "yolox-nano", "--pretrained", str(pretrained), "--classes",
            "vehicle", "--data", str(data), "--output", str(out), "--epochs", "1", "--steps-per-epoch", "2", "--batch",
            "2", "--view", "96", "--input-size", "160", "--lr", "1e-3", "-q"]
    result = CliRunner().invoke(main, [*args, "--val", str(data), "--blend", "0.5"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout.strip().splitlines()[-1])["checkpoint"] == str(out / "checkpoints" / "blend.pt")
    start = build_detector("yolox-nano", ("vehicle",), 0, pretrained).state_dict()
    tuned = load_checkpoint(out / "checkpoints" / "epoch-0001.pt", "checkpoint", ("detector",))
    mixed = load_checkpoint(out / "checkpoints" / "blend-0.5.pt", "checkpoint", ("detector",))
    moved = [k for k in start if not torch.equal(start[k], tuned["model"][k])]
    assert moved  # the epoch trained
    for k in start:
        torch.testing.assert_close(mixed["model"][k], (start[k] + tuned["model"][k]) / 2)
    rows = [line.split(",") for line in (out / "blend.csv").read_text().split()[1:]]
    scores = {float(share): float(ap) for share, ap, _ in rows}
    assert scores == {1.0: tuned["validation"]["val_ap50"], 0.5: mixed["validation"]["val_ap50"]}
    chosen = [float(share) for share, _, flag in rows if flag == "1"]
    assert chosen == [max(scores, key=scores.get)]
    kept = load_checkpoint(out / "checkpoints" / "blend.pt", "checkpoint", ("detector",))
    assert kept.get("blend", 1.0) == chosen[0] and torch.equal(kept["model"][moved[0]],
                                                               (mixed if chosen[0] == 0.5 else tuned)["model"][moved[0]])
    assert json.loads((out / "last.json").read_text())["checkpoint"].endswith("epoch-0001.pt")  # resume goes on from it
    for extra, why in ((["--blend", "0.5"], "give both"), (["--val", str(data), "--blend", "1.5"], "each in (0, 1)")):
        refused = CliRunner().invoke(main, [*args[:-1], "--output", str(tmp_path / "bad"), *extra, "-q"])
        assert refused.exit_code == 2 and why in refused.stderr and refused.stderr.count("\n") == 1
        assert not (tmp_path / "bad").exists()

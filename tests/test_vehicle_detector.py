"""The shipped aerial-vehicle detector: its file and manifest, what it finds, and the code that
trains and exports it (augmentation, a smoke run through the real CLI)."""

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from conftest import KIT_MOS, SHARED, need

from scopecli.cli import main
from scopecli.core import boxes
from scopecli.core.grid import TileGrid
from scopecli.core.shipped import shipped_model
from scopecli.core.truth import FrameTruth, Labelled
from scopecli.data.datasets import open_dataset
from scopecli.data.synth import ProceduralScene
from scopecli.detectors.onnx import OnnxDetector
from scopecli.training import augment
from scopecli.training.augment import cut_vehicles, paste_vehicles, random_view, view_matrix, warp_boxes

WEIGHTS = Path(__file__).resolve().parents[1] / "weights_export"
MANIFEST = WEIGHTS / "vehicles.manifest.json"


def recall(found: np.ndarray, truth: np.ndarray, threshold: float = 0.5) -> float:
    if not len(truth):
        return 1.0
    if not len(found):
        return 0.0
    return float((boxes.iou(truth, found).max(1) >= threshold).mean())


def test_installed_model_is_the_one_in_weights_export_and_matches_its_manifest():
    manifest = json.loads(MANIFEST.read_text())
    path = shipped_model()
    assert hashlib.sha256(path.read_bytes()).hexdigest() == manifest["sha256"]
    assert hashlib.sha256((WEIGHTS / manifest["file"]).read_bytes()).hexdigest() == manifest["sha256"]
    assert path.stat().st_size <= 10e6 and manifest["classes"] == ["vehicle"]
    for part in ("KIT AIS", "CC-BY 3.0", "CC-BY-SA", "Yauhen Kharuzhy", "Minsk OSM", "HIT-UAV", "CC BY 4.0"):
        assert part in manifest["data"]["attribution"]
    # fine-tuned from COCO YOLOX-Nano: the starting file named by its sha256, its licence installed beside it
    start = manifest["starting_weights"]
    assert manifest["architecture"] == "yolox-nano" and start["file"] == "yolox_nano.onnx" and start["licence"] == "Apache-2.0"
    assert start["sha256"] == "695e750a5d5754bb5a8d5325643b59282191a7e7a564e435a415fd3c578eab14"
    licence = shipped_model(start["licence_file"]).read_text()
    assert "Megvii" in licence and "Apache License" in licence and "Version 2.0" in licence


def test_model_d_trunk_ships_with_its_own_manifest():
    manifest = json.loads((WEIGHTS / "vehicle-net.manifest.json").read_text())
    trunk = shipped_model(manifest["file"], "--trunk")
    assert trunk.name == "vehicle-net.pt" and hashlib.sha256(trunk.read_bytes()).hexdigest() == manifest["sha256"]


def test_shipped_detector_decodes_through_the_normal_path():
    det = OnnxDetector(shipped_model())
    manifest = json.loads(MANIFEST.read_text())
    assert det.format == "ultralytics" and det.names == ["vehicle"] and det.batched
    assert det.size == (640, 640) and det.conf == manifest["validation"]["conf"]  # its own calibrated threshold


@pytest.mark.slow
@pytest.mark.parametrize("seed", [101, 202])
def test_finds_the_vehicles_of_a_rendered_frame_on_tiles_and_whole(seed):
    scene = ProceduralScene(1920, 1080, 60, seed=seed, size_range=(24, 56), roads=True, trees=0.0, frames_hint=30)
    image, truth = next(iter(scene.frames(1)))
    det = OnnxDetector(shipped_model(), conf=0.3)
    grid = TileGrid(1920, 1080)
    hits = []
    for i, rect in enumerate(grid.tiles):  # the vehicles wholly inside each tile (merging cut ones is the pipeline's job)
        inside = truth.xyxy[boxes.containment(truth.xyxy, rect) >= 1.0] - np.array(rect[:2] * 2, np.float32)
        hits += [recall(det([grid.crop(image, i)])[0].xyxy, inside)] * len(inside)
    assert np.mean(hits) >= 0.85  # measured 0.90 and 0.95
    whole = det([image])[0]
    assert recall(whole.xyxy, truth.xyxy) >= 0.7  # 0.73 and 0.83: vehicles of 8-19 px once letterboxed to 640


@pytest.mark.slow
def test_beats_yolox_on_tiles_of_held_out_real_frames():
    """KIT AIS MunichStreet02 was held out of training; per tile, vehicles found at IoU 0.5."""
    folder = need(SHARED / "data" / "aerial-cars" / "kit-ais" / "MunichStreet02")
    yolox = need(SHARED / "models" / "yolox_nano" / "yolox_nano.onnx")
    seq = open_dataset(folder)[0]
    ours, theirs = OnnxDetector(shipped_model(), conf=0.3), OnnxDetector(yolox, conf=0.3, classes=["car", "truck", "bus"])
    got = {"ours": [], "yolox": [], "ours, turned 45 degrees": []}
    for file, truth in list(zip(seq.frames.files, seq.truth))[::4]:
        image = cv2.imread(str(file))
        h, w = image.shape[:2]
        side = int(np.ceil((w + h) * np.sqrt(0.5)))  # the frame turned whole onto a canvas that holds it
        m = view_matrix((w / 2, h / 2), 1.0, 45, False, side)
        turned = (cv2.warpPerspective(image, m, (side, side), borderValue=(114, 114, 114)),
                  FrameTruth(warp_boxes(truth.xyxy, m), truth.ids, truth.category))
        for name, det, (img, t) in (("ours", ours, (image, truth)), ("yolox", theirs, (image, truth)),
                                    ("ours, turned 45 degrees", ours, turned)):
            grid = TileGrid(img.shape[1], img.shape[0])
            for rect in grid.tiles:
                got[name].append(recall(det([img[rect[1]:rect[3], rect[0]:rect[2]]])[0].xyxy, t.crop(rect).xyxy))
    assert np.mean(got["ours"]) >= 0.95 and np.mean(got["ours"]) > np.mean(got["yolox"]) + 0.5  # 0.99 against 0.02
    assert np.mean(got["ours, turned 45 degrees"]) >= 0.9  # 0.95: roads at any angle


def _blob_box(image: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(image[..., 0] > 127)
    return np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], np.float32)


def _warp(image: np.ndarray, m: np.ndarray, size: int = 200) -> np.ndarray:
    return cv2.warpPerspective(image, m, (size, size), flags=cv2.INTER_NEAREST)


@pytest.mark.parametrize("angle,mirror", [(0, False), (90, False), (180, True), (270, True)])
def test_view_boxes_follow_the_pixels_exactly_through_quarter_turns(angle, mirror):
    image = np.zeros((300, 400, 3), np.uint8)
    box = np.array([[120, 80, 180, 110]], np.float32)
    image[80:110, 120:180] = 255
    m = view_matrix((150, 100), 1.5, angle, mirror, 200)
    assert np.allclose(warp_boxes(box, m)[0], _blob_box(_warp(image, m)), atol=1.5)


@pytest.mark.parametrize("angle", [30, 45, 60, 135])
def test_a_box_turned_by_any_angle_lies_between_the_vehicle_at_an_angle_and_axis_aligned(angle):
    """A car drawn axis-aligned and turned: its true box is the turned corners' box. The given
    box (the mean with the turned ellipse's) is a little smaller, never larger, and close."""
    image = np.zeros((300, 400, 3), np.uint8)
    box = np.array([[130, 85, 190, 115]], np.float32)
    image[85:115, 130:190] = 255
    m = view_matrix((160, 100), 1.0, angle, False, 200)
    given, true = warp_boxes(box, m)[0], _blob_box(_warp(image, m))
    assert boxes.iou(given[None], true[None])[0, 0] >= 0.75
    assert (given[:2] >= true[:2] - 1.5).all() and (given[2:] <= true[2:] + 1.5).all()


@pytest.mark.parametrize("tilt", [30, 45, 60])
def test_an_oblique_view_keeps_the_ground_at_its_centre_and_boxes_follow_the_pixels(tilt):
    image = np.zeros((400, 400, 3), np.uint8)
    image[190:210, 170:230] = 255  # a car at the view's centre
    image[60:80, 170:230] = 255  # one further up: further away once tilted, so smaller
    m = view_matrix((200, 200), 1.0, 0, False, 400, tilt)
    out = cv2.warpPerspective(image, m, (400, 400), flags=cv2.INTER_NEAREST)
    given = warp_boxes(np.array([[170, 190, 230, 210], [170, 60, 230, 80]], np.float32), m)
    centre, far = _blob_box(out[150:250]) + [0, 150, 0, 150], _blob_box(out[:150])
    assert np.allclose(given[0], centre, atol=2.0) and abs((centre[2] - centre[0]) - 60) <= 2
    assert boxes.iou(given[1:], far[None])[0, 0] >= 0.8 and far[2] - far[0] < 60


def test_random_view_keeps_visible_boxes_and_ignores_cut_ones():
    rng = np.random.default_rng(0)
    image = np.full((600, 800, 3), 90, np.uint8)
    xyxy = np.array([[100, 100, 140, 120], [500, 300, 560, 330]], np.float32)
    for _ in range(50):
        v = random_view(Labelled(image, FrameTruth(xyxy, [1, 2], ["car", "truck"], class_id=[0, 2])), 160, rng)
        assert v.image.shape == (160, 160, 3) and v.image.dtype == np.uint8
        assert ((v.truth.xyxy >= 0) & (v.truth.xyxy <= 160)).all() and set(v.truth.class_id) <= {0, 2}
        assert len(v.truth) + len(v.truth.ignore) <= 2


def _bright_car_frame() -> Labelled:
    """Grey ground (90) with four bright 'cars' (250): one to cut out, one too small, two
    side by side (each the other's neighbour) and one at the frame's edge."""
    image = np.full((300, 400, 3), 90, np.uint8)
    xyxy = np.array([[100, 100, 140, 120], [300, 50, 306, 60], [200, 200, 240, 220], [245, 200, 285, 220],
                     [0, 250, 40, 270]], np.float32)
    for x0, y0, x1, y1 in xyxy.astype(int):
        image[y0:y1, x0:x1] = 250
    return Labelled(image, FrameTruth(xyxy, [1, 2, 3, 4, 5], ["car"] * 5, class_id=[0, 0, 1, 1, 0]))


def test_only_vehicles_with_free_ground_around_them_are_cut_out():
    cut = cut_vehicles([_bright_car_frame()], 10, np.random.default_rng(0))
    assert len(cut) == 1 and cut[0].truth.ids.tolist() == [1]
    x0, y0, x1, y1 = cut[0].box.astype(int)
    assert (cut[0].patch[y0:y1, x0:x1] == 250).all() and (cut[0].patch[:y0] == 90).all()  # its margin: its own ground
    assert (x1 - x0, y1 - y0) == (40, 20) and cut[0].patch.shape[:2] == (20 + 2 * 12, 40 + 2 * 12)


@pytest.mark.parametrize("seed", range(4))
def test_pasted_vehicles_are_labelled_where_their_pixels_land(seed):
    rng = np.random.default_rng(seed)
    cut = cut_vehicles([_bright_car_frame()], 10, rng)
    view = Labelled(np.full((320, 320, 3), 90, np.uint8), FrameTruth(np.zeros((0, 4)), [], []))
    out = paste_vehicles(view, cut, 6, rng)
    assert 1 <= len(out.truth) <= 6 and out.truth.class_id.tolist() == [0] * len(out.truth)
    assert (out.truth.ids == -1).all() and (out.image < 90).any()  # new objects; a shadow fell somewhere
    count, labels, stats, _ = cv2.connectedComponentsWithStats((out.image[..., 0] > 170).astype(np.uint8))
    blobs = np.array([[x, y, x + w, y + h] for x, y, w, h, _ in stats[1:]], np.float32)
    assert len(blobs) == len(out.truth)  # none pasted over another
    iou = boxes.iou(out.truth.xyxy, blobs)
    assert (iou.max(1) >= 0.6).all() and len(set(iou.argmax(1))) == len(blobs)


def test_vehicles_are_pasted_only_into_views_from_straight_above_and_off_the_letterbox():
    rng = np.random.default_rng(1)
    frame = _bright_car_frame()
    cut = cut_vehicles([frame], 10, rng)
    tilted = [random_view(frame, 160, rng, (1, 1), oblique=1.0, cutouts=cut, paste=1.0) for _ in range(10)]
    assert all((v.truth.ids != -1).all() for v in tilted)
    grey = Labelled(np.full((320, 320, 3), 114, np.uint8), FrameTruth(np.zeros((0, 4)), [], []))
    assert len(paste_vehicles(grey, cut, 6, rng).truth) == 0
    above = [random_view(frame, 160, rng, (1, 1), cutouts=cut, paste=1.0) for _ in range(10)]
    assert sum(int((v.truth.ids == -1).sum()) for v in above) >= 10


@pytest.mark.slow
def test_the_shipped_detector_finds_real_vehicles_pasted_into_a_real_frame(monkeypatch):
    """Cut out of KIT MOS frames and pasted into another at 30-60 px and any heading: a
    pasted vehicle looks like a vehicle to the detector, and sits where its box says."""
    seq = open_dataset(need(KIT_MOS))[0]
    frames = [Labelled(cv2.imread(str(f)), t) for f, t in list(zip(seq.frames.files, seq.truth))[:6]]
    rng = np.random.default_rng(0)
    monkeypatch.setattr(augment, "PASTE_SIZES", (30.0, 60.0))
    det, found = OnnxDetector(shipped_model()), []
    for frame in frames[:3]:  # each frame (684x547) whole, as the pipeline sees it
        view = paste_vehicles(frame, cut_vehicles([f for f in frames if f is not frame], 200, rng), 8, rng)
        found.append(recall(det([view.image])[0].xyxy, view.truth.xyxy[view.truth.ids == -1]))
    assert np.mean(found) >= 0.7


def _train_tiny(tmp_path, size: tuple[int, int], frames: int, *options: str):
    """`scope train --target detector` on a tiny procedural set (also its validation set), 128 px
    views: the run folder and the CLI's result."""
    pytest.importorskip("torch")
    from scopecli.data.synth import write_visdrone

    data = tmp_path / "data"
    scene = ProceduralScene(*size, 12, seed=3, size_range=(16, 30), roads=True, frames_hint=frames)
    write_visdrone(data, "a", scene, frames, video=False)
    out = tmp_path / "run"
    result = CliRunner().invoke(main, ["train", "--target", "detector", "--data", str(data), "--val", str(data),
                                       "--output", str(out), "--view", "128", *options, "-q"])
    assert result.exit_code == 0, result.output
    return out, result


@pytest.mark.slow
def test_training_smoke_run_writes_a_model_that_loads(tmp_path):
    out, result = _train_tiny(tmp_path, (320, 240), 4, "--epochs", "2", "--steps-per-epoch", "3", "--batch", "4",
                              "--input-size", "320", "--paste", "0.5")
    record = json.loads(result.stdout.strip().splitlines()[-1])
    assert record["checkpoint"].endswith("epoch-0002.pt") and (out / "training.png").is_file()
    scores = [float(r.split(",")[-1]) for r in (out / "metrics.csv").read_text().splitlines()[1:]]
    best = out / "checkpoints" / "best.pt"
    assert len(scores) == 2 and best.is_file()
    from scopecli.training.checkpoints import load_checkpoint

    model, weights = tmp_path / "det.onnx", tmp_path / "det.pt"
    exported = CliRunner().invoke(main, ["export-onnx", str(best), "-o", str(model), "--weights", str(weights)])
    assert exported.exit_code == 0, exported.output
    assert json.loads(exported.stdout)["agree"] == json.loads(exported.stdout)["checked"]
    det = OnnxDetector(model, conf=0.0)
    assert det.format == "ultralytics" and det.names == ["car", "van", "truck", "bus"] and det.size == (320, 320)
    # the ONNX file computes what the checkpoint's network does, by hand apart from the exporter
    import onnxruntime as ort
    import torch

    from scopecli.training.export import build_model

    net = build_model(load_checkpoint(best, "checkpoint", ("detector",)), best)
    images = torch.from_numpy(np.random.default_rng(2).random((2, 3, 320, 320), np.float32))
    with torch.no_grad():
        expected = net.predict(images).numpy()
    got = ort.InferenceSession(str(model), providers=["CPUExecutionProvider"]).run(None, {"images": images.numpy()})[0]
    assert got.shape == (2, 8, 40 * 40)  # x, y, w, h and 4 class scores per stride-8 cell
    np.testing.assert_allclose(got, expected, rtol=1e-3, atol=1e-3)
    trunk = load_checkpoint(weights, "--trunk", ("detector",))
    assert "optimizer" not in trunk and trunk["validation"]["val_ap50"] == max(scores)
    # resumed with another batch: what it has trained on adds up across both runs
    more = CliRunner().invoke(main, ["train", "--target", "detector", "--data", str(tmp_path / "data"),
                                     "--output", str(tmp_path / "more"), "--epochs", "3", "--steps-per-epoch", "3",
                                     "--batch", "2", "--view", "128",
                                     "--input-size", "320", "--resume", str(out / "checkpoints" / "epoch-0002.pt"), "-q"])
    assert more.exit_code == 0, more.output
    last = load_checkpoint(tmp_path / "more" / "checkpoints" / "epoch-0003.pt", "checkpoint", ("detector",))
    assert (last["steps"], last["views"]) == (9, 2 * 3 * 4 + 3 * 2)


def test_a_smaller_input_on_the_same_tile_trains_on_views_zoomed_by_input_over_tile():
    pytest.importorskip("torch")
    from scopecli.training.hyperparameters import DetectorConfig
    from scopecli.training.train_detector import draw

    image = np.full((600, 800, 3), 90, np.uint8)
    frame = Labelled(image, FrameTruth(np.array([[380, 290, 420, 310]], np.float32), [1], ["car"], class_id=[0]))
    sides = {}
    for tile in (0, 640):  # a tile 640 px a side into a 320 px input: every box half as large
        cfg = DetectorConfig(batch=8, view=160, input_size=320, tile=tile, scale_min=1.0, scale_max=1.0, focus=1.0)
        views = [v for v in draw([[frame]], cfg, np.random.default_rng(0)) if len(v.truth)]
        sides[tile] = np.median([(v.truth.xyxy[0, 2:] - v.truth.xyxy[0, :2]).max() for v in views])
    assert sides[0] == pytest.approx(40, abs=1) and sides[640] == pytest.approx(20, abs=1)


@pytest.mark.slow
def test_a_detector_trained_for_a_larger_tile_keeps_it_through_export(tmp_path):
    """`--tile` is what `scope detect` cuts: validation tiles at it and the exported model says so."""
    out, _ = _train_tiny(tmp_path, (480, 360), 2, "--epochs", "1", "--steps-per-epoch", "2", "--batch", "2",
                         "--input-size", "192", "--tile", "320")
    model = tmp_path / "det.onnx"
    exported = CliRunner().invoke(main, ["export-onnx", str(out / "checkpoints" / "best.pt"), "-o", str(model)])
    assert exported.exit_code == 0, exported.output
    det = OnnxDetector(model)
    assert det.size == (192, 192) and det.tile == (320, 320)


def test_policy_only_options_are_refused_for_the_detector(tmp_path):
    result = CliRunner().invoke(main, ["train", "--target", "detector", "--data", str(tmp_path), "--updates", "5"])
    assert result.exit_code == 2 and "--updates: not a hyperparameter of --target detector" in result.stderr


def test_a_box_labelled_only_not_a_car_trains_the_large_class_the_model_already_favours():
    torch = pytest.importorskip("torch")
    from scopecli.training.train_detector import ANY_LARGE, class_of, loss_fn

    classes = ("car", "van", "truck", "bus")
    assert class_of("other_vehicle", classes) == ANY_LARGE and class_of("minibus", classes) == classes.index("van")
    assert class_of("cyclist", classes) == -1
    view = Labelled(np.zeros((64, 64, 3), np.uint8), FrameTruth([[20, 20, 44, 36]], [1], ["other_vehicle"], class_id=[ANY_LARGE]))
    ys, xs = torch.meshgrid(torch.arange(8.0), torch.arange(8.0), indexing="ij")
    points = (torch.stack([xs.flatten(), ys.flatten()], 1) + 0.5) * 8
    xyxy = torch.cat([points - 10, points + 10], 1)[None]
    for favoured in ("van", "truck", "bus"):
        logits = torch.full((1, 64, len(classes)), -3.0)
        logits[0, :, classes.index(favoured)] = -1.0  # the model leans to this class everywhere
        logits.requires_grad_(True)
        loss, _ = loss_fn(logits, xyxy, points, torch.full((64,), 8.0), [view], classes)
        loss.backward()
        pulled = (logits.grad[0] < 0).any(0)  # a negative gradient raises that class's score
        assert [classes[i] for i in np.flatnonzero(pulled.numpy())] == [favoured]


def test_one_vehicle_class_stands_for_every_vehicle_category_and_nothing_else():
    pytest.importorskip("torch")
    from scopecli.training.train_detector import class_of

    for name in ("car", "Van", "minibus", "truck", "bus", "other_vehicle", "vehicle"):
        assert class_of(name, ("vehicle",)) == 0
    for name in ("cyclist", "pedestrian", "people", "bicycle"):
        assert class_of(name, ("vehicle",)) == -1

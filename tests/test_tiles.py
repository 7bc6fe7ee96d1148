import numpy as np
import pytest

from scopecli.core.detections import Detections
from scopecli.core.errors import ScopeError
from scopecli.core.grid import FULL_FRAME, TileGrid, parse_grid, region
from scopecli.pipeline import GridSpec


def test_1080p_grid_is_square_and_covers_the_frame():
    g = TileGrid(1920, 1080, 2, 3)
    assert g.tile_size == (640, 640)  # 640x540 grown to square, as far as 1080 rows allow
    assert g.tiles[0] == (0, 0, 640, 640)
    assert g.tiles[5] == (1280, 440, 1920, 1080)
    cover = np.zeros((1080, 1920), bool)
    for x0, y0, x1, y1 in g.tiles:
        cover[y0:y1, x0:x1] = True
    assert cover.all()


def test_tiles_are_row_major_and_clamped_to_a_wide_frame():
    g = TileGrid(1284, 377, 2, 3)
    tw, th = g.tile_size
    assert th == 377 and tw == 428  # cannot grow taller than the frame
    xs = [t[0] for t in g.tiles]
    assert xs == [0, 428, 856, 0, 428, 856]


def test_overlap_shares_the_requested_fraction():
    g = TileGrid(3000, 1000, 1, 3, overlap=0.2)
    (a, _, a1, _), (b, _, _, _) = g.tiles[0], g.tiles[1]
    assert (a1 - b) / (a1 - a) == pytest.approx(0.2, abs=0.01)


def test_crop_and_shift_map_tile_boxes_back_to_frame_coordinates():
    g = TileGrid(1920, 1080, 2, 3)
    frame = np.zeros((1080, 1920), np.uint8)
    frame[600:620, 1500:1540] = 255
    crop = g.crop(frame, 5)
    ys, xs = np.nonzero(crop)
    in_tile = Detections([[xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]], [1], [0])
    x0, y0 = g.tiles[5][:2]
    np.testing.assert_allclose(in_tile.shifted(x0, y0).xyxy, [[1500, 600, 1540, 620]])


def test_full_frame_region_and_grid_parsing():
    g = TileGrid(100, 50, 1, 2)
    assert region(g, FULL_FRAME) == (0, 0, 100, 50)
    assert parse_grid("3X4") == (3, 4)
    with pytest.raises(ValueError):
        parse_grid("3by4")


def test_frames_smaller_than_a_tile_are_refused():
    with pytest.raises(ScopeError, match="smaller than 32 px; use a coarser --grid or --policy full-frame"):
        GridSpec(2, 3).build(60, 40, "tiny.mp4")
    with pytest.raises(ScopeError, match=r"1x1 grid, smaller than 32 px; use --policy full-frame$"):
        GridSpec(1, 1).build(16, 16, "small.mp4")  # no grid is coarser than one tile


def test_detections_from_overlapping_tiles_are_merged_once_and_cut_objects_rejoined():
    from scopecli.pipeline import detect_regions

    frame = np.zeros((1080, 1920, 3), np.uint8)
    grid = TileGrid(1920, 1080, 2, 3)  # rows overlap by 200 px (y 440..640)
    whole = np.array([[100, 500, 140, 520]], np.float32)  # inside tiles 0 and 3
    cut = np.array([[620, 100, 660, 120]], np.float32)  # across the border at x = 640

    def truth_in_crop(crops):
        out = []
        for _crop, (x0, y0, x1, y1) in zip(crops, grid.tiles):
            xyxy = []
            for b in np.concatenate([whole, cut]):
                ix0, iy0, ix1, iy1 = max(b[0], x0), max(b[1], y0), min(b[2], x1), min(b[3], y1)
                if ix1 > ix0 and iy1 > iy0:
                    xyxy.append([ix0 - x0, iy0 - y0, ix1 - x0, iy1 - y0])
            out.append(Detections(np.array(xyxy).reshape(-1, 4), np.full(len(xyxy), 0.9), np.zeros(len(xyxy))))
        return out

    found = detect_regions(frame, grid.tiles, truth_in_crop)
    order = np.argsort(found.xyxy[:, 0])
    np.testing.assert_allclose(found.xyxy[order], np.concatenate([whole, cut]))


@pytest.mark.parametrize("size,grid", [((1920, 1080), (2, 3)), ((3840, 2160), (4, 6)), ((1024, 540), (1, 2)),
                                       ((684, 547), (1, 1)), ((1284, 377), (1, 2)), ((1764, 430), (1, 3)),
                                       ((1080, 1920), (3, 2)), ((640, 512), (1, 1))])
def test_auto_grid_gives_native_tiles_of_about_the_detector_input(size, grid):
    from scopecli.core.grid import grid_for

    assert grid_for(*size, (640, 640)) == grid
    tiles = GridSpec(tile=(640, 640)).build(*size, "clip")
    tw, th = tiles.tile_size
    assert (tiles.rows, tiles.cols) == grid
    assert 0.8 * 640 <= max(tw, th) <= 1.25 * 640  # at the detector's scale: never a small tile upscaled


def test_auto_grid_in_detect_follows_the_frame_and_the_detector(tmp_path, detector):
    import json

    from click.testing import CliRunner
    from conftest import scopenet_model, write_video

    from scopecli.cli import main

    clip = write_video(tmp_path / "wide.mp4", frames=2, size=(1024, 540))

    def calls(*args):
        result = CliRunner().invoke(main, ["detect", str(clip), "-o", str(tmp_path / "o"), "--detector", str(detector),
                                           "--no-video", "-q", *map(str, args)])
        assert result.exit_code == 0, result.output
        record = json.loads(result.stdout)
        return record["grid"], record["detector_calls_per_frame"]

    # the test detector's input is 64x64: auto gives tiles of about 64 px
    assert calls("--policy", "tiles") == ("9x16", 144)
    assert calls("--policy", "tiles", "--grid", "1x2") == ("1x2", 2)
    policy = scopenet_model(tmp_path / "p.onnx", np.zeros(7, np.float32), np.zeros((7, 3), np.float32))
    assert calls("--policy", "scopenet", "--policy-model", policy, "--max-look-gap", "0")[0] == "2x3"  # its own grid
    # on its floor: 1024x540 suits it (no upscale for a 64 px input, close to its 16:9 view) ...
    assert calls("--policy", "scopenet", "--policy-model", policy)[0] == "2x3"
    # ... a square clip does not: round-robin:4 on the auto grid runs instead, and the summary says so
    square = write_video(tmp_path / "square.mp4", frames=2, size=(480, 480))
    result = CliRunner().invoke(main, ["detect", str(square), "-o", str(tmp_path / "o"), "--detector", str(detector),
                                       "--no-video", "-q", "--policy", "scopenet", "--policy-model", str(policy)])
    record = json.loads(result.stdout)
    assert record["fallback"] == "round-robin:4" and record["grid"] == "8x8" and "does not suit" in result.stderr


def test_faint_boxes_are_kept_out_of_tile_merging():
    """A box below the detector's calibrated threshold must not stretch a vehicle's box."""
    from scopecli.pipeline import detect_regions

    frame = np.zeros((540, 1280, 3), np.uint8)
    rects = [(0, 0, 640, 540), (640, 0, 1280, 540)]
    car = [600, 100, 640, 120]  # cut by the border at x = 640
    faint = [640, 90, 700, 140]  # a faint box across the border in the next tile

    class Detector:
        calibrated_conf = 0.5

        def __call__(self, crops):
            return [Detections([car], [0.9], [0]), Detections(np.array([faint]) - [640, 0, 640, 0], [0.05], [0])]

    found = detect_regions(frame, rects, Detector())
    np.testing.assert_allclose(found.xyxy[found.confidence >= 0.5], [car])
    Detector.calibrated_conf = 0.0  # a detector without a calibration merges everything, as before
    np.testing.assert_allclose(detect_regions(frame, rects, Detector()).xyxy, [[600, 90, 700, 140]])


@pytest.mark.slow
def test_a_low_threshold_leaves_the_calibrated_boxes_of_tiles_as_they_are():
    """The boxes above the shipped detector's own threshold are the same whether it runs at that
    threshold or far below it (for a precision-recall curve): on a real frame turned by 30
    degrees, whose many tiles' borders cross cars."""
    import cv2

    from scopecli.core.shipped import shipped_model
    from scopecli.detectors.onnx import OnnxDetector
    from scopecli.evaluate.metrics import tiled_detections
    from tests.conftest import SHARED, need

    frame = cv2.imread(str(sorted(need(SHARED / "data" / "aerial-cars" / "dji" / "DJI-00760").rglob("*.jpg"))[0]))
    h, w = frame.shape[:2]
    turned = cv2.warpAffine(frame, cv2.getRotationMatrix2D((w / 2, h / 2), 30, 1.0), (w, h), borderValue=(114,) * 3)
    sure, faint = (OnnxDetector(shipped_model(), conf=c, threads=1) for c in (None, 0.01))
    at_calibrated = tiled_detections(sure, [turned], sure.size)[0]
    below = tiled_detections(faint, [turned], faint.size)[0]
    assert len(below) > 2 * len(at_calibrated) > 0
    top = below[below.confidence >= sure.conf]
    order = lambda d: d.xyxy[np.lexsort(d.xyxy.T[::-1])]  # noqa: E731
    np.testing.assert_allclose(order(top), order(at_calibrated), atol=1e-3)

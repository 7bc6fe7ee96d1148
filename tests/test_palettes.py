"""Thermal palettes (`sources.palettes`): frames a thermal camera recorded black-hot or in false
colour, read back as the white-hot grey the shipped detector knows."""

import json
import shutil

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from conftest import SHARED, need, write_video

from scopecli import api
from scopecli.cli import main
from scopecli.core.errors import ScopeError
from scopecli.sources.frames import ArraySource, open_source
from scopecli.sources.palettes import PALETTES, guess, reader

RAMP = np.tile(np.arange(256, dtype=np.uint8), (8, 1))  # white-hot: cold on the left, hot on the right
# OpenCV's colour maps as palettes of each kind, none of them a table the readings were made from
KINDS = {"ironbow": (cv2.COLORMAP_INFERNO, cv2.COLORMAP_MAGMA, cv2.COLORMAP_HOT),
         "rainbow": (cv2.COLORMAP_JET, cv2.COLORMAP_TURBO)}


def rank_correlation(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(np.argsort(np.argsort(a)), np.argsort(np.argsort(b)))[0, 1])


@pytest.mark.parametrize("palette", list(KINDS))
def test_a_palette_read_back_rises_with_heat_as_white_hot_does(palette):
    for colour_map in KINDS[palette]:
        grey = reader(palette)(cv2.applyColorMap(RAMP, colour_map))
        assert grey.shape == (8, 256) and grey.dtype == np.uint8  # grey, as the training frames are
        heat = grey[0].astype(float)
        assert rank_correlation(heat, np.arange(256)) > 0.95, colour_map
        assert heat[-32:].mean() - heat[:32].mean() > 120, colour_map  # the hot end bright, with contrast
    black_hot = np.dstack([255 - RAMP] * 3)
    np.testing.assert_array_equal(reader("black-hot")(black_hot), RAMP)


def test_a_rainbow_with_black_and_white_ends_keeps_them_cold_and_hot():
    """Where hue means nothing (black, white), brightness says the heat: OpenCV reads black's
    hue as red, which would make the coldest pixels the hottest."""
    # black, dark blue, blue, red, dark red, white (BGR)
    ends = np.array([[[0, 0, 0], [128, 0, 0], [255, 0, 0], [0, 0, 255], [0, 0, 128], [255, 255, 255]]], np.uint8)
    black, dark_blue, blue, red, dark_red, white = reader("rainbow")(ends)[0].astype(int)
    assert black < 30 and dark_blue < blue < 64 and 192 < red < dark_red and white > 225


def test_a_frame_in_a_false_colour_palette_is_named_and_day_video_never_is():
    """Real frames: every RGB frame of the shared sets (day, and made dark or street-lit) and
    the thermal frames in white-hot look like no palette; the thermal frames in OpenCV's
    ironbow-like and rainbow-like maps, saved as JPEG, look like theirs."""
    from scopecli.sources.frames import read_image

    data = need(SHARED / "data")
    day = sorted(p for p in (data / "aerial-cars").rglob("*") if p.suffix.lower() in (".jpg", ".png"))[::2]
    thermal = sorted((data / "hit-uav" / "val").rglob("*.jpg"))[::10]
    assert len(day) > 20 and len(thermal) > 10
    for f in day:
        image = read_image(f)
        dark = (image * 0.3).astype(np.uint8)
        street_lit = np.clip(dark * np.array([0.55, 0.85, 1.3]), 0, 255).astype(np.uint8)
        assert guess(image) is None and guess(dark) is None and guess(street_lit) is None, f
    heat = read_image(thermal[0])[..., :1] / 255.0
    for tint in ((40, 140, 60), (20, 120, 255), (128, 178, 194)):  # one colour in many strengths: grass, sodium, sand
        assert guess((heat * np.array(tint)).astype(np.uint8)) is None, tint
    for f in thermal:
        grey = read_image(f)
        assert guess(grey) is None
        for palette, maps in KINDS.items():
            for colour_map in maps:
                _, jpeg = cv2.imencode(".jpg", cv2.applyColorMap(grey[..., 0], colour_map), [cv2.IMWRITE_JPEG_QUALITY, 85])
                assert guess(cv2.imdecode(jpeg, cv2.IMREAD_COLOR)) == palette, (f, colour_map)


def test_an_unknown_palette_is_refused_by_name_before_the_input_is_opened(tmp_path):
    with pytest.raises(ScopeError, match="palette 'arctic': not one of none, black-hot, ironbow, rainbow, auto"):
        open_source(tmp_path / "missing.mp4", palette="arctic")
    assert reader("none") is None and set(PALETTES) == {"none", "black-hot", "ironbow", "rainbow"}


def test_every_source_reads_its_frames_through_its_palette(tmp_path):
    frame = cv2.applyColorMap(np.tile(RAMP, (8, 1)), cv2.COLORMAP_INFERNO)
    cv2.imwrite(str(tmp_path / "still.png"), frame)
    still = open_source(tmp_path / "still.png", palette="ironbow")
    np.testing.assert_array_equal(next(iter(still)), cv2.cvtColor(reader("ironbow")(frame), cv2.COLOR_GRAY2BGR))
    arrays = ArraySource([frame, frame])
    arrays.palette = "ironbow"
    assert all((f[..., 0] == f[..., 1]).all() for f in arrays)
    np.testing.assert_array_equal(next(iter(open_source(tmp_path / "still.png"))), frame)  # none: as recorded


def ironbow_video(path):
    """A thermal camera's video in an ironbow-like palette (OpenCV's inferno), 6 frames."""
    frames = [cv2.applyColorMap(np.roll(np.tile(RAMP, (48, 1)), 8 * i, axis=1), cv2.COLORMAP_INFERNO) for i in range(6)]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10, (256, 384))
    for f in frames:
        writer.write(f)
    writer.release()
    return frames, path


def test_auto_reads_each_input_of_a_batch_as_its_first_frame_looks(tmp_path):
    _, thermal = ironbow_video(tmp_path / "ironbow.mp4")
    day = write_video(tmp_path / "day.mp4", frames=6)
    result = CliRunner().invoke(main, ["detect", str(thermal), str(day), "-o", str(tmp_path / "out"), "--palette", "auto",
                                       "--save-frames", "--no-video"])
    assert result.exit_code == 0, result.output
    records = [json.loads(line) for line in result.stdout.splitlines()]
    assert [(r["input"], r["palette"]) for r in records] == [(str(thermal), "ironbow"), (str(day), "none")]
    assert "ironbow.mp4: read as ironbow (--palette auto)" in result.stderr and "look like" not in result.stderr
    grey = cv2.imread(str(tmp_path / "out" / "ironbow" / "0000001.jpg")).astype(int)
    colour = cv2.imread(str(tmp_path / "out" / "day" / "0000001.jpg")).astype(int)
    assert np.abs(grey[..., 0] - grey[..., 2]).max() <= 8 and np.abs(colour[..., 0] - colour[..., 2]).mean() > 5
    assert json.loads((tmp_path / "out" / "day.summary.json").read_text())["settings"]["palette"] == "auto"


def test_detect_reads_an_ironbow_video_as_grey_and_records_the_palette(tmp_path):
    """A thermal video in a false-colour palette, through the whole of `scope detect` and the
    Python API: the annotated video shows the frames as the detector saw them, white-hot grey,
    and the summary records the palette, so outputs of another reading are not taken as these."""
    import av

    frames, video = ironbow_video(tmp_path / "ironbow.mp4")
    unread = CliRunner().invoke(main, ["detect", str(video), "-o", str(tmp_path / "as-recorded"), "--no-video"])
    assert unread.exit_code == 0 and "look like a thermal camera's ironbow palette; --palette ironbow" in unread.output
    result = CliRunner().invoke(main, ["detect", str(video), "-o", str(tmp_path / "out"), "--palette", "ironbow"])
    assert result.exit_code == 0 and "palette;" not in result.output, result.output
    summary = json.loads((tmp_path / "out" / "ironbow.summary.json").read_text())
    assert summary["settings"]["palette"] == "ironbow"
    with av.open(str(tmp_path / "out" / "ironbow.mp4")) as out:
        shown = next(out.decode(video=0)).to_ndarray(format="bgr24").astype(int)
    # grey but for the marks drawn on it, where the input was purple to yellow
    assert np.median(np.abs(shown[..., 0] - shown[..., 2])) <= 2
    assert np.median(np.abs(frames[0].astype(int)[..., 0] - frames[0][..., 2])) > 30
    grey = [r.image for r in api.track(frames, palette="ironbow", policy="full-frame")]
    assert len(grey) == 6 and all((g[..., 0] == g[..., 2]).all() for g in grey)


@pytest.mark.slow
def test_thermal_frames_in_other_palettes_score_as_white_hot_once_read_back(tmp_path):
    """Real held-out HIT-UAV frames recorded in other palettes (OpenCV's inferno for ironbow,
    jet for rainbow, inverted for black-hot), saved as JPEG as a camera would: the detector
    sees them as it sees white-hot only when the palette is read back."""
    files = sorted(need(SHARED / "data" / "hit-uav" / "val").glob("*.jpg"))[::4]
    recorded = {"white-hot": None, "black-hot": -1, "ironbow": cv2.COLORMAP_INFERNO, "rainbow": cv2.COLORMAP_JET}
    for name, colour_map in recorded.items():
        folder = tmp_path / name
        folder.mkdir()
        shutil.copy(files[0].parent.parent / "hit-uav.names", folder / "hit-uav.names")
        for f in files:
            grey = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
            image = grey if colour_map is None else 255 - grey if colour_map == -1 else cv2.applyColorMap(grey, colour_map)
            cv2.imwrite(str(folder / f.name), image, [cv2.IMWRITE_JPEG_QUALITY, 90])
            shutil.copy(f.with_suffix(".txt"), folder / f.with_suffix(".txt").name)

    def ap(name: str, palette: str) -> float:
        out = tmp_path / f"eval-{name}-{palette}"
        result = CliRunner().invoke(main, ["eval", "--data", str(tmp_path / name), "--policy", "tiles", "--palette", palette,
                                           "--no-ideal-recall", "-q", "-o", str(out)])
        assert result.exit_code == 0, result.output
        return json.loads((out / "eval.json").read_text())["pipeline"][0]["AP50"]

    white_hot = ap("white-hot", "none")
    assert white_hot > 0.5
    for name in ("black-hot", "ironbow", "rainbow"):
        as_recorded, read_back = ap(name, "none"), ap(name, name)
        assert read_back > as_recorded + 0.03 and read_back >= white_hot - (0.12 if name == "rainbow" else 0.03), \
            (name, as_recorded, read_back, white_hot)

"""Frames of more than 8 bits (a radiometric thermal camera's 16-bit counts, float temperatures):
read through `sources.frames.read_image` into the 8-bit frames every stage takes."""

import json
import shutil

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from conftest import SHARED, need

from scopecli.cli import main
from scopecli.core.errors import ScopeError
from scopecli.sources.frames import LEVELS, STRETCH, ImageFolderSource, open_source, read_image, to_8bit


def counts(grey: np.ndarray, base: float = 30000, span: float = 600, hot: bool = True) -> np.ndarray:
    """A thermal camera's 16-bit counts before its gain: the scene a few hundred counts wide,
    and (`hot`) one pixel in five hundred far hotter (an engine, the sun on glass)."""
    out = base + grey.astype(np.float64) * span / 255
    if hot:
        out.ravel()[::500] = base + 10 * span
    return out.astype(np.uint16)


def test_a_deep_grey_frame_puts_its_percentiles_at_the_training_levels_whatever_its_range():
    ramp = np.tile(np.arange(256, dtype=np.uint8), (64, 1))
    for deep in (counts(ramp), counts(ramp, base=5000, span=200), (ramp * 0.1 + 20.0).astype(np.float32)):
        out = to_8bit(deep)
        assert out.dtype == np.uint8 and out.shape == deep.shape
        np.testing.assert_allclose(np.percentile(out, STRETCH), LEVELS, atol=3)
    assert to_8bit(counts(ramp)).ravel()[::500].min() == 255  # the hot pixels clip; the scene keeps its contrast
    nan = np.full((8, 8), np.nan, np.float32)
    nan[0, :4] = [1, 2, 3, 4]
    assert to_8bit(nan).dtype == np.uint8 and to_8bit(np.full((8, 8), np.nan, np.float32)).max() == 0


def test_read_image_takes_16_bit_and_float_files_and_keeps_8_bit_ones_as_opencv_reads_them(tmp_path):
    ramp = np.tile(np.arange(256, dtype=np.uint8), (64, 1))
    cv2.imwrite(str(tmp_path / "thermal.png"), counts(ramp))
    cv2.imwrite(str(tmp_path / "thermal.tif"), (ramp * 0.1 + 20.0).astype(np.float32))
    colour = np.dstack([ramp, ramp[:, ::-1], np.full_like(ramp, 7)]).astype(np.uint16) * 257
    cv2.imwrite(str(tmp_path / "colour16.png"), colour)
    cv2.imwrite(str(tmp_path / "plain.jpg"), np.dstack([ramp, ramp[:, ::-1], ramp]))
    for name in ("thermal.png", "thermal.tif"):
        image = read_image(tmp_path / name)
        assert image.shape == (64, 256, 3) and image.dtype == np.uint8 and np.ptp(image) > 150, name
    np.testing.assert_array_equal(read_image(tmp_path / "colour16.png"), (colour >> 8).astype(np.uint8))
    np.testing.assert_array_equal(read_image(tmp_path / "plain.jpg"), cv2.imread(str(tmp_path / "plain.jpg")))
    (tmp_path / "broken.png").write_bytes(b"\x89PNG not really")
    with pytest.raises(ScopeError, match="broken.png: not a readable image"):
        read_image(tmp_path / "broken.png")


def test_a_folder_of_16_bit_thermal_frames_scores_near_its_8_bit_frames(tmp_path):
    """Real HIT-UAV frames (held out) written back as 16-bit counts: read by their top byte
    (OpenCV's 16 to 8 bit read) they are one flat grey and nothing is found; stretched, the
    pipeline scores them as it scores the 8-bit frames the camera made."""
    files = sorted(need(SHARED / "data" / "hit-uav" / "val").glob("*.jpg"))[::4]
    folders = {name: tmp_path / name for name in ("eight", "deep", "top-byte")}
    for folder in folders.values():
        folder.mkdir()
        shutil.copy(files[0].parent.parent / "hit-uav.names", folder / "hit-uav.names")
    for f in files:
        shutil.copy(f, folders["eight"] / f.name)
        deep = folders["deep"] / f"{f.stem}.png"
        cv2.imwrite(str(deep), counts(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE), hot=False))
        cv2.imwrite(str(folders["top-byte"] / f"{f.stem}.png"), cv2.imread(str(deep), cv2.IMREAD_COLOR))
        for folder in folders.values():
            shutil.copy(f.with_suffix(".txt"), folder / f.with_suffix(".txt").name)
    spread = [np.diff(np.percentile(next(iter(ImageFolderSource(folders[k]))), STRETCH))[0] for k in ("top-byte", "deep")]
    assert spread[0] <= 3 and spread[1] > 100, spread  # the scene: 2 levels by the top byte, over 100 stretched
    ap = {}
    for name, folder in folders.items():
        out = tmp_path / f"eval-{folder.name}"
        result = CliRunner().invoke(main, ["eval", "--data", str(folder), "--policy", "full-frame", "--no-ideal-recall",
                                           "-q", "-o", str(out)])
        assert result.exit_code == 0, result.output
        ap[name] = json.loads((out / "eval.json").read_text())["pipeline"][0]["AP50"]
    assert ap["top-byte"] < 0.05 and ap["deep"] >= ap["eight"] - 0.05 and ap["eight"] > 0.5, ap


def test_a_16_bit_grey_video_is_stretched_as_its_frames_would_be_as_files(tmp_path):
    """FFV1 keeps a thermal camera's 16-bit grey (gray16le): decoded to BGR by FFmpeg it keeps
    the top byte, one flat grey; the source stretches each frame as `read_image` stretches the
    same counts saved as a 16-bit PNG, pixel for pixel."""
    import av

    ramp = np.tile(np.arange(256, dtype=np.uint8), (64, 1))
    frames = [counts(np.roll(ramp, 8 * i, axis=1)) for i in range(3)]
    with av.open(str(tmp_path / "thermal.mkv"), "w") as out:
        stream = out.add_stream("ffv1", rate=25)
        stream.width, stream.height, stream.pix_fmt = 256, 64, "gray16le"
        for f in frames:
            out.mux(stream.encode(av.VideoFrame.from_ndarray(f, format="gray16le")))
        out.mux(stream.encode())
    decoded = list(open_source(tmp_path / "thermal.mkv"))
    assert len(decoded) == 3
    for i, (f, got) in enumerate(zip(frames, decoded)):
        cv2.imwrite(str(tmp_path / f"{i}.png"), f)
        np.testing.assert_array_equal(got, read_image(tmp_path / f"{i}.png"))
    assert np.diff(np.percentile(decoded[0], STRETCH))[0] > 100

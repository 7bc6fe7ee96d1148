"""The frames themselves, as JPEG images named as the COCO file names them: with
`--save-frames`, `<name>/0000001.jpg` ... beside `<name>.coco.json` make a COCO dataset that
FiftyOne, CVAT or pycocotools open with its images."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2

from scopecli.core.files import temporary_name
from scopecli.core.result import FrameResult
from scopecli.writers.base import Clip

JPEG_QUALITY = 95


def frame_file(index: int) -> str:
    """The file name of the frame at 0-based source `index`: 1-based, seven digits."""
    return f"{index + 1:07d}.jpg"


class FramesWriter:
    """Frames into a hidden temporary folder beside the target folder, renamed on commit.
    The frames are saved as decoded, before any annotation is drawn."""

    def __init__(self, target: Path) -> None:
        self.target = target
        self.temp = temporary_name(target)
        self.temp.mkdir()

    @classmethod
    def open(cls, target: Path, clip: Clip) -> FramesWriter:
        return cls(target)

    def write(self, result: FrameResult) -> None:
        file = self.temp / frame_file(result.index)
        if not cv2.imwrite(str(file), result.image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]):
            raise OSError(f"{file.name} could not be written")

    def finish(self) -> list[tuple[Path, Path]]:
        return [(self.temp, self.target)]

    def abort(self) -> None:
        shutil.rmtree(self.temp, ignore_errors=True)

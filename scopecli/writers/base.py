"""What every writer is: a target file, fed one frame's result at a time.

Writers append as frames arrive (memory stays flat however long the video) into a hidden
temporary file beside the target (`scopecli.core.files`). `finish()` completes the temporary
file(s) and returns (temporary, target) pairs for the caller to publish together with the
other writers' files; `abort()` removes them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from scopecli.core.files import AtomicFile
from scopecli.core.result import FrameResult
from scopecli.writers.encoder import Encoding


@dataclass(frozen=True)
class Clip:
    """What a writer may need to know of the input besides its frames."""

    name: str  # the input's name (the outputs' stem)
    names: list[str]  # class names, indexed by class_id
    width: int
    height: int
    fps: float
    video_width: int | None = None  # the annotated video's largest width; None or 0: the frames'
    encoding: Encoding = Encoding()  # the annotated video's codec, quality and speed


class Writer(Protocol):
    target: Path

    def write(self, result: FrameResult) -> None: ...

    def finish(self) -> list[tuple[Path, Path]]:
        """Complete the temporary file(s); (temporary, target) pairs ready to rename."""

    def abort(self) -> None: ...


class LineWriter:
    """Shared base of the text formats: one line per track per frame."""

    def __init__(self, target: Path) -> None:
        self.file = AtomicFile(target)

    @classmethod
    def open(cls, target: Path, clip: Clip) -> LineWriter:
        return cls(target)

    @property
    def target(self) -> Path:
        return self.file.target

    def flush(self) -> None:
        self.file.handle.flush()

    def finish(self) -> list[tuple[Path, Path]]:
        return self.file.finish()

    def abort(self) -> None:
        self.file.abort()


def xywh(xyxy: np.ndarray) -> np.ndarray:
    return np.concatenate([xyxy[:, :2], xyxy[:, 2:] - xyxy[:, :2]], 1)

"""The writers: one module per output format, one registry entry each.

A new format is a module with a class that follows `base.Writer` (and an `open(target, clip)`
class method) plus one entry in `WRITERS`: `scope detect` gets its `--NAME/--no-NAME` flag,
its file name and its place in the summary from that entry.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from scopecli.writers.background import BackgroundWriters
from scopecli.writers.base import Clip, Writer
from scopecli.writers.coco import COCO_SUFFIX, CocoWriter
from scopecli.writers.encoder import VideoEncoderError
from scopecli.writers.frames import FramesWriter
from scopecli.writers.mot import MotWriter
from scopecli.writers.video import VideoWriter
from scopecli.writers.visdrone import VisDroneWriter

log = logging.getLogger("scope")


@dataclass(frozen=True)
class Output:
    suffix: str  # the file's name is the input's name plus this
    help: str  # the help of its --NAME/--no-NAME flag
    open: Callable[[Path, Clip], Writer]
    default: bool = True  # written unless --no-NAME
    flag: str | None = None  # the flag's NAME, where it is not the key


WRITERS: dict[str, Output] = {
    "mot": Output(".mot.txt", "Write <name>.mot.txt.", MotWriter.open),
    "visdrone": Output(".visdrone.txt", "Write <name>.visdrone.txt.", VisDroneWriter.open),
    "coco": Output(COCO_SUFFIX, "Write <name>.coco.json.", CocoWriter.open),
    # before the video: it draws on the frame when it keeps the frame's size
    "frames": Output("", "Save each frame as <name>/0000001.jpg ..., the images <name>.coco.json names.",
                     FramesWriter.open, default=False, flag="save-frames"),
    "video": Output(".mp4", "Write the annotated <name>.mp4.", VideoWriter.open),
}


def open_writers(targets: dict[str, Path], clip: Clip) -> BackgroundWriters:
    """The per-frame writers for these targets, on a background thread (targets that are no
    writer's, the summary, are the caller's). Where the video encoder cannot take these frames
    (too wide for the codec), the video is left out with a warning and the
    box files are still written; `targets` loses its "video" entry then."""
    writers: list[Writer] = []
    try:
        for key, path in list(targets.items()):
            if key not in WRITERS:
                continue
            try:
                writers.append(WRITERS[key].open(path, clip))
            except VideoEncoderError as exc:
                log.warning(f"{clip.name}: {exc}; writing no video, the box files still")
                del targets[key]
    except BaseException:
        for writer in writers:
            writer.abort()
        raise
    return BackgroundWriters(writers)

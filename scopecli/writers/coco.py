"""COCO files: the frames as images, the tracks as scored annotations."""

from __future__ import annotations

import json
from pathlib import Path
from typing import IO

from scopecli.core.files import AtomicFile
from scopecli.core.result import FrameResult
from scopecli.writers.base import Clip, xywh
from scopecli.writers.frames import frame_file

COCO_SUFFIX = ".coco.json"


class CocoWriter:
    """A COCO dataset: one image per frame, the tracks as annotations in results form
    (`score`, `track_id`), so `COCO(path)` loads it and `loadRes(d["annotations"])` scores it.
    Each annotation has an empty `segmentation`, as tools that read COCO boxes expect. The image
    `file_name`s (`<name>/<frame:07d>.jpg`, `name` the outputs' name) are the files
    `--save-frames` writes; without it they are virtual, naming the video and the 1-based frame.

    Images and annotations stream into two temporary parts, joined by `finish`.
    """

    def __init__(self, target: Path, names: list[str], width: int, height: int, video: str) -> None:
        self.target, self.names, self.size, self.video = target, names, (width, height), video
        self.images = AtomicFile(target.with_name(target.name + ".images"))
        self.annotations = AtomicFile(target.with_name(target.name + ".annotations"))
        self.joined: AtomicFile | None = None
        self.next_id = 1

    @classmethod
    def open(cls, target: Path, clip: Clip) -> CocoWriter:
        return cls(target, clip.names, clip.width, clip.height, target.name.removesuffix(COCO_SUFFIX))

    def write(self, result: FrameResult) -> None:
        image_id = result.index + 1
        sep = "," if image_id > 1 else ""
        self.images.handle.write(sep + json.dumps({
            "id": image_id, "file_name": f"{self.video}/{frame_file(result.index)}",
            "width": self.size[0], "height": self.size[1], "frame_index": result.index,
        }))
        t = result.tracks
        for tid, (x, y, w, h), conf, cls in zip(t.tracker_id, xywh(t.xyxy), t.confidence, t.class_id):
            self.annotations.handle.write(("," if self.next_id > 1 else "") + json.dumps({
                "id": self.next_id, "image_id": image_id, "category_id": int(cls) + 1,
                "bbox": [round(float(v), 2) for v in (x, y, w, h)], "area": round(float(w * h), 2),
                "iscrowd": 0, "segmentation": [], "score": round(float(conf), 4), "track_id": int(tid),
            }))
            self.next_id += 1

    def finish(self) -> list[tuple[Path, Path]]:
        self.joined = out = AtomicFile(self.target)
        try:
            for part in (self.images, self.annotations):
                part.handle.close()
            categories = [{"id": i + 1, "name": n} for i, n in enumerate(self.names)]
            out.handle.write('{"info": {"description": "scope detect results", "video": %s}, "images": ['
                             % json.dumps(self.video))
            _append(out.handle, self.images.temp)
            out.handle.write('], "annotations": [')
            _append(out.handle, self.annotations.temp)
            out.handle.write('], "categories": %s}\n' % json.dumps(categories))
            pairs = out.finish()
        finally:
            self.images.abort()
            self.annotations.abort()
        return pairs

    def abort(self) -> None:
        for part in (self.images, self.annotations, self.joined):
            if part is not None:
                part.abort()


def _append(dst: IO, src: Path) -> None:
    with open(src) as f:
        while chunk := f.read(1 << 20):
            dst.write(chunk)

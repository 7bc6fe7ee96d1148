"""Annotated sequences: frames plus ground-truth boxes with track ids, from three layouts.

- VisDrone-VID / VisDrone-MOT: `sequences/<seq>/0000001.jpg`, `annotations/<seq>.txt`
  (`frame,id,left,top,w,h,score,category,truncation,occlusion`). Category 0 (ignored region),
  category 11 (others) and score 0 become ignore regions: boxes covered at least half by
  them are not scored, as in the official toolkit.
- MOTChallenge: `<seq>/img1/*.jpg`, `<seq>/gt/gt.txt`, `<seq>/seqinfo.ini`.
- YOLO-labelled image sequences: `*.jpg|png` with same-name `.txt` (`class cx cy w h`,
  normalised) and a `.names` file. These carry no track ids: ids are assigned by associating
  the boxes of consecutive frames, and `Sequence.ids_assigned` says so.

Every reader names file and line for a malformed line, and warns (never silently) when it
clips a box to the image or drops a box with no area.
"""

from __future__ import annotations

import configparser
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scopecli.core import boxes
from scopecli.core.errors import ScopeError
from scopecli.core.files import read_lines
from scopecli.core.truth import FrameTruth
from scopecli.sources.frames import IMAGE_SUFFIXES, ImageFolderSource

log = logging.getLogger("scope")

VISDRONE_NAMES = ["ignored", "pedestrian", "people", "bicycle", "car", "van", "truck", "tricycle",
                  "awning-tricycle", "bus", "motor", "others"]
VISDRONE_IGNORE = {0, 11}
MOT_NAMES = ["", "pedestrian", "person_on_vehicle", "car", "bicycle", "motorbike", "non_mot_vehicle",
             "static_person", "distractor", "occluder", "occluder_on_ground", "occluder_full", "reflection"]


@dataclass
class Sequence:
    name: str
    frames: ImageFolderSource
    truth: list[FrameTruth]
    ids_assigned: bool = False  # True when ids come from association, not from the annotations

    @property
    def categories(self) -> set[str]:
        return {str(c) for t in self.truth for c in t.category}

    def select(self, categories: list[str] | None) -> Sequence:
        """Keep only boxes of these categories (case-insensitive); None keeps all."""
        if not categories:
            return self
        wanted = {c.lower() for c in categories}
        unknown = wanted - {c.lower() for c in self.categories}
        if unknown == wanted:
            raise ScopeError(f"{self.name}: none of the categories {', '.join(sorted(wanted))} occur "
                             f"(it has {', '.join(sorted(self.categories))})")
        truth = [t[np.array([str(c).lower() in wanted for c in t.category], dtype=bool)] for t in self.truth]
        return Sequence(self.name, self.frames, truth, self.ids_assigned)


def read_rows(path: Path, fields: int, sep: str | None = ",",
              integers: tuple[int, ...] = (0, 1)) -> list[tuple[int, list[float]]]:
    """(line number, values) of each non-empty line with at least `fields` finite numbers,
    those at `integers` (frame, id, class) whole."""
    raw = path.read_bytes()
    try:
        lines = raw.decode("utf-8").splitlines()
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise ScopeError(f"{path}:{line}: not UTF-8 text") from None
    out = []
    for lineno, line in enumerate(lines, 1):
        text = line.strip().rstrip(",")
        if not text:
            continue
        parts = text.split(sep) if sep else text.split()
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise ScopeError(f"{path}:{lineno}: not numbers: {line.strip()[:80]!r}") from None
        if len(values) < fields:
            raise ScopeError(f"{path}:{lineno}: expected {fields} values, got {len(values)}: {line.strip()[:80]!r}")
        if not all(math.isfinite(v) for v in values):
            raise ScopeError(f"{path}:{lineno}: NaN or infinite value: {line.strip()[:80]!r}")
        fractional = [i + 1 for i in integers if i < len(values) and not values[i].is_integer()]
        if fractional:
            raise ScopeError(f"{path}:{lineno}: field {fractional[0]} must be a whole number "
                             f"(frame, id or class): {line.strip()[:80]!r}")
        out.append((lineno, values))
    return out


def _clip_box(xyxy: list[float], width: int, height: int, where: str) -> list[float] | None:
    x0, y0, x1, y1 = xyxy
    if x1 <= x0 or y1 <= y0:
        log.warning(f"{where}: box has no area; dropped")
        return None
    clipped = boxes.clip_xyxy(np.array([xyxy], np.float64), width, height)[0].tolist()
    if clipped != [x0, y0, x1, y1]:
        if clipped[2] <= clipped[0] or clipped[3] <= clipped[1]:
            log.warning(f"{where}: box lies outside the {width}x{height} image; dropped")
            return None
        if max(abs(a - b) for a, b in zip(clipped, xyxy)) > 2:
            log.warning(f"{where}: box extends outside the {width}x{height} image; clipped")
    return clipped


class _Collector:
    """Builds per-frame truth from annotation rows."""

    def __init__(self, count: int, source: Path, width: int, height: int) -> None:
        self.count, self.source, self.size = count, source, (width, height)
        self.boxes: list[list] = [[] for _ in range(count)]
        self.ignore: list[list] = [[] for _ in range(count)]

    def add(self, lineno: int, frame: int, tid: int, ltwh: list[float], category: str, ignored: bool) -> None:
        where = f"{self.source}:{lineno}"
        if not 1 <= frame <= self.count:
            raise ScopeError(f"{where}: frame {frame} but the sequence has {self.count} images")
        x, y, w, h = ltwh
        box = _clip_box([x, y, x + w, y + h], *self.size, where)
        if box is not None:
            (self.ignore if ignored else self.boxes)[frame - 1].append((box, tid, category))

    def truth(self) -> list[FrameTruth]:
        out = []
        for kept, ignored in zip(self.boxes, self.ignore):
            t = FrameTruth(np.array([b for b, _, _ in kept], np.float32).reshape(-1, 4),
                           np.array([i for _, i, _ in kept], np.int64),
                           np.array([c for _, _, c in kept], dtype=object),
                           np.array([b for b, _, _ in ignored], np.float32).reshape(-1, 4))
            out.append(_drop_ignored(t))
        return out


def _drop_ignored(t: FrameTruth) -> FrameTruth:
    """Boxes covered at least half by ignore regions are not scored."""
    if not len(t.ignore) or not len(t.xyxy):
        return t
    covered = np.zeros(len(t.xyxy), dtype=bool)
    for region in t.ignore:
        covered |= boxes.containment(t.xyxy, tuple(region)) >= 0.5
    return t[~covered]


def read_visdrone(root: Path, seq: str) -> Sequence:
    frames = ImageFolderSource(root / "sequences" / seq)
    ann = root / "annotations" / f"{seq}.txt"
    if not ann.is_file():
        raise ScopeError(f"{ann}: annotation file missing for sequence {seq}")
    c = _Collector(frames.count, ann, frames.width, frames.height)
    for lineno, v in read_rows(ann, 8, integers=(0, 1, 7)):
        category, score = int(v[7]), v[6]
        if not 0 <= category < len(VISDRONE_NAMES):
            raise ScopeError(f"{ann}:{lineno}: category {category} is not a VisDrone category (0..11)")
        c.add(lineno, int(v[0]), int(v[1]), v[2:6], VISDRONE_NAMES[category], category in VISDRONE_IGNORE or score == 0)
    return Sequence(seq, frames, c.truth())


def read_mot(folder: Path) -> Sequence:
    ini = folder / "seqinfo.ini"
    info = configparser.ConfigParser()
    try:
        info.read(ini, encoding="utf-8")
    except (configparser.Error, UnicodeDecodeError) as exc:
        raise ScopeError(f"{ini}: not a MOTChallenge seqinfo.ini ({str(exc).splitlines()[0][:100]})") from None
    section = info["Sequence"] if info.has_section("Sequence") else {}
    try:
        fps = float(section.get("frameRate", 30))
    except ValueError:
        raise ScopeError(f"{ini}: frameRate {section.get('frameRate')!r} is not a number") from None
    if not (math.isfinite(fps) and fps > 0):
        raise ScopeError(f"{ini}: frameRate {section.get('frameRate')!r} must be a positive number")
    frames = ImageFolderSource(folder / section.get("imDir", "img1"), fps)
    gt = folder / "gt" / "gt.txt"
    c = _Collector(frames.count, gt, frames.width, frames.height)
    for lineno, v in read_rows(gt, 6, integers=(0, 1, 7)):
        cls = int(v[7]) if len(v) > 7 else 1
        name = MOT_NAMES[cls] if 0 < cls < len(MOT_NAMES) else f"class{cls}"
        considered = v[6] != 0 if len(v) > 6 else True
        c.add(lineno, int(v[0]), int(v[1]), v[2:6], name, not considered)
    return Sequence(folder.name, frames, c.truth())


def find_names(folder: Path) -> list[str] | None:
    """A `.names` file in the folder or up to two folders above it."""
    for parent in [folder, *list(folder.parents)[:2]]:
        found = sorted(parent.glob("*.names"))
        if found:
            return read_lines(found[0], "class names, one a line")
    return None


def associate_ids(truth: list[FrameTruth], min_iou: float = 0.3) -> None:
    """Give boxes of consecutive frames the same id when they overlap (optimal assignment)."""
    next_id = 1
    previous = FrameTruth.empty()
    for t in truth:
        ids = np.zeros(len(t.xyxy), np.int64)
        rows, cols = boxes.match(previous.xyxy, t.xyxy, min_iou)
        ids[cols] = previous.ids[rows]
        fresh = ids == 0
        ids[fresh] = np.arange(next_id, next_id + fresh.sum())
        next_id += int(fresh.sum())
        t.ids = ids
        previous = t


def _yolo_truth(label: Path, width: int, height: int, names: list[str] | None) -> FrameTruth:
    c = _Collector(1, label, width, height)
    for lineno, v in read_rows(label, 5, sep=None, integers=(0,)):
        cls = int(v[0])
        if names is not None and not 0 <= cls < len(names):
            raise ScopeError(f"{label}:{lineno}: class {cls} is not in the names file ({len(names)} names)")
        cx, cy, w, h = v[1] * width, v[2] * height, v[3] * width, v[4] * height
        c.add(lineno, 1, 0, [cx - w / 2, cy - h / 2, w, h], names[cls] if names else f"class{cls}", False)
    return c.truth()[0]


def read_labels_file(label: Path, width: int, height: int, names: list[str] | None) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (xyxy pixels) and category names of one YOLO label file over a width x height image."""
    if not label.is_file():
        raise ScopeError(f"{label}: no such label file")
    t = _yolo_truth(label, width, height, names)
    return t.xyxy, t.category


def read_yolo(folder: Path, names: list[str] | None = None) -> Sequence:
    frames = ImageFolderSource(folder)
    names = names or find_names(folder)
    truth = []
    for image in frames.files:
        label = image.with_suffix(".txt")
        if not label.is_file():
            log.warning(f"{label}: no label file for {image.name}; frame has no objects")
            truth.append(FrameTruth.empty())
            continue
        truth.append(_yolo_truth(label, frames.width, frames.height, names))
    associate_ids(truth)
    return Sequence(folder.name, frames, truth, ids_assigned=True)


def _is_yolo(folder: Path) -> bool:
    return any(p.suffix.lower() in IMAGE_SUFFIXES and p.with_suffix(".txt").is_file() for p in folder.iterdir())


def open_dataset(path: str | Path) -> list[Sequence]:
    """Every annotated sequence under `path`, whichever layout it has."""
    root = Path(path)
    if not root.is_dir():
        raise ScopeError(f"{root}: no such folder")
    if (root / "sequences").is_dir() and (root / "annotations").is_dir():
        return [read_visdrone(root, s.name) for s in sorted((root / "sequences").iterdir()) if s.is_dir()]
    if (root / "gt" / "gt.txt").is_file():
        return [read_mot(root)]
    if _is_yolo(root):
        return [read_yolo(root)]
    children = sorted(p for p in root.iterdir() if p.is_dir())
    found = [s for child in children for s in _open_child(child)]
    if not found:
        raise ScopeError(f"{root}: no annotated sequences (VisDrone, MOTChallenge or YOLO layout) found")
    return found


def _open_child(child: Path) -> list[Sequence]:
    if (child / "gt" / "gt.txt").is_file():
        return [read_mot(child)]
    if _is_yolo(child):
        return [read_yolo(child)]
    if (child / "sequences").is_dir() or any(p.is_dir() for p in child.iterdir()):
        try:
            return open_dataset(child)
        except ScopeError:
            return []
    return []

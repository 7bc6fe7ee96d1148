"""The batch runner of `scope detect`: inputs -> output names -> one pipeline run each -> the
outputs of each input committed together. Every rule about the user's files lives here.

- **Names.** An input's outputs are `<name><suffix>` in the output folder. The name is the
  input's own (file stem, folder name) or, where that is taken, the first of
  `<parent>_<name>`, `<name>-2`, `<name>-3`, ... that no other input of the batch holds and
  whose files in the folder are either absent or were written by scope for this same input
  (its summary records the input's path). So nothing scope did not write for this input is
  ever replaced, and the same batch run again gets the same names. An output that would
  replace an input of the batch stops the batch before any frame is read.
- **Skipping** (`--skip-existing`): only when every requested output exists and the summary
  says ok for this input, unchanged (path, size, modification time), run with the same
  models (sha256) and the same options. Anything else is run again.
- **Commit.** Each input's files are written under temporary names and renamed into place
  together once all are complete, the summary last: a failed input (a full disk, a crash)
  leaves the folder as it was, and its JSON line on stdout says why. A decode error midway
  keeps the frames done (status "partial"). Temporary files of processes that died are
  swept when a batch starts; SIGTERM is handled as Ctrl-C (`Interrupt`).
- **Live inputs** (streams, cameras) have no end of their own: Ctrl-C or SIGTERM ends one
  like an end of stream, its outputs committed (`"ended": "interrupted"`), and stops the batch.
  A lost connection is tried again (`reconnect`), then ends the input as "partial".
"""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import json
import logging
import os
import re
import shutil
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from scopecli import pipeline
from scopecli.core.errors import DecodeError, ScopeError
from scopecli.core.files import PARTIAL, fit_name
from scopecli.core.redact import redact, redact_all
from scopecli.options import SUMMARY
from scopecli.policies.base import Policy
from scopecli.sources.frames import FrameSource, frame_span, is_stream, open_source, source_name
from scopecli.sources.palettes import AUTO, NONE
from scopecli.tracking.tracker import Tracker
from scopecli.writers import WRITERS, Clip, open_writers
from scopecli.writers.encoder import Encoding

log = logging.getLogger("scope")
STILLS_SHARE = 0.5  # an input with this share of its frames cuts or more is stills, as a lone image is (`_hint_still`)

# every output's file name: the input's name plus this
OUTPUT_SUFFIXES = {**{k: w.suffix for k, w in WRITERS.items()}, SUMMARY: ".summary.json"}


@dataclass
class Stages:
    """What every input of a batch runs through. Policies and trackers hold per-video state,
    so each input gets fresh ones from the factories."""

    detector: Callable
    names: list[str]  # the detector's output classes
    make_policy: Callable[[], Policy]
    make_tracker: Callable[[], Tracker]
    grid: pipeline.GridSpec
    obs_size: tuple[int, int]
    fps: float | None = None
    video_width: int | None = None  # the annotated video's largest width (None or 0: the frames')
    span: tuple[float, float | None, int | None] = (0.0, None, None)  # --start, --end (s), --max-frames
    encoding: Encoding = Encoding()  # the annotated video's codec, quality and speed
    reconnect: int = 0  # times a stream that fails is opened again before it counts as lost
    palette: str = NONE  # the thermal palette of the inputs (`sources.palettes`)
    flow: bool | None = None  # the flow thread (`pipeline.results`); None: where the process has the cores

    def clip(self, source: FrameSource) -> Clip:
        """What the writers of this source's outputs need to know of it."""
        return Clip(source.name, self.names, source.width, source.height, source.fps, self.video_width, self.encoding)


def counted(n: int, noun: str) -> str:
    """'1 frame', '2 frames': the run log reads as English at any count."""
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def _hint_still(path: str, stats: pipeline.RunStats) -> None:
    """A lone image sees what its one frame's budget pays for (one tile and the whole frame,
    downsampled): there are no frames after it to spread looks over, so say how to see it all.
    So does a folder of stills, or of frames too far apart to track between, where most frames
    are cuts, each seen so (DJI-00760's 11 frames: AP@0.5 0.811 by default, 0.919 with `tiles`)."""
    rows, cols = (int(n) for n in stats.grid.split("x")) if stats.grid else (1, 1)
    if stats.detector_calls >= rows * cols * stats.frames:
        return
    if stats.frames == 1:
        log.warning(f"{path}: one frame, looked at with {stats.detector_calls} of its {rows * cols} tiles' calls; "
                    "--policy tiles looks at every tile")
    elif stats.cuts >= STILLS_SHARE * stats.frames:
        log.warning(f"{path}: {stats.cuts} of its {stats.frames} frames are cuts (unrelated stills, or frames too far "
                    f"apart to track between), each seen whole, downsampled: {stats.detector_calls} calls where "
                    f"its {rows * cols} tiles a frame make {rows * cols * stats.frames}; --policy tiles looks at every tile")


@dataclass
class Item:
    """One input of the batch and the files it will write."""

    path: str  # as given
    targets: dict[str, Path]  # empty for an input that does not exist (it fails in its turn)


def sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            digest.update(chunk)
    return digest.hexdigest()


def identity(path: Path | str) -> dict[str, object]:
    """What says an input is the same one: its real path and, for a file, size and mtime; a
    stream's URL or camera."""
    if isinstance(path, str) and is_stream(path):
        return {"path": redact(path)}
    real = Path(path).resolve()
    if real.is_file():
        st = real.stat()
        return {"path": str(real), "size": st.st_size, "mtime_ns": st.st_mtime_ns}
    return {"path": str(real)}


def summary_text(record: dict[str, object]) -> str:
    return json.dumps(redact_all(record), indent=2) + "\n"


def file_facts(path: Path) -> dict[str, object]:
    """Bytes and sha256 of a file (a folder: its file count), as a summary records each output."""
    if path.is_dir():
        return {"files": sum(1 for f in path.iterdir() if f.is_file())}
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return {"bytes": path.stat().st_size, "sha256": digest.hexdigest()}


def summary_file(targets: dict[str, Path], record: dict[str, object]) -> dict[Path, Callable]:
    """The summary as `commit` writes it last: the record, and the size and hash of every
    other output as completed, so that `--skip-existing` can tell a file changed since."""
    if SUMMARY not in targets:
        return {}
    return {targets[SUMMARY]: lambda pairs: summary_text({**record, "files": {t.name: file_facts(tmp) for tmp, t in pairs}})}


def _read_summary(path: Path) -> dict | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's process
    return True


def sweep_partials(folder: Path, settle: float = 0.0) -> int:
    """Remove temporary files that processes which no longer run left in `folder`. With
    `settle`, go on for up to that many seconds while other processes' files remain: workers
    that were just told to stop (a cancelled Ray task) may still be exiting."""
    removed, deadline = 0, time.monotonic() + settle
    while True:
        left = 0
        for file in folder.glob(f".*{PARTIAL}*"):
            found = re.search(re.escape(PARTIAL) + r"(\d+)", file.name)
            if not found or int(found.group(1)) == os.getpid():
                continue
            if _alive(int(found.group(1))):
                left += 1
            elif file.is_dir() and not file.is_symlink():  # --save-frames' folder
                shutil.rmtree(file, ignore_errors=True)
                removed += 1
            else:
                file.unlink(missing_ok=True)
                removed += 1
        if not left or time.monotonic() >= deadline:
            break
        time.sleep(0.1)
    if removed:
        log.info(f"{folder}: removed {removed} unfinished file(s) of earlier runs that did not end")
    return removed


class Batch:
    """One `detect` invocation: the stages, the output folder, and the rules above."""

    def __init__(self, output: Path, stages: Stages, outputs: list[str], settings: dict[str, object],
                 skip_existing: bool = False, quiet: bool = False, interrupt: Interrupt | None = None,
                 sweep: bool = True) -> None:
        self.output, self.stages, self.outputs = output, stages, outputs
        self.settings, self.skip_existing, self.quiet = settings, skip_existing, quiet
        self.interrupt = interrupt or Interrupt()
        self.on_frame: Callable[[int], object] | None = None  # called with the frame count after each frame
        if sweep:
            sweep_partials(output)

    def _targets(self, name: str) -> dict[str, Path]:
        return {k: self.output / f"{name}{OUTPUT_SUFFIXES[k]}" for k in self.outputs}

    def _owned(self, name: str, input_path: str) -> bool:
        """Whether every file of `name` in the folder is absent or scope's for this input."""
        targets = self._targets(name)
        summary = _read_summary(self.output / f"{name}{OUTPUT_SUFFIXES[SUMMARY]}") or {}
        source = summary.get("source")
        if isinstance(source, dict) and source.get("path") == input_path:
            return True
        return not any(p.exists() or p.is_symlink() for p in targets.values())

    def plan(self, paths: list[str]) -> list[Item]:
        """Name every input's outputs before any frame is read (see the module's rules)."""
        inputs = {Path(p).resolve() for p in paths if Path(p).exists()}
        held: dict[str, str] = {}  # name -> real path of the input holding it
        items = []
        for path in paths:
            source = Path(path)
            stream = is_stream(path)
            if not stream and not source.exists():
                items.append(Item(path, {}))
                continue
            real, own = (redact(path), source_name(path)) if stream else (str(source.resolve()), source_name(source))
            first = self._targets(own)
            hit = next((k for k, p in first.items() if p.resolve() in inputs), None)
            if hit is not None:
                raise ScopeError(f"{path}: its {hit} output {first[hit]} would replace an input; "
                                 f"choose another -o folder{' or --no-video' if hit == 'video' else ''}")
            parent = "" if stream else source.resolve().parent.name
            short = fit_name(own)  # a name the file system can hold with its temporary names
            candidates = itertools.chain([short], [fit_name(f"{parent}_{own}")] if parent else [],
                                         (f"{short}-{k}" for k in itertools.count(2)))
            name = next(n for n in candidates if held.get(n, real) == real and self._owned(n, real))
            if name == short != own:
                log.warning(f"{path}: the name is too long for its output files; writing {name}.*")
            elif name != own:
                log.warning(f"{path}: {own}.* is taken (by another input or by files scope did not write for "
                            f"this one); writing {name}.*")
            held[name] = real
            items.append(Item(path, self._targets(name)))
        return items

    def fingerprint(self, source: Path | str) -> dict[str, object]:
        return {"source": identity(source), "settings": self.settings}

    def _complete(self, item: Item, fingerprint: dict[str, object]) -> bool:
        summary = _read_summary(item.targets[SUMMARY]) if SUMMARY in item.targets else None
        if summary is None or summary.get("status") != "ok":
            return False
        if not all(summary.get(k) == v for k, v in fingerprint.items()):
            return False
        files = summary.get("files") if isinstance(summary.get("files"), dict) else {}
        outputs = [p for k, p in item.targets.items() if k != SUMMARY]
        return all(p.exists() and p.name in files and file_facts(p) == files[p.name] for p in outputs)

    def run(self, items: list[Item]) -> Iterator[dict[str, object]]:
        """Every input in turn, here (`cluster.run` is the other executor)."""
        for item in items:
            yield self.process(item)

    def skip_record(self, item: Item, fingerprint: dict[str, object] | None = None) -> dict[str, object] | None:
        """The record of an input `--skip-existing` skips, else None. A stream or camera is
        never skipped: what it shows now is not what it showed."""
        if not self.skip_existing or is_stream(item.path):
            return None
        if not self._complete(item, fingerprint or self.fingerprint(Path(item.path))):
            return None
        log.info(f"{item.path}: outputs complete for these settings, skipped")
        return {"input": item.path, "status": "skipped", "outputs": {k: str(p) for k, p in item.targets.items()}}

    def done_record(self, targets: dict[str, Path], fingerprint: dict[str, object],
                    stats: pipeline.RunStats) -> dict[str, object]:
        """What the record of an input that ran says besides its status."""
        return {"outputs": {k: str(p) for k, p in targets.items()}, "policy": self.settings["policy"],
                "detector": self.settings["detector"]["path"], "tracker": self.settings["tracker"],
                **fingerprint, **stats.summary()}

    def process(self, item: Item) -> dict[str, object]:
        """Run one input; the JSON record of what happened (also its summary file)."""
        self.interrupt.check()
        record: dict[str, object] = {"input": item.path, "status": "ok"}
        try:
            source = open_source(item.path, self.stages.fps, self.stages.reconnect, self.stages.palette)
            source.part(*frame_span(source.fps, *self.stages.span))
        except ScopeError as exc:
            log.error(str(exc))
            return {**record, "status": "failed", "error": str(exc)}
        fingerprint = self.fingerprint(source.path)
        if (skipped := self.skip_record(item, fingerprint)) is not None:
            return skipped
        targets = dict(item.targets)
        stats = pipeline.RunStats()
        bar = tqdm(total=source.count, desc=source.name, unit="frame", file=sys.stderr, disable=self.quiet, leave=False)
        writers = None
        try:
            writers = open_writers(targets, self.stages.clip(source))

            def progress(s: pipeline.RunStats) -> None:
                if source.live and self.interrupt.requested:
                    source.end()  # a live input's normal end: its outputs are kept
                else:
                    self.interrupt.check()  # a signal stops the run here, between frames
                bar.update(1)
                if self.on_frame is not None:
                    self.on_frame(s.frames)
                if s.frames % 10 == 0:
                    bar.set_postfix(fps=f"{s.frames / max(s.wall, 1e-9):.1f}", key=f"{s.keyframes / s.frames:.2f}")

            policy = self.stages.make_policy()
            try:
                pipeline.run(source, source.name, policy, self.stages.detector,
                             self.stages.make_tracker(), writers, self.stages.grid, self.stages.obs_size, progress, stats,
                             first=source.first, flow=self.stages.flow)
            except DecodeError as exc:
                if stats.frames == 0:
                    raise
                record.update(status="partial", error=str(exc))  # decode broke midway: keep the frames done
                log.error(f"{exc}; kept the {counted(stats.frames, 'frame')} done")
            if source.ended:
                record["ended"] = "interrupted"  # by Ctrl-C or SIGTERM, as a live input ends
            if policy.uses_tiles:
                _hint_still(item.path, stats)
            if source.palette == AUTO:
                record["palette"] = source.read_as  # what the first frame looked recorded in
            if source.rotation:
                record["rotation"] = source.rotation  # the outputs are turned as players show the video
            record.update(self.done_record(targets, fingerprint, stats))
            writers.commit(summary_file(targets, record))
        except BaseException as exc:
            if writers is not None:
                writers.abort()
            if isinstance(exc, KeyboardInterrupt):
                raise
            message = str(exc) if isinstance(exc, ScopeError) else f"{item.path}: {type(exc).__name__}: {exc}"
            log.error(message)
            return {"input": item.path, "status": "failed", "error": message, "outputs": {}, **stats.summary()}
        finally:
            bar.close()
        summary_line = stats.summary()
        log.info(f"{item.path}: {counted(stats.frames, 'frame')}, {summary_line['fps']} fps, "
                 f"key-frames {summary_line['keyframe_ratio']:.0%}"
                 + (f", {counted(stats.cuts, 'cut')} (another scene, or frames too far apart for the tracks: "
                    "each seen whole, outside the budget)" if stats.cuts else ""))
        return record


class Interrupt:
    """SIGINT and SIGTERM as a request to stop. The first signal only sets a flag that the run
    checks between frames (`check`), so it stops where no lock is held and no file is half
    written: an exception raised at an arbitrary point can land inside a queue's lock and hang
    the cleanup, or skip it. A second signal raises KeyboardInterrupt at once."""

    def __init__(self) -> None:
        self.requested = False

    def _handle(self, signum: int, frame: object) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def check(self) -> None:
        if self.requested:
            raise KeyboardInterrupt

    @contextlib.contextmanager
    def installed(self) -> Iterator[Interrupt]:
        if threading.current_thread() is not threading.main_thread():
            yield self  # signals reach the main thread only; elsewhere Python's defaults stay
            return
        previous = {s: signal.signal(s, self._handle) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield self
        finally:
            for s, h in previous.items():
                signal.signal(s, h)

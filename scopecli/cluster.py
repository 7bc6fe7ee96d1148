"""`scope detect --workers N` and `--ray ADDRESS`: the batch's inputs as Ray tasks.

The second executor of the one batch runner (`batch.Batch.run` is the first): this process
names every input's outputs (`Batch.plan`) and decides what `--skip-existing` skips, exactly
as a local run does; each remaining input becomes a task that builds the same stages from the
same `DetectJob` and runs `Batch.process` on it, so status, files and failure rules are the
local run's. Records stream out as tasks finish.

- **Where files go.** By default workers commit into the output folder themselves (a local
  disk, or storage every node shares). With `return_outputs`, a worker writes into a scratch
  folder of its own and returns the files' bytes; this process commits them, all of an input's
  files together, the summary last.
- **Faults.** A worker process that dies mid-task (killed, out of memory) has its task run
  again by Ray (up to `RETRIES` times); what it left behind is swept when the run ends. An
  input that fails (a bad video) returns its failed record and is not run again.
- **Ctrl-C** cancels every task, stops the local Ray, and sweeps the cancelled tasks'
  temporary files, so the folder holds finished inputs only.
- **Long videos** (`segment_seconds`) become overlapping segments (`segments.py`), one task
  each; this process stitches their track ids and writes the box files; the annotated video is
  rendered per segment by a second round of tasks, with the stitched ids, and the parts are
  joined without re-encoding.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import signal
import socket
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

from tqdm import tqdm

from scopecli import batch, pipeline, segments
from scopecli.core.errors import ScopeError
from scopecli.core.files import temporary_name
from scopecli.core.result import FrameResult
from scopecli.sources.frames import VideoSource, frame_span, open_source
from scopecli.sources.palettes import AUTO
from scopecli.writers import WRITERS, BackgroundWriters, Clip
from scopecli.writers.encoder import concat_mp4
from scopecli.writers.video import VideoWriter

log = logging.getLogger("scope")

SETTLE = 10.0  # s the sweep after a cancel waits for cancelled workers to exit
RETRIES = 3  # runs of a task whose worker process died, after the first
CONNECT_TIMEOUT = 5.0  # seconds for a cluster's address to answer
KILL_ONCE = "SCOPE_TEST_KILL_WORKER_ONCE"  # tests only: a marker file; the first task to see it missing dies


@dataclass(frozen=True)
class Cluster:
    """Where and how the tasks run."""

    workers: int | None = None  # a local Ray of this many CPUs, started for the run
    address: str | None = None  # an existing cluster's (`reachable` turns "auto" into RAY_ADDRESS's)
    task_cpus: float = 1.0  # CPUs each task asks for; the detector's and policy's threads follow it
    task_gpus: float = 0.0  # the fraction of a GPU each task asks for (a CUDA device)
    return_outputs: bool = False  # workers return the files' bytes; this process commits them
    segment_seconds: float | None = None  # split videos longer than this into segments, one task each


def need_ray():
    """Ray, or the one line that says how to install it."""
    try:
        import ray
    except ImportError:
        raise ScopeError("--workers and --ray need Ray: pip install 'scope-aerial[ray]'") from None
    return ray


_RUNNERS: dict[str, batch.Batch] = {}  # per worker process: one runner per job, its models loaded once


def _die_once() -> None:
    marker = os.environ.get(KILL_ONCE)
    if marker and not os.path.exists(marker):
        Path(marker).write_text(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)


def _files(path: Path) -> dict[str, bytes]:
    """A file's bytes, or a folder's files' bytes by name inside it."""
    if path.is_dir():
        return {f"{path.name}/{f.name}": f.read_bytes() for f in sorted(path.iterdir())}
    return {path.name: path.read_bytes()}


def _runner(job: object) -> batch.Batch:
    if job.cwd and os.path.isdir(job.cwd):
        os.chdir(job.cwd)  # the inputs and -o as given, relative to where scope was run
    key = json.dumps([job.cwd, str(job.output), job.options.flat()], sort_keys=True, default=str)
    if key not in _RUNNERS:
        _RUNNERS[key] = job.runner(*job.stages(), sweep=False)  # the driver sweeps: pids are per machine
    return _RUNNERS[key]


def _task(job: object, item: batch.Item, return_outputs: bool) -> tuple[dict, dict[str, bytes]]:
    """One input, in a worker: the record, and with `return_outputs` its files' bytes."""
    runner = _runner(job)
    runner.on_frame = lambda frames: frames == 3 and _die_once()
    if not return_outputs:
        return runner.process(item), {}
    scratch = Path(tempfile.mkdtemp(prefix="scope-task-"))
    try:
        local = batch.Item(item.path, {k: scratch / p.name for k, p in item.targets.items()})
        record = runner.process(local)
        files = {}
        for key, path in local.targets.items():
            if key != batch.SUMMARY and Path(path).exists():
                files.update(_files(Path(path)))
        return record, files
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def _track_part(job: object, path: str, first: int, stop: int, palette: str) -> tuple[segments.Part, pipeline.RunStats]:
    """One segment of a long video through the whole pipeline, from a fresh policy and tracker,
    its frames read as recorded in `palette` (the split's, one for all its segments)."""
    stages = _runner(job).stages
    source = open_source(path, stages.fps, stages.reconnect, palette).part(first, stop)
    part, stats = segments.Part(first, stop), pipeline.RunStats()
    for result in pipeline.results(source, source.name, stages.make_policy(), stages.detector, stages.make_tracker(),
                                   stages.grid, stages.obs_size, stats, first=first, flow=stages.flow):
        part.frames.append((result.index, result.tracks, result.regions))
    return part, stats


def _render_part(job: object, path: str, clip: Clip, frames: list, palette: str) -> bytes:
    """The annotated video of one segment's frames, with the stitched ids: an mp4's bytes."""
    stages = _runner(job).stages
    source = open_source(path, stages.fps, stages.reconnect, palette).part(frames[0][0], frames[-1][0] + 1)
    scratch = Path(tempfile.mkdtemp(prefix="scope-part-"))
    try:
        writer = VideoWriter.open(scratch / "part.mp4", clip)
        for image, (index, tracks, regions) in zip(source, frames):
            writer.write(FrameResult(index, image, tracks, regions))
        ((temp, _),) = writer.finish()
        return temp.read_bytes()
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


class _Ready:
    """A file (or folder) already complete under its temporary name, committed with the
    writers' files."""

    def __init__(self, temp: Path, target: Path) -> None:
        self.temp, self.target = temp, target

    def write(self, result: FrameResult) -> None:
        pass

    def finish(self) -> list[tuple[Path, Path]]:
        return [(self.temp, self.target)]

    def abort(self) -> None:
        if self.temp.is_dir():
            shutil.rmtree(self.temp, ignore_errors=True)
        else:
            self.temp.unlink(missing_ok=True)


class _Split:
    """One long input through its two rounds of tasks: its segments tracked, then (with a
    video) their videos rendered with the stitched ids; then its files, written here."""

    def __init__(self, item: batch.Item, spans: list[tuple[int, int]], clip: Clip, palette: str) -> None:
        self.item, self.spans, self.clip, self.palette = item, spans, clip, palette
        self.parts: list = [None] * len(spans)
        self.videos: list = [None] * len(spans)
        self.stitched: list = []
        self.stats = pipeline.RunStats()
        self.failed = False

    def tracked(self, k: int, value: tuple[segments.Part, pipeline.RunStats]) -> bool:
        self.parts[k] = value[0]
        self.stats.add(value[1])
        if any(p is None for p in self.parts):
            return False
        self.stitched = segments.stitch(self.parts)
        return True

    def pieces(self) -> list[list]:
        """The stitched frames cut where the segments start (the parts of the video)."""
        starts = [a for a, _ in self.spans] + [self.stitched[-1][0] + 1]
        return [[f for f in self.stitched if a <= f[0] < b] for a, b in zip(starts, starts[1:])]

    def _joined_video(self, target: Path) -> _Ready:
        """The segments' videos joined, under a temporary name beside `target`."""
        parts = [temporary_name(target.with_name(f"{target.stem}-{k}.mp4")) for k in range(len(self.videos))]
        joined = temporary_name(target)
        try:
            for path, data in zip(parts, self.videos):
                path.write_bytes(data)
            concat_mp4(parts, joined)
        except BaseException:
            joined.unlink(missing_ok=True)
            raise
        finally:
            for path in parts:
                path.unlink(missing_ok=True)
        return _Ready(joined, target)

    def write(self, runner: batch.Batch) -> dict:
        targets = dict(self.item.targets)
        writers: list = []
        try:
            if "video" in targets:
                writers.append(self._joined_video(targets["video"]))
            writers += [WRITERS[k].open(p, self.clip) for k, p in targets.items() if k in WRITERS and k != "video"]
        except BaseException:
            for writer in writers:
                writer.abort()
            raise
        out = BackgroundWriters(writers)
        try:
            for index, tracks, regions in self.stitched:
                out.write(FrameResult(index, None, tracks, regions))
            self.stats.frames = len(self.stitched)  # the overlaps ran twice; the input has each frame once
            record = {"input": self.item.path, "status": "ok",
                      **runner.done_record(targets, runner.fingerprint(Path(self.item.path)), self.stats),
                      "segments": len(self.spans)}
            if runner.stages.palette == AUTO:
                record["palette"] = self.palette  # what the first frame looked recorded in
            out.commit(batch.summary_file(targets, record))
        except BaseException:
            out.abort()
            raise
        return record


def _split(runner: batch.Batch, item: batch.Item, seconds: float) -> _Split | None:
    """The segments of a video longer than `seconds` (and its overlap), else None. Its palette
    is decided here, by its first frame, as an unsplit run decides it (`FrameSource._read`):
    each segment guessing from its own first frame could read one video two ways."""
    if not item.targets or "frames" in item.targets:
        return None
    try:
        source = open_source(item.path, runner.stages.fps, palette=runner.stages.palette)
        first, stop = frame_span(source.fps, *runner.stages.span)
    except ScopeError:
        return None  # the task fails it, as a local run would
    try:  # the tasks read it; a batch of thousands must not hold a file each here: closed at once
        if not isinstance(source, VideoSource) or source.live or source.count is None:
            return None
        spans = segments.spans(first, min(stop or source.count, source.count), source.fps, seconds)
        if len(spans) < 2:
            return None
        with contextlib.closing(iter(source.part(first, None))) as frames:
            next(frames, None)  # sets read_as; without a palette, warns here, where it is seen
    except ScopeError:
        return None  # the task fails it, as a local run would
    finally:
        source.close()
    return _Split(item, spans, runner.stages.clip(source), source.read_as)


def _commit(runner: batch.Batch, item: batch.Item, record: dict, files: dict[str, bytes]) -> dict:
    """A returned input's files into the output folder as a local run commits them: all
    together, the summary (rewritten with the paths here) last, nothing left on a failure."""
    if record.get("outputs"):
        record = {**record, "outputs": {k: str(p) for k, p in item.targets.items() if k in record["outputs"]}}
    ready: dict[str, _Ready] = {}  # file or folder name -> it, complete under a temporary name
    try:
        for name, data in files.items():
            top, _, inner = name.partition("/")
            if top not in ready:
                ready[top] = _Ready(temporary_name(runner.output / top), runner.output / top)
                if inner:
                    ready[top].temp.mkdir()
            (ready[top].temp / inner if inner else ready[top].temp).write_bytes(data)
        summary = batch.summary_file(item.targets, record) if record["status"] in ("ok", "partial") else {}
        BackgroundWriters(list(ready.values())).commit(summary)
    except (OSError, ScopeError) as exc:
        for file in ready.values():
            file.abort()
        message = str(exc) if isinstance(exc, ScopeError) else f"{item.path}: cannot write ({exc.strerror or exc})"
        log.error(message)
        return {"input": item.path, "status": "failed", "error": message, "outputs": {}}
    return record


def _finished(kind: str, what: object, k: int | None, value: object, runner: batch.Batch,
              return_outputs: bool) -> dict | list | None:
    """What a finished task leads to: an input's record; for a split, None while its tasks run,
    the pieces of its video to render once its tracks are stitched, its record at the end."""
    if kind == "input":
        record, files = value
        return _commit(runner, what, record, files) if return_outputs else record
    if kind == "part":
        if not what.tracked(k, value):
            return None
        return what.pieces() if "video" in what.item.targets else what.write(runner)
    what.videos[k] = value
    return what.write(runner) if all(v is not None for v in what.videos) else None


def reachable(address: str) -> str:
    """The cluster's address (`auto`: RAY_ADDRESS), checked to answer: Ray itself would wait
    minutes on an address where nothing listens."""
    given = address
    if address == "auto":
        address = os.environ.get("RAY_ADDRESS", "")
        if not address:
            raise ScopeError("--ray auto: the RAY_ADDRESS environment variable is not set")
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise ScopeError(f"--ray {given}: not an address (HOST:PORT or ray://HOST:PORT)")
    try:
        socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT).close()
    except OSError as exc:
        raise ScopeError(f"--ray {given}: cannot connect to {host}:{port} ({exc.strerror or exc})") from None
    return address


def run(job: object, runner: batch.Batch, items: list[batch.Item], cluster: Cluster,
        interrupt: batch.Interrupt) -> Iterator[dict]:
    """Every input's record, as its task finishes (skipped ones first)."""
    ray = need_ray()
    if cluster.address:
        ray.init(address=cluster.address, log_to_driver=False, configure_logging=False)
    else:
        ray.init(num_cpus=cluster.workers, num_gpus=None if cluster.task_gpus else 0, include_dashboard=False,
                 log_to_driver=False, configure_logging=False)
    detection = job.options.detection  # the detector's threads follow the task's CPUs
    threads = detection.threads or max(1, int(cluster.task_cpus))
    options = replace(job.options, detection=replace(detection, threads=threads))
    # a task sees every core of its machine, but is given task_cpus: its threads follow those
    worker_job = replace(job, options=options, quiet=True, cwd=os.getcwd(), cpus=cluster.task_cpus)
    task = ray.remote(_task).options(num_cpus=cluster.task_cpus, num_gpus=cluster.task_gpus, max_retries=RETRIES)
    bar = tqdm(total=len(items), desc="inputs", unit="input", file=sys.stderr, disable=runner.quiet)
    pending: dict = {}  # task -> what it is: ("input", item, None), ("part" or "video", split, k)
    frames = 0
    try:
        shared_job = ray.put(worker_job)
        track = ray.remote(_track_part).options(num_cpus=cluster.task_cpus, num_gpus=cluster.task_gpus,
                                                max_retries=RETRIES)
        render = ray.remote(_render_part).options(num_cpus=cluster.task_cpus, max_retries=RETRIES)
        for item in items:
            skipped = runner.skip_record(item) if item.targets else None
            split = _split(runner, item, cluster.segment_seconds) if cluster.segment_seconds and not skipped else None
            if skipped is not None:
                bar.update(1)
                yield skipped
            elif split is not None:
                for k, (a, b) in enumerate(split.spans):
                    pending[track.remote(shared_job, item.path, a, b, split.palette)] = ("part", split, k)
            else:
                pending[task.remote(shared_job, item, cluster.return_outputs)] = ("input", item, None)
        while pending:
            interrupt.check()
            done, _ = ray.wait(list(pending), num_returns=1, timeout=0.2)
            for ref in done:
                kind, what, k = pending.pop(ref)
                item = what if kind == "input" else what.item
                if kind != "input" and what.failed:
                    continue  # another of its tasks failed it already
                try:
                    record = _finished(kind, what, k, ray.get(ref), runner, cluster.return_outputs)
                    if isinstance(record, list):  # a split's tracks are stitched: its video parts next
                        for j, piece in enumerate(record):
                            pending[render.remote(shared_job, item.path, what.clip, piece, what.palette)] = ("video", what, j)
                        record = None
                except (ray.exceptions.RayError, ScopeError, OSError) as exc:
                    if kind != "input":
                        what.failed = True
                    cause = getattr(exc, "cause", None) or exc  # a task's own error, else Ray's (a worker died)
                    detail = str(cause).strip().splitlines()[0] if str(cause).strip() else type(cause).__name__
                    message = str(cause) if isinstance(cause, ScopeError) else f"{item.path}: {detail}"
                    record = {"input": item.path, "status": "failed", "error": message, "outputs": {}}
                if record is None:
                    continue
                if record.get("error"):
                    log.error(record["error"])
                frames += record.get("frames", 0) or 0
                bar.update(1)
                bar.set_postfix(frames=frames)
                yield record
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
        bar.close()
        ray.shutdown()  # returns before the workers have exited: the sweep waits a little for cancelled ones
        batch.sweep_partials(runner.output, SETTLE if pending else 0.0)  # what killed or cancelled workers left

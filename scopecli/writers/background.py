"""All of an input's writers on one background thread, committed together."""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path

from scopecli.core.files import AtomicFile, cannot_write, naming, publish
from scopecli.core.result import FrameResult
from scopecli.writers.base import Writer

FLUSH_SECONDS = 2.0  # box rows reach the disk this often: a live stream's files grow as it runs


class BackgroundWriters:
    """Runs writers on one thread, so encoding and formatting overlap with detection and
    tracking (OpenCV and numpy release the GIL). The queue is short: a slow writer holds the
    pipeline back rather than filling memory. A writer's error surfaces on the next `write`
    or on `commit`, as one line naming its file.

    `commit` is all or nothing: every writer finishes, then `extra` text files (the summary)
    are written, then all are renamed into place, the files in `extra` last. A failure before
    the renames removes every temporary file and leaves the folder as it was."""

    def __init__(self, writers: list[Writer], depth: int = 4) -> None:
        self.writers = writers
        self.queue: queue.Queue[FrameResult | None] = queue.Queue(maxsize=depth)
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True, name="scope-writers")
        self.thread.start()

    def _run(self) -> None:
        flushed = time.monotonic()
        while (item := self.queue.get()) is not None:
            if self.error is None:
                flush = time.monotonic() - flushed >= FLUSH_SECONDS
                for writer in self.writers:
                    try:
                        writer.write(item)
                        if flush and hasattr(writer, "flush"):
                            writer.flush()
                    except OSError as exc:
                        self.error = cannot_write(writer.target, exc)
                        break
                    except BaseException as exc:
                        self.error = exc
                        break
                flushed = time.monotonic() if flush else flushed

    def write(self, result: FrameResult) -> None:
        if self.error is not None:
            raise self.error
        self.queue.put(result)

    def _drain(self) -> None:
        if self.thread.is_alive():
            self.queue.put(None)
            self.thread.join()

    def commit(self, extra: dict[Path, str | Callable[[list[tuple[Path, Path]]], str]] | None = None) -> None:
        """Finish every writer, then write each `extra` file (its text, or a function of the
        finished (temporary, target) pairs: a summary that records its outputs' sizes and
        hashes), then rename them all into place."""
        self._drain()
        files: list = list(self.writers)
        pairs: list[tuple[Path, Path]] = []
        try:
            if self.error is not None:
                raise self.error
            for writer in self.writers:
                with naming(writer.target):
                    pairs += writer.finish()
            for target, text in (extra or {}).items():
                with naming(target):
                    files.append(AtomicFile(target))
                    files[-1].handle.write(text if isinstance(text, str) else text(pairs))
                    pairs += files[-1].finish()
        except BaseException:
            for file in files:  # abort also removes what finish completed
                file.abort()
            raise
        publish(pairs)

    def abort(self) -> None:
        self._drain()
        for writer in self.writers:
            writer.abort()

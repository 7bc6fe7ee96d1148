"""Files that appear whole or not at all.

Every output is written under a hidden temporary name beside its target (so the final rename
is atomic on the same file system), then renamed into place. Committing several files is two
steps, so that one input's files appear together: complete every temporary file first (this
is where a full disk shows), then rename them all.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from scopecli.core.errors import ScopeError

PARTIAL = ".partial-"  # marks a temporary file; the pid after it says whose
# Bytes of an output name: file systems allow 255 a file name, and the hidden temporary name
# of the longest output (".<name>.partial-<pid>.visdrone.txt") adds up to 32 to it
NAME_BYTES = 200


def fit_name(name: str) -> str:
    """`name`, cut to `NAME_BYTES` of UTF-8 (at a character's boundary) where it is longer."""
    data = name.encode("utf-8")
    return name if len(data) <= NAME_BYTES else data[:NAME_BYTES].decode("utf-8", "ignore")


def read_lines(path: Path, what: str) -> list[str]:
    """The non-empty lines of a small UTF-8 text file (a names file), stripped; a file that
    cannot be read, or is not text, is a ScopeError naming it and `what` it should hold."""
    try:
        return [line.strip() for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]
    except OSError as exc:
        raise ScopeError(f"{path}: cannot read {what} ({exc.strerror})") from None
    except UnicodeDecodeError as exc:
        raise ScopeError(f"{path}: {what} must be UTF-8 text (byte {exc.start} is not)") from None


def temporary_name(target: Path) -> Path:
    """Hidden, beside the target (so the final rename is atomic), same suffix (encoders pick
    the container by it), with the writing process's id (so stale ones can be swept)."""
    return target.with_name(f".{target.stem}{PARTIAL}{os.getpid()}{target.suffix}")


def publish(pairs: list[tuple[Path, Path]]) -> None:
    """Rename each temporary file or folder onto its target. A folder cannot be renamed onto
    a folder that holds files, so the old one is moved aside first and removed after."""
    for temp, target in pairs:
        if temp.is_dir() and target.is_dir():
            old = temporary_name(target.with_name(target.name + ".old"))
            os.replace(target, old)
            os.replace(temp, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(temp, target)


def cannot_write(target: Path, exc: BaseException) -> ScopeError:
    """A writer's OS error as the one line the user sees (the disk-full case among them)."""
    cause = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
    return ScopeError(f"{target}: cannot write ({cause})")


@contextlib.contextmanager
def naming(target: Path) -> Iterator[None]:
    try:
        yield
    except OSError as exc:
        raise cannot_write(target, exc) from None


class AtomicFile:
    """A file written under a temporary name in the target's folder, renamed on commit."""

    def __init__(self, target: Path, mode: str = "w") -> None:
        self.target = target
        self.temp = temporary_name(target)
        self.handle: IO = open(self.temp, mode)

    def finish(self) -> list[tuple[Path, Path]]:
        self.handle.close()  # flushes: a full disk raises here at the latest
        return [(self.temp, self.target)]

    def commit(self) -> None:
        publish(self.finish())

    def abort(self) -> None:
        try:
            self.handle.close()
        except OSError:
            pass  # the flush of a file being thrown away may fail on a full disk
        self.temp.unlink(missing_ok=True)


def write_atomic(target: Path, text: str) -> None:
    f = AtomicFile(target)
    try:
        f.handle.write(text)
        f.commit()
    except BaseException:
        f.abort()
        raise


@contextlib.contextmanager
def replacing(target: Path) -> Iterator[Path]:
    """A temporary path beside `target`, for writers that take a path (torch, numpy, onnx):
    renamed onto `target` when the block completes, removed when it raises."""
    temp = temporary_name(target)
    try:
        yield temp
        os.replace(temp, target)
    except BaseException:
        temp.unlink(missing_ok=True)
        raise

"""Writing a run directory's files so that a full disk, a crash or Ctrl-C never loses what is already there.

* [`atomic_write`][reachopt.training.files.atomic_write] writes a whole file (checkpoint, ``config.json``,
  ``metrics.jsonl`` when it is rewritten, figures) into a temporary file ``NAME.<random>.tmp`` next to it, fsyncs
  it and renames it over ``NAME``: a reader sees the old file or the new one, never half of one. If anything fails
  (a full disk, a serialisation error, a ``KeyboardInterrupt``) the temporary file is removed and ``NAME`` is left
  as it was.
* [`MetricsLog`][reachopt.training.files.MetricsLog] appends one line per epoch, unbuffered; a failed append is cut
  back to the previous end of the file, so the lines already written stay whole.
* [`remove_stale_temporaries`][reachopt.training.files.remove_stale_temporaries] deletes the temporary files that a
  killed process (``SIGKILL``, power loss) could not remove; the trainer calls it when a run starts or resumes.

Every ``OSError`` of a write becomes a [`RunWriteError`][reachopt.training.files.RunWriteError] whose message
names the file (an ``ENOSPC`` raised by ``write`` carries no file name of its own).
"""

from __future__ import annotations

import io
import os
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import BinaryIO

from ..errors import ReachoptError

__all__ = ["TEMP_SUFFIX", "MetricsLog", "RunWriteError", "atomic_write", "atomic_write_text",
           "remove_stale_temporaries"]

TEMP_SUFFIX = ".tmp"
"""Suffix of every temporary file written next to a run file (``NAME.<random>.tmp``)."""


class RunWriteError(ReachoptError, OSError):
    """A run file could not be written (disk full, no permission, ...); the message names the file.

    Also an ``OSError`` with the original ``errno`` and ``filename``, for callers that handle those.
    """

    def __init__(self, path: str | Path, exc: OSError, what: str = "write") -> None:
        reason = exc.strerror or str(exc) or type(exc).__name__
        super().__init__(exc.errno, f"cannot {what} {path}: {reason}; the previous contents of the file are kept",
                         str(path))

    def __str__(self) -> str:
        return str(self.strerror)


def _write_all(fd: int, data: bytes) -> None:
    """``os.write`` until every byte is written (a short write is not an error by itself)."""
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def atomic_write(path: str | Path, write: Callable[[BinaryIO], None] | bytes) -> None:
    """Replace ``path`` by what ``write`` writes into a binary file object (or by the given bytes), atomically.

    The content is produced in memory first, so an error of ``write`` itself (a figure that cannot be rendered, a
    state that cannot be serialised) propagates unchanged and touches no file.

    Raises:
        RunWriteError: the directory, the temporary file, its writing, fsync or the rename failed.
    """
    path = Path(path)
    if callable(write):
        buffer = io.BytesIO()
        write(buffer)
        data = buffer.getvalue()
    else:
        data = bytes(write)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=TEMP_SUFFIX, dir=path.parent)
    except OSError as exc:
        raise RunWriteError(path, exc) from exc
    try:
        try:
            _write_all(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException as exc:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise RunWriteError(path, exc) from exc
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    """[`atomic_write`][reachopt.training.files.atomic_write] of a UTF-8 text."""
    atomic_write(path, text.encode("utf-8"))


class MetricsLog:
    """``metrics.jsonl`` opened for appending, one unbuffered write per line.

    A write that fails part-way (a full disk) is cut back to where the file ended before it, so no partial line is
    left, and raised as a [`RunWriteError`][reachopt.training.files.RunWriteError] naming the file.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
        except OSError as exc:
            raise RunWriteError(self.path, exc, "open") from exc

    def write(self, line: str) -> None:
        """Append ``line`` (a newline is added when it lacks one)."""
        if self._fd is None:
            raise ValueError(f"{self.path} is closed")
        data = (line if line.endswith("\n") else line + "\n").encode("utf-8")
        end = None
        try:
            end = os.fstat(self._fd).st_size
            _write_all(self._fd, data)
        except OSError as exc:
            if end is not None:
                try:
                    os.ftruncate(self._fd, end)
                except OSError:
                    pass  # the partial line is dropped on resume ([reachopt.training.train])
            raise RunWriteError(self.path, exc) from exc

    def flush(self) -> None:
        """Make the lines durable (fsync)."""
        if self._fd is not None:
            try:
                os.fsync(self._fd)
            except OSError as exc:
                raise RunWriteError(self.path, exc) from exc

    def close(self) -> None:
        """Close the file (idempotent)."""
        if self._fd is not None:
            fd, self._fd = self._fd, None
            os.close(fd)


def remove_stale_temporaries(directory: str | Path, names: Iterable[str]) -> list[Path]:
    """Delete the temporary files of ``names`` (``NAME.*.tmp`` and ``NAME.tmp``) in ``directory``; returns them.

    Only call this for a directory no other process is writing (a run directory, when its run starts).

    Raises:
        RunWriteError: a temporary file exists but cannot be removed.
    """
    directory = Path(directory)
    if not directory.is_dir():
        return []
    removed = []
    for name in names:
        for pattern in (f"{name}.*{TEMP_SUFFIX}", f"{name}{TEMP_SUFFIX}"):
            for tmp in directory.glob(pattern):
                if tmp.is_file() and tmp not in removed:
                    try:
                        tmp.unlink(missing_ok=True)
                    except OSError as exc:
                        raise RunWriteError(tmp, exc, "remove the stale temporary file") from exc
                    removed.append(tmp)
    return removed

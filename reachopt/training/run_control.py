"""What every training run does around its epochs: open (or resume) its directory, cut its metrics back to the
checkpoint's epoch, and stop cleanly on Ctrl-C."""

from __future__ import annotations

import json
import signal
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..errors import ConfigError, RunExistsError
from .checkpoint import load_checkpoint
from .files import atomic_write_text, remove_stale_temporaries
from .runs import CHECKPOINT

__all__ = ["Interrupt", "open_run", "truncate_metrics"]


class Interrupt:
    """Turns Ctrl-C into a flag checked between epochs (main thread only), so a step is never cut in half; a second
    Ctrl-C aborts at once."""

    def __init__(self) -> None:
        self.requested = False
        self._previous = None

    def __enter__(self) -> Interrupt:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __exit__(self, *exc) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


def open_run(out: Path | None, resume: bool, overwrite: bool, files: Sequence[str]) -> dict[str, Any] | None:
    """Check that ``out`` may be (re)started, remove the temporaries of ``files`` a killed run left, and return the
    checkpoint's state when resuming.

    Raises:
        RunExistsError: ``out`` holds a run and neither ``resume`` nor ``overwrite`` was given.
        ConfigError: ``resume`` without a run directory. CheckpointError: ``resume`` with a missing or corrupt
            checkpoint.
    """
    if out is not None and not resume and not overwrite and (out / CHECKPOINT).exists():
        raise RunExistsError(f"{out} already holds a run (checkpoint {out / CHECKPOINT}); continue it with "
                              "resume=True (--resume) or replace it with overwrite=True (--overwrite)")
    if resume and out is None:
        raise ConfigError("resume needs the run directory (out_dir)")
    state = load_checkpoint(out / CHECKPOINT) if resume else None
    if out is not None:
        remove_stale_temporaries(out, files)
    return state


def truncate_metrics(path: Path, epochs: int) -> None:
    """Keep the lines of the first ``epochs`` epochs of ``metrics.jsonl`` (rewritten atomically: a full disk loses
    none of them)."""
    if not path.exists():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line)["epoch"] < epochs:
                keep.append(line)
        except (json.JSONDecodeError, KeyError):
            break  # a line cut short by a crash: drop it and everything after
    atomic_write_text(path, "".join(s + "\n" for s in keep))

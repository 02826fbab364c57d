"""Atomic training checkpoints: write to a temporary file, then rename over the old one."""

from __future__ import annotations

import hashlib
import os
import pickle
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import torch

from ..errors import ReachoptError

__all__ = ["CHECKPOINT_FORMAT", "CheckpointError", "load_checkpoint", "policy_hash", "save_checkpoint"]

CHECKPOINT_FORMAT = 1
"""Version of the checkpoint layout; a mismatch is reported as an error."""

_REQUIRED = ("format", "epoch", "policy", "optimizer", "experiment", "rng", "trainer")


class CheckpointError(ReachoptError):
    """A checkpoint is missing, truncated, corrupt or of another format; the message says which."""


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> None:
    """Write ``state`` to ``path`` atomically (a crash leaves the previous checkpoint intact)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            torch.save({"format": CHECKPOINT_FORMAT, **state}, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint written by [`save_checkpoint`][reachopt.training.checkpoint.save_checkpoint].

    Raises:
        CheckpointError: the file is missing, not a torch checkpoint, truncated, or lacks fields.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, pickle.UnpicklingError, zipfile.BadZipFile, ValueError, OSError) as exc:
        raise CheckpointError(f"checkpoint {path} is corrupt or truncated and cannot be read ({exc}); delete it "
                              "to start over, or restore a copy") from exc
    if not isinstance(state, dict):
        raise CheckpointError(f"checkpoint {path} does not hold a state dictionary")
    missing = [k for k in _REQUIRED if k not in state]
    if missing:
        raise CheckpointError(f"checkpoint {path} lacks field(s) {missing}")
    if state["format"] != CHECKPOINT_FORMAT:
        raise CheckpointError(f"checkpoint {path} has format {state['format']}, this reachopt reads "
                              f"{CHECKPOINT_FORMAT}")
    return state


def policy_hash(state_dict: dict[str, torch.Tensor]) -> str:
    """sha256 over the policy's state_dict: each key (sorted) and its tensor's raw bytes, dtype and shape."""
    h = hashlib.sha256()
    for key in sorted(state_dict):
        t = state_dict[key].detach().cpu().contiguous()
        h.update(key.encode())
        h.update(f"{t.dtype}{tuple(t.shape)}".encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()

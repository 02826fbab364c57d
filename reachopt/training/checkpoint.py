"""Atomic training checkpoints: write to a temporary file, then rename over the old one; reading one either gives
a complete state or a one-line [`CheckpointError`][reachopt.training.checkpoint.CheckpointError] naming the file.

A checkpoint saved with its ``controller`` also describes the policy's layers
([`describe_controller`][reachopt.io.torchfile.describe_controller]), which makes it (and its run directory) a
controller file that [`load_controller`][reachopt.io.controller.load_controller] reads without the experiment."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ..errors import ReachoptError
from ..io.torchfile import describe_controller
from .files import atomic_write

__all__ = ["CHECKPOINT_FORMAT", "CheckpointError", "load_checkpoint", "policy_hash", "save_checkpoint"]

CHECKPOINT_FORMAT = 1
"""Version of the checkpoint layout; a mismatch is reported as an error."""

_REQUIRED = ("format", "epoch", "policy", "optimizer", "experiment", "seed", "rng", "trainer")
_TYPES = {"epoch": int, "seed": int, "policy": dict, "optimizer": dict, "experiment": dict, "rng": torch.Tensor,
          "trainer": dict}


class CheckpointError(ReachoptError):
    """A checkpoint is missing, truncated, corrupt or of another format; the message says which."""


def save_checkpoint(path: str | Path, state: dict[str, Any], controller: nn.Module | None = None) -> None:
    """Write ``state`` to ``path`` atomically (a crash leaves the previous checkpoint intact).

    With ``controller`` (the module whose ``state_dict`` is ``state["policy"]``) the checkpoint also records the
    controller's layers, so that ``load_controller`` reads the policy from the checkpoint alone.

    The state is serialised in memory, then written to ``checkpoint.pt.<random>.tmp`` and renamed over ``path``
    ([`atomic_write`][reachopt.training.files.atomic_write]); a failure removes the temporary file.

    Raises:
        RunWriteError: the file could not be written (the message names it; the old checkpoint is kept).
    """
    extra = {} if controller is None else {"controller": describe_controller(controller)}
    atomic_write(path, lambda fh: torch.save({"format": CHECKPOINT_FORMAT, **state, **extra}, fh))


def _first_line(exc: BaseException, limit: int = 200) -> str:
    text = (str(exc).strip().splitlines() or [""])[0]
    text = f"{type(exc).__name__}: {text}" if text else type(exc).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint written by [`save_checkpoint`][reachopt.training.checkpoint.save_checkpoint].

    Whatever the file holds (text, a truncated or foreign torch file, a pickle torch refuses to load), the result
    is either a state with every field or a ``CheckpointError`` naming the file; never another exception.

    Raises:
        CheckpointError: the file is missing, unreadable, not a torch checkpoint, truncated, lacks fields or has
            fields of the wrong type.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # the unpickler of arbitrary bytes raises KeyError, IndexError, TypeError, ...
        raise CheckpointError(f"checkpoint {path} is corrupt or truncated and cannot be read "
                              f"({_first_line(exc)}); delete it to start over, or restore a copy") from exc
    if not isinstance(state, dict):
        raise CheckpointError(f"checkpoint {path} does not hold a state dictionary (it holds a "
                              f"{type(state).__name__})")
    missing = [k for k in _REQUIRED if k not in state]
    if missing:
        raise CheckpointError(f"checkpoint {path} lacks field(s) {missing}")
    if state["format"] != CHECKPOINT_FORMAT:
        raise CheckpointError(f"checkpoint {path} has format {state['format']!r}, this reachopt reads "
                              f"{CHECKPOINT_FORMAT}")
    wrong = [k for k, kind in _TYPES.items() if not isinstance(state[k], kind) or isinstance(state[k], bool)]
    if "controller" in state and not isinstance(state["controller"], dict):
        wrong.append("controller")
    if not wrong and not all(isinstance(v, torch.Tensor) for v in state["policy"].values()):
        wrong = ["policy"]
    if wrong:
        raise CheckpointError(f"checkpoint {path} has field(s) {wrong} of the wrong type")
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

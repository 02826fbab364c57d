"""The one loader of controller files: [load_controller][reachopt.io.controller.load_controller] picks the format
from the suffix (or ``format=``) in [FORMATS][reachopt.io.controller.FORMATS] and passes the format's options on.

| suffix | format | options |
|---|---|---|
| ``.onnx`` | ONNX feed-forward chain ([reachopt.io.onnx][]) | ``apply_input_offset`` |
| ``.nnet`` | the ``.nnet`` text format ([reachopt.io.nnet][]) | ``normalize``, ``clip_inputs`` |
| ``.mat`` | the NNV / JuliaReach weight layout ([reachopt.io.mat][]) | none |
| ``.pt`` | reachopt's own file, a checkpoint with its controller, a run directory ([reachopt.io.torchfile][]) | none |
| ``.json`` | nfl_veripy's Keras export: a folder with ``model_architecture.json`` ([reachopt.io.keras][]) | none |

The ``.mat`` reader also takes Reach-SDP's layout (``weights``, ``biases``).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ..errors import ConfigError, ReachoptError
from .keras import load_keras
from .mat import load_mat
from .nnet import load_nnet
from .onnx import load_onnx
from .torchfile import load_pt

__all__ = ["FORMATS", "format_options", "load_controller"]

FORMATS: dict[str, Callable[..., nn.Module]] = {".onnx": load_onnx, ".nnet": load_nnet, ".mat": load_mat,
                                                 ".pt": load_pt, ".json": load_keras}
"""Suffix -> loader ``(path, dtype=..., **options) -> nn.Module``; every loader of the package is here."""


def _suffix(path: Path, format: str | None) -> str:
    if format is not None:
        key = "." + str(format).strip().lower().lstrip(".")
    else:
        keras = path.is_dir() and (path / "model_architecture.json").is_file()
        key = ".json" if keras else ".pt" if path.is_dir() else path.suffix.lower()
    if key not in FORMATS:
        what = f"format {format!r}" if format is not None else f"suffix {path.suffix or '(none)'!r}"
        raise ConfigError(f"controller file {path.name}: unknown {what}; supported: {', '.join(FORMATS)}")
    return key


def format_options(format: str) -> tuple[str, ...]:
    """The options the loader of ``format`` (``"onnx"`` or ``".onnx"``, ...) takes besides ``path`` and ``dtype``.

    Raises:
        ConfigError: an unknown format (the message lists the supported ones).
    """
    loader = FORMATS[_suffix(Path("controller"), format)]
    return tuple(p for p in inspect.signature(loader).parameters if p not in ("path", "dtype"))


def load_controller(path: str | Path, format: str | None = None, dtype: torch.dtype = torch.float32,
                    **options: Any) -> nn.Module:
    """The controller stored at ``path`` as a ``torch.nn.Module`` (an ``nn.Sequential`` of supported layers).

    Args:
        path: a ``.onnx``, ``.nnet``, ``.mat`` or ``.pt`` file, a run directory (its ``checkpoint.pt``), or a
            folder of nfl_veripy's Keras export.
        format: the format when the suffix does not say it (``"onnx"``, ``"nnet"``, ``"mat"``, ``"pt"``,
            ``"json"``).
        dtype: the parameters' dtype (``torch.float64`` for certification).
        options: the format's options (see [format_options][reachopt.io.controller.format_options]), e.g.
            ``apply_input_offset=False`` for ONNX, ``normalize=True`` for ``.nnet``.

    Raises:
        ConfigError: an unknown suffix or format, or an option the format does not take.
        ReachoptError: the file is missing, unreadable or malformed (``UnsupportedOperationError`` for an
            operation outside the supported layers); the message names the file.
    """
    path = Path(path)
    key = _suffix(path, format)
    allowed = format_options(key)
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise ConfigError(f"controller file {path.name}: option(s) {unknown} do not apply to {key} files, which "
                          f"take {list(allowed) or 'no options'}")
    if not path.exists():
        raise ReachoptError(f"could not read {path}: controller file not found")
    try:
        return FORMATS[key](path, dtype=dtype, **options)
    except ReachoptError:
        raise
    except Exception as exc:  # a corrupt file surfaces as many types (DecodeError, ValueError, KeyError, ...)
        first = (str(exc).strip().splitlines() or [""])[0][:200]
        raise ReachoptError(f"could not read controller file {path}: {type(exc).__name__}: {first}") from exc

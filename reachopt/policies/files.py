"""Controllers read from files: thin names over the one loader,
[`reachopt.io.load_controller`][reachopt.io.controller.load_controller] (which picks the format from the suffix)."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

__all__ = ["from_mat", "from_nnet", "from_onnx"]


def from_onnx(path: str | Path, dtype: torch.dtype = torch.float32, apply_input_offset: bool = True) -> nn.Module:
    """``load_controller(path, "onnx", dtype, apply_input_offset=...)`` (see [reachopt.io.onnx][] for the
    input-offset convention)."""
    from ..io.controller import load_controller

    return load_controller(path, "onnx", dtype, apply_input_offset=apply_input_offset)


def from_nnet(path: str | Path, normalize: bool = False, clip_inputs: bool = False,
              dtype: torch.dtype = torch.float32) -> nn.Module:
    """``load_controller(path, "nnet", dtype, normalize=..., clip_inputs=...)`` (see [reachopt.io.nnet][])."""
    from ..io.controller import load_controller

    return load_controller(path, "nnet", dtype, normalize=normalize, clip_inputs=clip_inputs)


def from_mat(path: str | Path, dtype: torch.dtype = torch.float32) -> nn.Module:
    """``load_controller(path, "mat", dtype)`` (the ``W``, ``b``, ``act_fcns`` layout; [reachopt.io.mat][])."""
    from ..io.controller import load_controller

    return load_controller(path, "mat", dtype)

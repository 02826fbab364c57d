"""Controllers read from files (ONNX, ``.nnet``, ``.mat``); the loaders live in [`reachopt.io`][reachopt.io]."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["from_mat", "from_nnet", "from_onnx"]


def from_onnx(path, dtype: torch.dtype = torch.float32, apply_input_offset: bool = True) -> nn.Sequential:
    """Controller from an ONNX file (see [`reachopt.io.onnx.load_onnx`][reachopt.io.onnx.load_onnx], incl. the
    input-offset convention)."""
    from ..io.onnx import load_onnx

    return load_onnx(path, dtype=dtype, apply_input_offset=apply_input_offset)


def from_nnet(path, normalize: bool = False, clip_inputs: bool = False,
              dtype: torch.dtype = torch.float32) -> nn.Sequential:
    """Controller from a ``.nnet`` file, optionally with its normalisation header (see ``reachopt.io.nnet``)."""
    from ..io.nnet import load_nnet

    return load_nnet(path, normalize=normalize, clip_inputs=clip_inputs, dtype=dtype)


def from_mat(path, dtype: torch.dtype = torch.float32) -> nn.Sequential:
    """Controller from a ``.mat`` weight file (``W``, ``b``, ``act_fcns``;
    [`reachopt.io.mat.load_mat`][reachopt.io.mat.load_mat])."""
    from ..io.mat import load_mat

    return load_mat(path, dtype=dtype)

"""The Keras JSON export of nfl_veripy's controllers: ``model_architecture.json`` and ``weights.json`` in a folder.

Dense layers only (``relu`` or ``linear``); Keras kernels are ``[in, out]`` and are transposed.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from torch import nn

from ..errors import ReachoptError, UnsupportedOperationError
from .layers import sequential_from_layers

__all__ = ["load_keras"]


def load_keras(path: str | Path, dtype: torch.dtype = torch.float32) -> nn.Sequential:
    """The controller of a folder (or its ``model_architecture.json``) holding the nfl_veripy Keras export."""
    folder = Path(path)
    folder = folder.parent if folder.is_file() else folder
    try:
        arch = json.loads((folder / "model_architecture.json").read_text())
        weights = json.loads((folder / "weights.json").read_text())["weights"]
    except (OSError, KeyError, ValueError) as exc:
        raise ReachoptError(f"{folder} is not a Keras JSON export (model_architecture.json, weights.json): {exc}"
                            ) from exc
    layers = []
    for layer in arch["config"]["layers"]:
        if layer["class_name"] != "Dense":
            raise UnsupportedOperationError(f"{folder}: unsupported Keras layer {layer['class_name']!r}")
        name = layer["config"]["name"]
        kernel, bias = (next(v for k, v in weights.items() if k.startswith(name + "/") and k.endswith(end))
                        for end in ("kernel:0", "bias:0"))
        layers.append((torch.tensor(kernel, dtype=torch.float64).T.numpy(), torch.tensor(bias).numpy(),
                       layer["config"]["activation"]))
    return sequential_from_layers(layers, dtype)

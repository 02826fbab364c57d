"""Dense layers (weight ``[out, in]``, bias, activation name) -> ``torch.nn.Sequential``."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from ..errors import UnsupportedOperationError

__all__ = ["ACTIVATIONS", "activation", "sequential_from_layers"]

ACTIVATIONS: dict[str, type[nn.Module] | None] = {
    "relu": nn.ReLU, "poslin": nn.ReLU,
    "tanh": nn.Tanh, "tansig": nn.Tanh,
    "sigmoid": nn.Sigmoid, "logsig": nn.Sigmoid,
    "linear": None, "purelin": None, "identity": None, "none": None,
}
"""Activation names used by the weight files (MATLAB's names included) -> torch module (``None``: linear)."""


def activation(name: str) -> nn.Module | None:
    """The module for an activation name (``None`` for a linear layer)."""
    key = str(name).strip().lower()
    if key not in ACTIVATIONS:
        raise UnsupportedOperationError(f"unsupported activation {name!r}; known: {sorted(ACTIVATIONS)}")
    cls = ACTIVATIONS[key]
    return None if cls is None else cls()


def sequential_from_layers(layers: Sequence[tuple[np.ndarray, np.ndarray, str]],
                           dtype: torch.dtype = torch.float32) -> nn.Sequential:
    """``Linear(W, b)`` then the activation, per ``(W [out, in], b [out], activation name)``."""
    mods: list[nn.Module] = []
    prev_out = None
    for i, (w, b, act) in enumerate(layers):
        w = np.asarray(w, dtype=np.float64)
        b = np.asarray(b, dtype=np.float64).reshape(-1)
        if w.ndim != 2 or b.shape[0] != w.shape[0]:
            raise ValueError(f"layer {i}: weight of shape {w.shape} does not match bias of {b.shape[0]} entries")
        if prev_out is not None and w.shape[1] != prev_out:
            raise ValueError(f"layer {i} takes {w.shape[1]} inputs but the previous layer gives {prev_out}")
        lin = nn.Linear(w.shape[1], w.shape[0], dtype=dtype)
        with torch.no_grad():
            lin.weight.copy_(torch.as_tensor(w, dtype=dtype))
            lin.bias.copy_(torch.as_tensor(b, dtype=dtype))
        mods.append(lin)
        a = activation(act)
        if a is not None:
            mods.append(a)
        prev_out = w.shape[0]
    if not mods:
        raise ValueError("a network needs at least one layer")
    return nn.Sequential(*mods)

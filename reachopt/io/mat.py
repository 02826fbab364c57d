"""The ``.mat`` weight layout of the ARCH-COMP controllers (NNV / JuliaReach).

A MATLAB file holding ``W`` (cell array of ``[out, in]`` matrices), ``b`` (cell array of ``[out]`` or
``[out, 1]`` vectors) and the activations as ``act_fcns`` (char array, one name per layer) or ``act`` (cell array
of names). Each layer computes ``act(W x + b)``; names ``relu``/``poslin``, ``tanh``/``tansig``,
``sigmoid``/``logsig``, ``linear``/``purelin``. Reach-SDP's layout (``weights``, ``biases``; ReLU hidden layers and
a linear output) is read too.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..errors import ReachoptError
from .layers import sequential_from_layers

__all__ = ["load_mat", "read_mat_layers"]


def _names(raw) -> list[str]:
    arr = np.asarray(raw, dtype=object).ravel()
    out = []
    for a in arr:
        while isinstance(a, np.ndarray):
            a = a.ravel()[0] if a.size else ""
        out.append(str(a).strip())
    return out


def read_mat_layers(path: str | Path) -> list[tuple[np.ndarray, np.ndarray, str]]:
    """``(W, b, activation)`` per layer from a ``.mat`` weight file."""
    import scipy.io

    path = Path(path)
    try:
        data = scipy.io.loadmat(str(path))
    except (OSError, ValueError, NotImplementedError) as exc:
        raise ReachoptError(f"could not read {path} as a MATLAB file: {exc}") from exc
    if "weights" in data and "biases" in data and "W" not in data:  # Reach-SDP: ReLU hidden layers, linear output
        data = {"W": data["weights"], "b": data["biases"],
                "act": ["relu"] * (data["weights"].size - 1) + ["linear"]}
    missing = [k for k in ("W", "b") if k not in data]
    acts_key = "act_fcns" if "act_fcns" in data else "act" if "act" in data else None
    if missing or acts_key is None:
        keys = sorted(k for k in data if not k.startswith("__"))
        raise ReachoptError(f"{path} lacks the weight layout (needs W, b and act_fcns or act); it holds {keys}")
    ws = list(np.asarray(data["W"], dtype=object).ravel())
    bs = list(np.asarray(data["b"], dtype=object).ravel())
    acts = _names(data[acts_key])
    if not (len(ws) == len(bs) == len(acts)):
        raise ReachoptError(f"{path}: {len(ws)} weights, {len(bs)} biases and {len(acts)} activations")
    return [(np.asarray(w, dtype=np.float64), np.asarray(b, dtype=np.float64).reshape(-1), a)
            for w, b, a in zip(ws, bs, acts, strict=True)]


def load_mat(path: str | Path, dtype: torch.dtype = torch.float32) -> nn.Sequential:
    """The network of a ``.mat`` weight file as ``nn.Sequential``."""
    return sequential_from_layers(read_mat_layers(path), dtype)

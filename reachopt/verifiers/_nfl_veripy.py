"""Loaders for the published double-integrator controllers (nfl_veripy Keras json, Reach-SDP .mat)."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from torch import nn

__all__ = ["load_keras_json", "load_reach_sdp_mat"]


def _sequential(layers: list[tuple[torch.Tensor, torch.Tensor, str]]) -> nn.Sequential:
    modules: list[nn.Module] = []
    for weight, bias, activation in layers:
        lin = nn.Linear(weight.shape[1], weight.shape[0])
        with torch.no_grad():
            lin.weight.copy_(weight)
            lin.bias.copy_(bias)
        modules.append(lin)
        if activation == "relu":
            modules.append(nn.ReLU())
        elif activation != "linear":
            raise ValueError(f"unsupported activation {activation!r} in the controller file")
    return nn.Sequential(*modules).double()


def load_keras_json(directory: str | Path) -> nn.Sequential:
    """The controller in ``model_architecture.json`` + ``weights.json`` (nfl_veripy export) as float64 torch."""
    directory = Path(directory)
    arch = json.loads((directory / "model_architecture.json").read_text())
    weights = json.loads((directory / "weights.json").read_text())["weights"]
    layers = []
    for layer in arch["config"]["layers"]:
        cfg = layer["config"]
        if layer["class_name"] != "Dense":
            raise ValueError(f"unsupported Keras layer {layer['class_name']!r}")
        name = cfg["name"]
        kernel = next(v for k, v in weights.items() if k.startswith(name + "/") and k.endswith("kernel:0"))
        bias = next(v for k, v in weights.items() if k.startswith(name + "/") and k.endswith("bias:0"))
        w = torch.tensor(kernel, dtype=torch.float64).T  # Keras kernels are [in, out]
        layers.append((w, torch.tensor(bias, dtype=torch.float64), cfg["activation"]))
    return _sequential(layers)


def load_reach_sdp_mat(path: str | Path) -> nn.Sequential:
    """The Reach-SDP ``.mat`` controller (``weights{i}`` as [out, in], ``biases{i}``), ReLU hidden layers."""
    import scipy.io

    data = scipy.io.loadmat(str(path))
    ws, bs = data["weights"].ravel(), data["biases"].ravel()
    layers = []
    for i, (w, b) in enumerate(zip(ws, bs, strict=True)):
        act = "relu" if i < len(ws) - 1 else "linear"
        layers.append((torch.tensor(w, dtype=torch.float64), torch.tensor(b, dtype=torch.float64).reshape(-1), act))
    return _sequential(layers)

"""Controllers of problem files: a network file between an affine input map and an affine output map.

The ``[controller]`` table of a problem file names the network file and, optionally, the processing the benchmark
applies outside the network, each as a list of affine expressions (see [reachopt.specs.expressions][]):

```toml
[controller]
file = "controller_5_20.mat"                          # .onnx, .mat (NNV), .nnet or .pt; relative to the problem
input = ["30", "1.4", "x5", "x1 - x4", "x2 - x5"]     # network inputs from the state x1 .. xn (default: x)
output = ["y1 - 10"]                                  # plant controls from the network outputs y1 .. ym (default: y)
```

Both maps become ``torch.nn.Linear`` layers around the network, so the captured graph of a loop holds them like any
other affine layer. ``onnx_input_offset = false`` drops a leading constant ``Sub`` / ``Add`` on an ONNX file's input
(the ACC ONNX export's ``input_AvgImg``; see [reachopt.io.onnx][]); ``.nnet`` normalisation headers are ignored
(``nnet_normalize = true`` applies them).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ...errors import ConfigError, ReachoptError
from ...io.controller import load_controller
from ...specs.expressions import parse_expression

__all__ = ["CONTROLLER_KEYS", "affine_layer", "build_controller", "load_network"]

CONTROLLER_KEYS = {"file", "format", "input", "output", "onnx_input_offset", "nnet_normalize"}
"""The keys of a problem file's ``[controller]`` table."""
_OPTIONS = {"onnx_input_offset": (".onnx", "apply_input_offset"), "nnet_normalize": (".nnet", "normalize")}
"""Problem-file keys -> (the format they apply to, the option of
[load_controller][reachopt.io.controller.load_controller])."""


def load_network(path: Path, fmt: str | None = None, **keys: Any) -> nn.Module:
    """The network of a controller file as a float64 module, through
    [load_controller][reachopt.io.controller.load_controller]; ``keys`` are the ``[controller]`` table's
    ``onnx_input_offset`` / ``nnet_normalize``.

    Raises:
        ConfigError: an unknown format, or a key given for a file of another format.
        ReachoptError: the file is missing, unreadable or malformed (the message names it).
    """
    suffix = "." + (fmt or path.suffix).lower().lstrip(".")
    options = {}
    for key, value in keys.items():
        applies, option = _OPTIONS[key]
        if suffix != applies:
            raise ConfigError(f"[controller] {key} applies only to {applies} files, not {path.name}")
        options[option] = bool(value)
    return load_controller(path, fmt, dtype=torch.float64, **options)


def affine_layer(texts: Sequence[str], n: int, prefix: str) -> nn.Linear:
    """``nn.Linear`` (float64) computing the affine expressions ``texts`` of ``prefix1 .. prefix{n}``."""
    names = tuple(f"{prefix}{i}" for i in range(1, n + 1))
    rows = [parse_expression(t, n, names).affine() for t in texts]
    layer = nn.Linear(n, len(rows), dtype=torch.float64)
    with torch.no_grad():
        layer.weight.copy_(torch.as_tensor(np.stack([a for a, _ in rows]), dtype=torch.float64))
        layer.bias.copy_(torch.as_tensor([b for _, b in rows], dtype=torch.float64))
    return layer


def _dims(net: nn.Sequential) -> tuple[int, int]:
    linears = [m for m in net.modules() if isinstance(m, nn.Linear)]
    if not linears:
        raise ReachoptError("the controller network has no dense layer")
    return linears[0].in_features, linears[-1].out_features


def _texts(table: dict[str, Any], key: str) -> list[str] | None:
    value = table.get(key)
    if value is None:
        return None
    if isinstance(value, str) or not isinstance(value, list) or not value:
        raise ConfigError(f"[controller] {key} must be a list of expressions, e.g. [\"x1 - 10\"]")
    return [str(v) for v in value]


def build_controller(table: dict[str, Any], base: Path, state_dim: int, control_dim: int) -> nn.Sequential:
    """The controller of a ``[controller]`` table: input map, network, output map (float64).

    Raises:
        ConfigError: an unknown key, a map that is not affine, or sizes that do not fit the state, the network and
            the plant's controls.
        ReachoptError: the network file is missing or malformed.
    """
    if not isinstance(table, dict) or "file" not in table:
        raise ConfigError("the problem needs a [controller] table with file = \"network.onnx\"")
    unknown = sorted(set(table) - CONTROLLER_KEYS)
    if unknown:
        raise ConfigError(f"[controller]: unknown key(s) {unknown}; allowed: {sorted(CONTROLLER_KEYS)}")
    net = load_network(base / str(table["file"]), table.get("format"), **{k: table[k] for k in _OPTIONS if k in table})
    n_in, n_out = _dims(net)
    layers: list[nn.Module] = []
    inputs, outputs = _texts(table, "input"), _texts(table, "output")
    if inputs is not None:
        if len(inputs) != n_in:
            raise ConfigError(f"[controller] input has {len(inputs)} expressions; the network takes {n_in} inputs")
        layers.append(affine_layer(inputs, state_dim, "x"))
    elif n_in != state_dim:
        raise ConfigError(f"the network takes {n_in} inputs but the state has {state_dim} coordinates; "
                          "give [controller] input = [...]")
    layers.append(net)
    if outputs is not None:
        layers.append(affine_layer(outputs, n_out, "y"))
    width = len(outputs) if outputs is not None else n_out
    if width != control_dim:
        raise ConfigError(f"the controller gives {width} outputs but the plant takes {control_dim} controls")
    return nn.Sequential(*layers)

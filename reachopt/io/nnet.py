"""The ``.nnet`` text format (Kyle Julian, Stanford 2016), with its normalisation header as an option.

Layout: ``//`` comment lines; ``L, inputs, outputs, max size``; the ``L + 1`` layer sizes; a flag line; then
four lines of input minima, input maxima, means (inputs, then output) and ranges (inputs, then output); then
per layer its weight rows (``[out, in]``, one row per line) and its biases (one per line). Hidden layers use
ReLU, the output layer is linear. Some files (the ARCH-COMP pendulum and airplane controllers) carry a single
``0`` on each header line; a single value is broadcast.

With ``normalize=True`` the network maps raw inputs the way the header prescribes:
``x_n = (clip(x, min, max) - mean) / range`` in front (clipping only with ``clip_inputs=True``) and
``y = y_n * range_out + mean_out`` behind.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..errors import ReachoptError
from .layers import sequential_from_layers

__all__ = ["NNet", "load_nnet", "read_nnet"]


@dataclass
class NNet:
    """Contents of a ``.nnet`` file: layers and the normalisation header."""

    layers: list[tuple[np.ndarray, np.ndarray, str]]
    input_min: np.ndarray
    input_max: np.ndarray
    means: np.ndarray  # inputs, then the output
    ranges: np.ndarray


def _numbers(line: str) -> list[float]:
    return [float(v) for v in line.replace(",", " ").split()]


def read_nnet(path: str | Path) -> NNet:
    """Parse a ``.nnet`` file (clear errors naming the line that does not fit)."""
    path = Path(path)
    try:
        lines = [ln.strip() for ln in path.read_text().splitlines()]
    except OSError as exc:
        raise ReachoptError(f"could not read {path}: {exc}") from exc
    lines = [ln for ln in lines if ln and not ln.startswith("//")]
    pos = 0

    def take(what: str) -> list[float]:
        nonlocal pos
        if pos >= len(lines):
            raise ReachoptError(f"{path}: file ends before the {what}")
        try:
            vals = _numbers(lines[pos])
        except ValueError as exc:
            raise ReachoptError(f"{path}: the {what} line {lines[pos][:60]!r} is not numeric") from exc
        pos += 1
        return vals

    head = take("header")
    n_layers, n_in = int(head[0]), int(head[1])
    sizes = [int(s) for s in take("layer sizes")[: n_layers + 1]]
    if len(sizes) != n_layers + 1 or sizes[0] != n_in:
        raise ReachoptError(f"{path}: layer sizes {sizes} do not match {n_layers} layers of input {n_in}")
    take("flag")
    header = []
    for what, k in (("input minima", n_in), ("input maxima", n_in), ("means", n_in + 1), ("ranges", n_in + 1)):
        v = take(what)
        if len(v) not in (1, k):
            raise ReachoptError(f"{path}: the {what} line has {len(v)} values, expected 1 or {k}")
        header.append(np.broadcast_to(np.asarray(v, dtype=np.float64), (k,)).copy())
    mins, maxs, means, ranges = header
    layers = []
    for k in range(n_layers):
        rows = [take(f"weights of layer {k}") for _ in range(sizes[k + 1])]
        w = np.asarray(rows, dtype=np.float64)
        if w.shape != (sizes[k + 1], sizes[k]):
            raise ReachoptError(f"{path}: layer {k} weights have shape {w.shape}, expected "
                                f"{(sizes[k + 1], sizes[k])}")
        b = np.asarray([take(f"biases of layer {k}")[0] for _ in range(sizes[k + 1])], dtype=np.float64)
        layers.append((w, b, "relu" if k < n_layers - 1 else "linear"))
    return NNet(layers, mins, maxs, means, ranges)


def load_nnet(path: str | Path, normalize: bool = False, clip_inputs: bool = False,
              dtype: torch.dtype = torch.float32) -> nn.Sequential:
    """The network of a ``.nnet`` file; with ``normalize`` the header's input/output scaling is built in.

    Raises:
        ReachoptError: a malformed file, or ``normalize`` with a zero range in the header.
    """
    net = read_nnet(path)
    model = sequential_from_layers(net.layers, dtype)
    if not normalize:
        if clip_inputs:
            raise ValueError("clip_inputs applies only with normalize=True")
        return model
    n_in = net.layers[0][0].shape[1]
    if np.any(net.ranges == 0):
        raise ReachoptError(f"{path}: the normalisation header has a zero range ({net.ranges.tolist()}); "
                            "this file carries no usable normalisation, load it with normalize=False")
    pre = (np.diag(1.0 / net.ranges[:n_in]), -net.means[:n_in] / net.ranges[:n_in], "linear")
    n_out = net.layers[-1][0].shape[0]
    post = (np.eye(n_out) * net.ranges[n_in], np.full(n_out, net.means[n_in]), "linear")
    mods: list[nn.Module] = []
    if clip_inputs:
        from ..policies.layers import Clamp

        mods.append(Clamp(net.input_min.tolist(), net.input_max.tolist()).to(dtype))
    mods += list(sequential_from_layers([pre], dtype)) + list(model) + list(sequential_from_layers([post], dtype))
    return nn.Sequential(*mods)

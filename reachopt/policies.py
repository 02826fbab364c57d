"""Control policies: the paper's MLP, an affine policy, output clamps and an output dead zone.

Any ``torch.nn.Sequential`` of Linear / ReLU / Tanh / Sigmoid / Hardtanh / :class:`Clamp` / :class:`Deadzone`
layers works as a controller; these classes add the paper's initialisation, control limits and a dead zone.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import torch
from torch import nn

__all__ = ["MLP", "Affine", "Clamp", "Deadzone"]

_ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "sigmoid": nn.Sigmoid}
_INITS = ("paper", "glorot", "torch")


class Clamp(nn.Module):
    """Clamp each output to ``[lower_i, upper_i]`` (control limits)."""

    def __init__(self, lower: Sequence[float] | float, upper: Sequence[float] | float) -> None:
        super().__init__()
        lo = torch.as_tensor(lower, dtype=torch.get_default_dtype()).reshape(-1)
        up = torch.as_tensor(upper, dtype=torch.get_default_dtype()).reshape(-1)
        if lo.shape != up.shape and lo.numel() != 1 and up.numel() != 1:
            raise ValueError(f"clamp limits have different sizes: {lo.numel()} vs {up.numel()}")
        if bool((lo > up).any()):
            raise ValueError(f"clamp needs lower <= upper, got {lo.tolist()} > {up.tolist()}")
        self.register_buffer("lower", lo)
        self.register_buffer("upper", up)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Clamped input."""
        return torch.clamp(x, self.lower, self.upper)


class Deadzone(nn.Module):
    """Dead zone (soft threshold) per output: ``z - clamp(z, -w, w)``, exactly 0 where ``|z| <= w``.

    Written with one clamp rather than as ``relu(z - w) - relu(-z - w)``: CROWN relaxes the clamp as one
    nonlinearity, which on the trained unicycle loop keeps the 40-step tube about 4x tighter than two
    independently relaxed ReLUs.

    A policy ending in a dead zone can output exactly zero on a whole region, which lets a verifier prove
    that states there stay put (see :func:`reachopt.certify.find_invariant_set`); without one, no box can be
    proven invariant for the unicycle (``docs/concepts/invariance.md`` gives the argument).
    """

    def __init__(self, width: Sequence[float] | float) -> None:
        super().__init__()
        w = torch.as_tensor(width, dtype=torch.get_default_dtype()).reshape(-1)
        if not bool(torch.isfinite(w).all()) or bool((w < 0).any()):
            raise ValueError(f"dead-zone widths must be finite and >= 0, got {w.tolist()}")
        self.register_buffer("width", w)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """Soft-thresholded input."""
        return z - torch.clamp(z, -self.width, self.width)


def _init_linear(layer: nn.Linear, init: str, generator: torch.Generator | None) -> None:
    if init == "torch":
        return
    fan_in, fan_out = layer.in_features, layer.out_features
    bound = math.sqrt(6.0 / (fan_in + fan_out))
    if init == "paper":
        bound *= 0.1
    with torch.no_grad():
        layer.weight.uniform_(-bound, bound, generator=generator)
        if layer.bias is not None:
            layer.bias.zero_()


def _check_init(init: str) -> None:
    if init not in _INITS:
        raise ValueError(f"unknown init {init!r}; choose one of {_INITS}")


class MLP(nn.Sequential):
    """Multilayer perceptron ``in -> hidden... -> out`` with an optional output clamp.

    Args:
        in_features, hidden, out_features: layer sizes (the paper's unicycle uses ``3, [16, 32, 16], 2``).
        activation: ``"relu"`` (default), ``"tanh"`` or ``"sigmoid"`` after every hidden layer.
        init: ``"paper"`` draws weights from ``U(+-0.1 sqrt(6 / (fan_in + fan_out)))``, ``"glorot"``
            from ``U(+-sqrt(6 / (fan_in + fan_out)))`` (the authors' notebooks); both zero the biases.
            ``"torch"`` keeps PyTorch's default.
        output_limits: optional ``(lower, upper)`` (scalars or per output) appended as a :class:`Clamp`.
        output_deadzone: optional dead-zone width (scalar or per output) appended as a :class:`Deadzone`
            (before the clamp).
        generator: random generator for a reproducible initialisation.
    """

    def __init__(
        self,
        in_features: int,
        hidden: Sequence[int],
        out_features: int,
        activation: str = "relu",
        init: str = "paper",
        output_limits: tuple[Sequence[float] | float, Sequence[float] | float] | None = None,
        output_deadzone: Sequence[float] | float | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        if activation not in _ACTIVATIONS:
            raise ValueError(f"unknown activation {activation!r}; choose one of {sorted(_ACTIVATIONS)}")
        _check_init(init)
        sizes = [int(in_features), *[int(h) for h in hidden], int(out_features)]
        if any(s < 1 for s in sizes):
            raise ValueError(f"layer sizes must be positive, got {sizes}")
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(itertools.pairwise(sizes)):
            lin = nn.Linear(a, b)
            _init_linear(lin, init, generator)
            layers.append(lin)
            if i < len(sizes) - 2:
                layers.append(_ACTIVATIONS[activation]())
        if output_deadzone is not None:
            layers.append(Deadzone(output_deadzone))
        if output_limits is not None:
            layers.append(Clamp(*output_limits))
        super().__init__(*layers)
        self.sizes = sizes
        self.activation = activation


class Affine(nn.Sequential):
    """Affine policy ``u = K x + k`` with an optional output clamp."""

    def __init__(
        self,
        in_features: int,
        out_features: int,
        init: str = "paper",
        output_limits: tuple[Sequence[float] | float, Sequence[float] | float] | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        _check_init(init)
        lin = nn.Linear(int(in_features), int(out_features))
        _init_linear(lin, init, generator)
        layers: list[nn.Module] = [lin]
        if output_limits is not None:
            layers.append(Clamp(*output_limits))
        super().__init__(*layers)
        self.sizes = [int(in_features), int(out_features)]


def from_onnx(path, dtype: torch.dtype = torch.float32, apply_input_offset: bool = True) -> nn.Sequential:
    """Controller from an ONNX file (see :func:`reachopt.io.onnx.load_onnx`, incl. the input-offset convention)."""
    from .io.onnx import load_onnx

    return load_onnx(path, dtype=dtype, apply_input_offset=apply_input_offset)


def from_nnet(path, normalize: bool = False, clip_inputs: bool = False,
              dtype: torch.dtype = torch.float32) -> nn.Sequential:
    """Controller from a ``.nnet`` file, optionally with its normalisation header (see ``reachopt.io.nnet``)."""
    from .io.nnet import load_nnet

    return load_nnet(path, normalize=normalize, clip_inputs=clip_inputs, dtype=dtype)


def from_mat(path, dtype: torch.dtype = torch.float32) -> nn.Sequential:
    """Controller from a ``.mat`` weight file (``W``, ``b``, ``act_fcns``; :func:`reachopt.io.mat.load_mat`)."""
    from .io.mat import load_mat

    return load_mat(path, dtype=dtype)

"""The paper's MLP (with its initialisation) and an affine policy, each with optional output layers."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import torch
from torch import nn

from .layers import Clamp, Deadzone

__all__ = ["MLP", "Affine"]

_ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "sigmoid": nn.Sigmoid}
_INITS = ("paper", "glorot", "torch")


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
        output_limits: optional ``(lower, upper)`` (scalars or per output) appended as a
            [`Clamp`][reachopt.policies.layers.Clamp].
        output_deadzone: optional dead-zone width (scalar or per output) appended as a
            [`Deadzone`][reachopt.policies.layers.Deadzone]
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

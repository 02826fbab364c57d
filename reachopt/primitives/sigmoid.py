"""Logistic sigmoid."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .base import Elementwise
from .taylor import Series, add_all, derivative_rule, square_coefficient

__all__ = ["Sigmoid"]


def _sigmoid_w(y: Series, i: int):
    """Coefficient ``i`` of ``sigmoid' = sigmoid - sigmoid^2``."""
    sq = square_coefficient(y, i)
    return add_all([t for t in (y[i], None if sq is None else -sq) if t is not None])


class Sigmoid(Elementwise):
    """Logistic sigmoid."""

    name = "sigmoid"
    captures = (torch.sigmoid, F.sigmoid, ".sigmoid", nn.Sigmoid)
    series = derivative_rule(torch.sigmoid, _sigmoid_w)

    def f(self, x, p):
        return torch.sigmoid(x)

    def df(self, x, p):
        s = torch.sigmoid(x)
        return s * (1 - s)

    def stationary(self, k, p):
        # s (1 - s) = k  ->  s = (1 +- sqrt(1 - 4k)) / 2 for 0 < k <= 1/4
        r = torch.sqrt((1 - 4 * k).clamp(0.0, 1.0))
        s_hi = ((1 + r) / 2).clamp(1e-15, 1 - 1e-15)
        x = torch.log(s_hi) - torch.log1p(-s_hi)
        x = torch.where(k > 0, x, torch.zeros_like(x))
        return torch.stack([x, -x], -1)

    def interval(self, l, u, p):
        return torch.sigmoid(l), torch.sigmoid(u)

    def casadi(self, ca, x, p):
        """``1 / (1 + exp(-x))``."""
        return 1 / (1 + ca.exp(-x))

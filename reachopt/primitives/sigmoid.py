"""Logistic sigmoid."""

from __future__ import annotations

import torch

from .base import Elementwise

__all__ = ["Sigmoid"]


class Sigmoid(Elementwise):
    """Logistic sigmoid."""

    name = "sigmoid"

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

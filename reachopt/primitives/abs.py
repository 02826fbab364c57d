"""``|x|``."""

from __future__ import annotations

import torch

from .base import Elementwise

__all__ = ["Abs"]


class Abs(Elementwise):
    """``|x|``."""

    name = "abs"

    def f(self, x, p):
        return x.abs()

    def df(self, x, p):
        return torch.sign(x)

    def stationary(self, k, p):
        return torch.zeros_like(k).unsqueeze(-1)

    def interval(self, l, u, p):
        lo = torch.where((l <= 0) & (u >= 0), torch.zeros_like(l), torch.minimum(l.abs(), u.abs()))
        return lo, torch.maximum(l.abs(), u.abs())

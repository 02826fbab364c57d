"""``|x|``."""

from __future__ import annotations

import operator

import torch

from .base import Elementwise
from .relu import ReLU
from .taylor import constant_rule

__all__ = ["Abs"]


class Abs(Elementwise):
    """``|x|``."""

    name = "abs"
    captures = (torch.abs, operator.abs, ".abs", torch.absolute)
    piecewise_linear = True
    smooth = False
    series = constant_rule(torch.abs)

    linear_over = ReLU.linear_over  # one piece where the interval does not straddle 0, as for ReLU

    def f(self, x, p):
        return x.abs()

    def df(self, x, p):
        return torch.sign(x)

    def stationary(self, k, p):
        return torch.zeros_like(k).unsqueeze(-1)

    def interval(self, l, u, p):
        lo = torch.where((l <= 0) & (u >= 0), torch.zeros_like(l), torch.minimum(l.abs(), u.abs()))
        return lo, torch.maximum(l.abs(), u.abs())

    def casadi(self, ca, x, p):
        """``fabs(x)``."""
        return ca.fabs(x)

    def milp(self, model, node) -> bool:
        """Exact ``|x| = 2 max(x, 0) - x``."""
        i = node.inputs[0]
        r = model.relu_exact(model.vars[i], node.size, lambda b: b[i])
        model.constraints.append(model.vars[node.index] == 2 * r - model.vars[i])
        return True

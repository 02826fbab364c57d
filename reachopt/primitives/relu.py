"""ReLU, ``max(x, 0)``: closed-form CROWN relaxation (chord above, adaptive 0/1 slope below)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .base import Elementwise, Relaxation
from .taylor import constant_rule

__all__ = ["ReLU"]


class ReLU(Elementwise):
    """``max(x, 0)``. Closed-form CROWN relaxation: chord above, adaptive slope 0/1 below."""

    name = "relu"
    captures = (torch.relu, F.relu, ".relu", nn.ReLU)
    piecewise_linear = True
    smooth = False
    series = constant_rule(torch.relu)

    def linear_over(self, l, u, p):
        """One piece where the interval does not straddle 0."""
        return bool(((l >= 0) | (u <= 0)).all())

    def f(self, x, p):
        return torch.relu(x)

    def df(self, x, p):
        return (x > 0).to(x.dtype)

    def stationary(self, k, p):
        return torch.zeros_like(k).unsqueeze(-1)

    def interval(self, l, u, p):
        return torch.relu(l), torch.relu(u)

    lower_bias_zero = True  # every lower plane passes through the origin

    def relax(self, l, u, p):
        lc, uc = l.clamp(max=0), u.clamp(min=0)
        d = uc - lc
        k_u = uc / torch.where(d > 0, d, 1.0)  # chord; 1 when active, 0 when inactive
        b_u = -lc * k_u
        k_l = (l + u > 0).to(l.dtype)  # adaptive lower slope (Zhang et al. 2018)
        return Relaxation(k_l, torch.zeros_like(l), k_u, b_u)

    def relax_interval(self, l, u, p):
        return self.relax(l, u, p), (torch.relu(l), torch.relu(u))

    def relax_with_slopes(self, l, u, k_l, k_u, p):
        base = self.relax(l, u, p)
        unstable = (l < 0) & (u > 0)
        k_l = torch.where(unstable, k_l.clamp(0.0, 1.0), base.k_l)
        return Relaxation(k_l, torch.zeros_like(k_l), base.k_u.expand_as(k_l), base.b_u.expand_as(k_l))

    def project_slopes(self, l, u, k_l, k_u):
        return k_l.clamp(0.0, 1.0), k_u

    def casadi(self, ca, x, p):
        """``fmax(x, 0)``."""
        return ca.fmax(x, 0)

    def lp(self, model, node) -> bool:
        """Triangle relaxation: ``z >= 0, z >= v, z <= k_u v + b_u`` (the chord over the pre-activation bounds)."""
        v, z = model.vars[node.inputs[0]], model.vars[node.index]
        k_u, b_u = model.param(node.size), model.param(node.size)
        model.constraints += [z >= 0, z >= v, z <= model.cp.multiply(k_u, v) + b_u]

        def setter(bounds) -> None:
            rel = model.relax(node, bounds)
            k_u.value, b_u.value = model.numpy(rel.k_u), model.numpy(rel.b_u)

        model.on_bounds(setter)
        return False

    def milp(self, model, node) -> bool:
        """Exact ReLU: ``z = max(v, 0)`` with one binary per neuron (big-M from the pre-activation bounds)."""
        i = node.inputs[0]
        r = model.relu_exact(model.vars[i], node.size, lambda b: b[i])
        model.constraints.append(model.vars[node.index] == r)
        return True

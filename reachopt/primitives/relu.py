"""ReLU, ``max(x, 0)``: closed-form CROWN relaxation (chord above, adaptive 0/1 slope below)."""

from __future__ import annotations

import torch

from .base import Elementwise, Relaxation

__all__ = ["ReLU"]


class ReLU(Elementwise):
    """``max(x, 0)``. Closed-form CROWN relaxation: chord above, adaptive slope 0/1 below."""

    name = "relu"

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

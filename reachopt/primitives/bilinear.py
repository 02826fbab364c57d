"""Elementwise product of two bounded quantities (McCormick planes).

Captured from products of two state-dependent tensors by the lowering of ``*`` in [reachopt.graph.capture_rules][]
(which also makes ``square``, ``mul_abs`` and the ``x ** n`` chains)."""

from __future__ import annotations

import torch

from .base import BilinearRelaxation, Primitive
from .rounding import widen_interval, widen_relaxation
from .taylor import cauchy

__all__ = ["Bilinear"]


class Bilinear(Primitive):
    """Elementwise product of two bounded quantities, relaxed by McCormick planes."""

    name = "mul"
    arity = 2

    def group_key(self) -> object:
        """Products relax elementwise without parameters: any independent ones are relaxed together."""
        return "mul"

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Exact product."""
        return x * y

    def interval(self, lx, ux, ly, uy):
        """Exact range of ``x*y`` over the box (the four corner products)."""
        c = torch.stack([lx * ly, lx * uy, ux * ly, ux * uy], -1)
        return c.amin(-1), c.amax(-1)

    def relax(self, lx, ux, ly, uy) -> BilinearRelaxation:
        """CROWN's default planes (as in auto_LiRPA): ``ly x + lx y - lx ly <= xy <= uy x + lx y - lx uy``."""
        return BilinearRelaxation(ly, lx, -lx * ly, uy, lx, -lx * uy)

    def relax_interval(self, lx, ux, ly, uy):
        """``(relax(...), interval(...))`` together."""
        return self.relax(lx, ux, ly, uy), self.interval(lx, ux, ly, uy)

    def relax_mixed(self, lx, ux, ly, uy, t_l, t_u) -> BilinearRelaxation:
        """Convex combination (weight ``t`` on the first plane) of the two McCormick planes per side.

        lower planes: ``ly x + lx y - lx ly`` and ``uy x + ux y - ux uy``;
        upper planes: ``uy x + lx y - lx uy`` and ``ly x + ux y - ux ly``.
        """
        a_l = t_l * ly + (1 - t_l) * uy
        c_l = t_l * lx + (1 - t_l) * ux
        e_l = -(t_l * lx * ly + (1 - t_l) * ux * uy)
        a_u = t_u * uy + (1 - t_u) * ly
        c_u = t_u * lx + (1 - t_u) * ux
        e_u = -(t_u * lx * uy + (1 - t_u) * ux * ly)
        return BilinearRelaxation(a_l, c_l, e_l, a_u, c_u, e_u)

    def series(self, node, k, s, aux):
        """The Cauchy product."""
        a, b = s[node.inputs[0]], s[node.inputs[1]]
        return cauchy([(a[j], b[k - j], 1.0) for j in range(k + 1) if a[j] is not None and b[k - j] is not None])

    def casadi(self, ca, x, y):
        """``x * y``."""
        return x * y

    def lp(self, model, node) -> bool:
        """All four McCormick planes of ``x * y`` over the factors' bounds (CROWN uses two of them)."""
        cp = model.cp
        ix, iy = node.inputs
        x, y, z = model.vars[ix], model.vars[iy], model.vars[node.index]
        planes = [[model.param(node.size) for _ in range(3)] for _ in range(4)]  # (a, c, e) x 4 planes
        for k, (a, c, e) in enumerate(planes):
            rhs = cp.multiply(a, x) + cp.multiply(c, y) + e
            model.constraints.append(z >= rhs if k < 2 else z <= rhs)

        def setter(bounds) -> None:
            (lx, ux), (ly, uy) = bounds[ix], bounds[iy]
            one, zero = torch.ones_like(lx), torch.zeros_like(lx)
            factors = ((lx, ux), (ly, uy))
            out = widen_interval(*self.interval(lx, ux, ly, uy))  # planes that hold in exact arithmetic (float64)
            r1 = widen_relaxation(self.relax_mixed(lx, ux, ly, uy, one, one), factors, out)
            r0 = widen_relaxation(self.relax_mixed(lx, ux, ly, uy, zero, zero), factors, out)
            values = [(r1.a_l, r1.c_l, r1.e_l), (r0.a_l, r0.c_l, r0.e_l),
                      (r1.a_u, r1.c_u, r1.e_u), (r0.a_u, r0.c_u, r0.e_u)]
            for group, vals in zip(planes, values, strict=True):
                for par, val in zip(group, vals, strict=True):
                    par.value = model.numpy(val)

        model.on_bounds(setter)
        return False

    milp = lp

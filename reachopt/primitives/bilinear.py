"""Elementwise product of two bounded quantities (McCormick planes)."""

from __future__ import annotations

import torch

from .base import BilinearRelaxation, Primitive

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

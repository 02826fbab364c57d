"""A running bound on the float64 rounding error of one CROWN backward pass, so that its bounds are rigorous.

The backward pass proves ``C y <= sum_i A_i v_i + beta`` for the node values ``v_i``, replacing a node by its
inputs at each step. The *float* multipliers ``A_i`` it computes are simply the ones the proof uses: what rounding
breaks is each replacement's equality. The ledger adds, per bound row, a bound on every such gap (the standard
error bounds of [reachopt.primitives.rounding][], with ``g = gamma(width + nodes + 3)`` covering every dot product
and every chain of accumulations of the pass), the node values bounded by their (rigorous) intermediate boxes:

* ``A_j += fl(a W_j)`` and ``beta += fl(a b)`` through an affine node: ``g |a| (sum_j |W_j| m_j + |b|)``
  (``m_j = max |v_j|``); ``g`` also covers the accumulation of a node's terms into ``A_j`` and ``beta``: a sum of
  at most ``nodes`` terms rounds by at most ``gamma(nodes)`` times the sum of their magnitudes;
* ``A_x += fl(k a)`` and ``beta += fl(sum b a)`` through a relaxation: ``g |a| (max|k| m_x + max|b|)``;
* the concretization ``a.c + |a|.r`` over the input box: ``g |a| (|c| + r)``, with a radius rounded up so that
  ``[c - r, c + r]`` contains the box;
* each product that underflows: ``2^-1074`` times the magnitude it multiplies.

The per-node vectors ``sum |W| m + |b|`` and ``max|k| m + max|b|`` depend only on the node and its inputs' boxes, so
the passes of one bound computation share them; per pass the ledger costs one ``|a| @ vector`` per node.

The total is doubled (the rounding of the ledger's own sums) and added before one step of ``nextafter`` upward.
Cost: one extra matrix-vector product per matrix product of the pass.
"""

from __future__ import annotations

import torch

from ..primitives.rounding import UNDERFLOW, gamma, round_up

__all__ = ["RoundingLedger", "rigorous_radius"]

Bounds = tuple[torch.Tensor, torch.Tensor]


def rigorous_radius(lo: torch.Tensor, up: torch.Tensor, center: torch.Tensor) -> torch.Tensor:
    """A radius ``r`` with ``[center - r, center + r]`` containing ``[lo, up]`` exactly."""
    return round_up(torch.maximum(up - center, center - lo))


class RoundingLedger:
    """Per-row bound on the rounding error of one backward pass (rows ``[B, R]``)."""

    def __init__(self, bounds: list[Bounds | None], rows: int, width: int, nodes: int,
                 mags: dict[int, tuple[torch.Tensor, torch.Tensor]] | None = None) -> None:
        lo = bounds[0][0]
        self.bounds = bounds
        self.err = torch.zeros(lo.shape[0], rows, 1, dtype=lo.dtype, device=lo.device)
        self.g = gamma(width + nodes + 3)
        self._mag = {} if mags is None else mags  # shared by the passes of one bound computation
        self.under: list = []  # underflow allowances (tensors [B, 1, 1] or floats), added when the pass closes

    def mag(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``max |v_i|`` over node ``i``'s box as a ``[B, size, 1]`` column, and its sum ``[B, 1, 1]``."""
        if i not in self._mag:
            lo, up = self.bounds[i]
            m = torch.maximum(lo.abs(), up.abs()).detach().unsqueeze(-1)
            self._mag[i] = (m, m.sum(1, keepdim=True))
        return self._mag[i]

    def _affine_size(self, node) -> tuple[torch.Tensor, torch.Tensor]:
        """``sum_i |W_i| m_i + |b|`` ``[B, size, 1]`` of an affine node and its underflow count (the same in every
        pass of one computation)."""
        key = ("affine", node.index)
        if key not in self._mag:
            abs_w, abs_b = node.abs_weights
            size, under = None, 1.0
            for i, w in zip(node.inputs, abs_w, strict=True):
                m, total = self.mag(i)
                t = m.squeeze(-1) @ w.T
                size = t if size is None else size + t
                under = under + total
            if abs_b is not None:
                size = size + abs_b
            self._mag[key] = (size.unsqueeze(-1), (node.size * UNDERFLOW) * under)
        return self._mag[key]

    def through_affine(self, a: torch.Tensor, node) -> None:
        """An affine node replaced by its inputs: ``fl(a @ W_i)`` into each input's multiplier (each entry:
        ``gamma(n) |a| |W_i|`` and ``n`` underflows) and ``fl(a @ b)`` into the bias."""
        size, under = self._affine_size(node)
        self.err = torch.baddbmm(self.err, a.detach().abs(), size, alpha=self.g)
        self.under.append(under)

    def through_relaxation(self, a: torch.Tensor, node, r: tuple, default: bool) -> None:
        """A nonlinear node replaced by its relaxation ``r``: the products ``fl(k a)`` into its inputs' multipliers
        and the offsets' sum ``fl(sum b a)`` into the bias, bounded by ``|a| (max|k| m + max|b|)`` (the default
        relaxation's vector is shared by the passes)."""
        key = ("relax", node.index)
        if not default or key not in self._mag:
            k = len(node.inputs)  # relaxation tensors: [B, 1, d], or [B, R, d] for per-row (alpha) slopes
            size = torch.maximum(r[k].abs(), r[2 * k + 1].abs())
            under = 1.0
            for j, i in enumerate(node.inputs):
                m, total = self.mag(i)
                size = size + torch.maximum(r[j].abs(), r[k + 1 + j].abs()) * m.transpose(-1, -2)
                under = under + total
            entry = (size.detach(), UNDERFLOW * (under + node.size))
            if not default:
                self.err = self.err + self.g * (a.detach().abs() * entry[0]).sum(-1, keepdim=True)
                self.under.append(entry[1])
                return
            self._mag[key] = (entry[0].transpose(-1, -2), entry[1])
        size, under = self._mag[key]
        self.err = torch.baddbmm(self.err, a.detach().abs(), size, alpha=self.g)
        self.under.append(under)

    def concretized(self, a: torch.Tensor, center: torch.Tensor, radius: torch.Tensor) -> None:
        """The input's multiplier ``a`` concretized over the box: ``fl(a.c + |a|.r)`` added to the bias."""
        self.err = torch.baddbmm(self.err, a.detach().abs(), center.abs() + radius, alpha=self.g)
        self.under.append(2 * a.shape[-1] * UNDERFLOW)

    def close(self, bias: torch.Tensor) -> torch.Tensor:
        """The rows' bias made rigorous: ``bias + 2 err``, rounded up."""
        under = sum(self.under, torch.zeros_like(self.err)).squeeze(-1)
        return round_up(bias + 2 * (self.err.squeeze(-1) + under))

"""The interval rule of one node of a concrete graph (what IBP, CROWN's fallback and the integrator share).

In float64 every result is rounded outward ([reachopt.primitives.rounding][]): the affine rule by the dot-product
error bound, the primitives' ranges by the elementary-function allowance.
"""

from __future__ import annotations

import math

import torch

from ..primitives.rounding import UNDERFLOW, gamma, is_rigorous, widen_interval
from .graph import ConcreteNode

__all__ = ["error_terms", "interval_node"]

Bounds = tuple[torch.Tensor, torch.Tensor]


def _affine(node: ConcreteNode, bounds: list[Bounds | None]) -> Bounds:
    if is_rigorous(bounds[node.inputs[0]][0]):
        return _affine_rounded(node, bounds)
    out = None
    for i, m in zip(node.inputs, node.interval_weights, strict=True):
        term = torch.cat(bounds[i], -1) @ m  # [lower | upper] of W_i x_i
        out = term if out is None else out + term
    lo, up = out[:, : node.size], out[:, node.size :]
    if node.bias is not None:
        lo, up = lo + node.bias, up + node.bias
    return lo, up


def _affine_rounded(node: ConcreteNode, bounds: list[Bounds | None]) -> Bounds:
    """The affine rule in float64, rounded outward: ``[l | u] @ M + b``, then ``-/+`` its error bound, then one
    float step (four tensor operations whatever the number of inputs: these nodes are small and many)."""
    mats, errs, const, towards = error_terms(node)
    x = torch.cat([t for i in node.inputs for t in bounds[i]], -1)  # [l_1 | u_1 | l_2 | u_2 | ...]
    out = torch.addmm(torch.addmm(const, x, mats), x.abs(), errs)
    out = torch.nextafter(out, towards)
    return out[:, : node.size], out[:, node.size :]


def error_terms(node: ConcreteNode) -> tuple[torch.Tensor, ...]:
    """The stacked interval matrices ``M``, their error matrices ``2 gamma(terms) [[-|W|^T, |W|^T], [-|W|^T,
    |W|^T]]``, the bias with the underflow allowance on each half (``[b - pad | b + pad]``) and the directions
    ``[-inf | +inf]`` (cached on the node).

    Every output of ``[l | u] @ M + b`` is a sum of ``terms`` products (``2 n_i`` per input, the bias, the partial
    sums): its rounding is at most ``gamma(terms) (sum_k |W_jk| max(|l_k|, |u_k|) + |b_j|)`` plus ``terms`` underflows,
    doubled for the rounding of the bound itself, and ``|l| + |u| >= max(|l|, |u|)``.
    """
    if node._rounding is None:
        abs_w, abs_b = node.abs_weights
        terms = sum(2 * w.shape[1] for w in abs_w) + len(abs_w) + 1
        g = 2 * gamma(terms)
        errs = []
        for w in abs_w:
            half = torch.cat([-w.T, w.T], 1) * g
            errs.append(torch.cat([half, half], 0))
        dtype, device = abs_w[0].dtype, abs_w[0].device
        pad = terms * UNDERFLOW if abs_b is None else abs_b * g + terms * UNDERFLOW
        pad = torch.as_tensor(pad, dtype=dtype, device=device).expand(node.size)
        bias = torch.zeros(node.size, dtype=dtype, device=device) if node.bias is None else node.bias
        inf = torch.full((node.size,), math.inf, dtype=dtype, device=device)
        node._rounding = (torch.cat(node.interval_weights, 0), torch.cat(errs, 0), torch.cat([bias - pad, bias + pad]),
                          torch.cat([-inf, inf]))
    return node._rounding


def interval_node(node: ConcreteNode, bounds: list[Bounds | None]) -> Bounds:
    """Interval of one node from the intervals of its inputs (``bounds[i]``: ``[B, size_i]`` pairs)."""
    if node.op == "affine":
        return _affine(node, bounds)
    if node.op == "mul":
        (lx, ux), (ly, uy) = bounds[node.inputs[0]], bounds[node.inputs[1]]
        return widen_interval(*node.primitive.interval(lx, ux, ly, uy))
    lo, up = bounds[node.inputs[0]]
    return widen_interval(*node.primitive.interval(lo, up, node.params))

"""Captured graphs evaluated on Taylor models, one primitive record at a time.

[`evaluate`][reachopt.taylor.graph_eval.evaluate] runs a [ConcreteGraph][reachopt.graph.graph.ConcreteGraph] (float64)
on a [TaylorModel][reachopt.taylor.model.TaylorModel] input:

* ``affine`` nodes are exact linear maps of the models (plus their rounding);
* ``mul`` and ``square`` are model products;
* the smooth functions of [DERIVATIVES][reachopt.taylor.functions.DERIVATIVES] are Taylor expansions with validated
  remainders;
* every other primitive (``relu``, ``abs``, ``clamp``, ``mul_abs``, the integrator's ``flow-remainder`` and
  ``flow-enclosure`` boxes, a record added later) through the linear relaxation its record declares over the
  input's range: ``y = k x + [L, U]`` with ``k`` the mean of the two planes' slopes and ``[L, U]`` the planes' gap
  around it over the range, in rigorous interval arithmetic. Sound for every record; order 1 in the gap.

[`linear_substitution`][reachopt.taylor.graph_eval.linear_substitution] composes a whole sub-network at once (the
CROWN-Reach construction): CROWN's linear bounds over the model's range, their mean applied to the model, the
half-gap into the remainder.
"""

from __future__ import annotations

import torch

from ..bounds.crown import linear_bounds, relax_node
from ..errors import UnsupportedOperationError
from ..graph.graph import ConcreteGraph
from ..primitives.rounding import gamma, round_down, round_up
from .functions import DERIVATIVES, apply_function
from .model import TaylorModel, sum_up

__all__ = ["evaluate", "interval_matvec", "linear_substitution"]

Tensor = torch.Tensor


def interval_matvec(m_lo: Tensor, m_hi: Tensor, x_lo: Tensor, x_hi: Tensor) -> tuple[Tensor, Tensor]:
    """Rigorous bounds of ``M x`` for ``M`` in ``[m_lo, m_hi]`` (``[B, d, n]``) and ``x`` in ``[x_lo, x_hi]``
    (``[B, n]``), in midpoint-radius form with the float error of the products and sums."""
    mm, xm = (m_lo + m_hi) / 2, (x_lo + x_hi) / 2
    mr = torch.maximum(round_up(m_hi - mm), round_up(mm - m_lo))
    xr = torch.maximum(round_up(x_hi - xm), round_up(xm - x_lo))
    mid = torch.einsum("bdn,bn->bd", mm, xm)
    rad = (torch.einsum("bdn,bn->bd", mm.abs(), xr) + torch.einsum("bdn,bn->bd", mr, xm.abs() + xr))
    n = m_lo.shape[-1]
    err = gamma(n + 2) * torch.einsum("bdn,bn->bd", mm.abs(), xm.abs())
    rad = sum_up(rad + err, 3 * n + 4)
    return round_down(mid - rad), round_up(mid + rad)


def _with_gap(x: TaylorModel, slope: Tensor, lo: Tensor, hi: Tensor) -> TaylorModel:
    """``slope * x + [lo, hi]`` (elementwise)."""
    mid = (lo + hi) / 2
    rad = torch.maximum(round_up(hi - mid), round_up(mid - lo))
    return x.scale(slope).shift(mid, rad)


def _relaxed(graph: ConcreteGraph, idx: int, x: TaylorModel) -> TaylorModel:
    """A node through its record's linear relaxation over the input model's range."""
    node = graph.nodes[idx]
    bounds: list = [None] * len(graph.nodes)
    xl, xh = x.bounds()
    bounds[node.inputs[0]] = (xl, xh)
    k_l, b_l, k_u, b_u = relax_node(graph, idx, bounds)
    k = (k_l + k_u) / 2
    if k.shape != xl.shape:
        raise UnsupportedOperationError(f"{node.op} (node {idx}) changes the size of its input; Taylor models "
                                        "compose only elementwise primitives through their relaxations")
    low = _gap(k_l, k, xl, xh, b_l, lower=True)
    high = _gap(k_u, k, xl, xh, b_u, lower=False)
    return _with_gap(x, k, low, high)


def _gap(plane: Tensor, k: Tensor, xl: Tensor, xh: Tensor, offset: Tensor, lower: bool) -> Tensor:
    """The lower (or upper) bound over ``[xl, xh]`` of ``(plane - k) x + offset``, rounded outward."""
    d_lo, d_hi = round_down(plane - k), round_up(plane - k)
    prods = torch.stack([d_lo * xl, d_lo * xh, d_hi * xl, d_hi * xh])
    if lower:
        return round_down(round_down(prods.amin(0)) + offset)
    return round_up(round_up(prods.amax(0)) + offset)


def evaluate(graph: ConcreteGraph, x: TaylorModel) -> TaylorModel:
    """The graph's output on the model ``x`` (the graph's input), node by node (see the module docstring)."""
    vals: list[TaylorModel | None] = [None] * len(graph.nodes)
    for node in graph.nodes[: graph.output + 1]:
        if node.op == "input":
            out = x
        elif node.op == "affine":
            out = None
            for i, w in zip(node.inputs, node.weights, strict=True):
                term = vals[i].affine(w, node.bias if out is None else None)
                out = term if out is None else out + term
        elif node.op == "mul":
            out = vals[node.inputs[0]] * vals[node.inputs[1]]
        elif node.op == "square":
            out = vals[node.inputs[0]].square()
        elif node.op in DERIVATIVES:
            out = apply_function(node.op, vals[node.inputs[0]], node.params)
        else:
            out = _relaxed(graph, node.index, vals[node.inputs[0]])
        vals[node.index] = out
    return vals[graph.output]


def linear_substitution(graph: ConcreteGraph, x: TaylorModel) -> TaylorModel:
    """The graph's output on ``x`` through CROWN's linear bounds over ``x``'s range (see the module docstring)."""
    lo, hi = x.bounds()
    a_l, b_l, a_u, b_u = linear_bounds(graph, lo, hi)
    a, b = (a_l + a_u) / 2, (b_l + b_u) / 2
    gl, _ = interval_matvec(round_down(a_l - a), round_up(a_l - a), lo, hi)
    _, gh = interval_matvec(round_down(a_u - a), round_up(a_u - a), lo, hi)
    low = round_down(gl + round_down(b_l - b))
    high = round_up(gh + round_up(b_u - b))
    mid = (low + high) / 2
    rad = torch.maximum(round_up(high - mid), round_up(mid - low))
    return x.affine(a, b).shift(mid, rad)

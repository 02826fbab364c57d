"""CROWN: backward linear bound propagation through the whole one-step graph.

Bounds of every node that a relaxation needs (pre-activations, factors of products) are computed by
CROWN itself, in topological order. Outputs of elementwise primitives keep their interval bounds: for a
function of one coordinate the exact range over the input's bounds is never looser than a backward pass
through the same relaxation. Every node CROWN bounds is intersected with its interval bounds (both are
sound), so by induction no node -- and not the output -- is looser than IBP.

Upper and lower bounds are computed together: a backward pass bounds ``max C y`` for the rows of
``C = [I; -I]``, so the second half of the rows gives the negated lower bounds.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from ..graph.graph import ConcreteGraph
from .ibp import ibp_node

__all__ = ["backward_bound", "crown_bounds", "relax_node"]

Bounds = tuple[torch.Tensor, torch.Tensor]
# (target node, nonlinear node, default relaxation, bounds) -> relaxation used in that target's pass
RelaxHook = Callable[[int, int, tuple, list], tuple]

_EYES: dict[tuple[int, torch.dtype, torch.device], torch.Tensor] = {}


def _spec(d: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """``[I; -I]`` of size ``2d x d`` (cached)."""
    key = (d, dtype, device)
    if key not in _EYES:
        eye = torch.eye(d, dtype=dtype, device=device)
        _EYES[key] = torch.cat([eye, -eye])
    return _EYES[key]


def _acc(A: dict[int, torch.Tensor], i: int, a: torch.Tensor) -> None:
    prev = A.get(i)
    A[i] = a if prev is None else prev + a


def _center_radius(box: Bounds) -> tuple[torch.Tensor, torch.Tensor]:
    """``(center, radius)`` of the input box as ``[B, n, 1]`` columns."""
    lo, up = box
    return ((lo + up) / 2).unsqueeze(-1), ((up - lo) / 2).unsqueeze(-1)


def backward_bound(
    graph: ConcreteGraph,
    target: int,
    bounds: list[Bounds | None],
    relax: list[tuple | None],
    hook: RelaxHook | None = None,
    input_cr: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> Bounds:
    """CROWN bounds ``(lower, upper)`` of node ``target`` over the input box ``bounds[0]``.

    ``input_cr`` optionally passes the input box's ``(center, radius)`` columns, shared by all passes.

    ``relax[i]`` holds the relaxation of nonlinear node ``i`` with tensors shaped ``[B, 1, d]``.
    """
    lo_in = bounds[0][0]
    batch = lo_in.shape[0]
    d = graph.nodes[target].size
    A: dict[int, torch.Tensor] = {target: _spec(d, lo_in.dtype, lo_in.device).expand(batch, 2 * d, d)}
    bias: torch.Tensor | float = 0.0
    a_in = None
    for idx in range(target, -1, -1):
        a = A.pop(idx, None)
        if a is None:
            continue
        node = graph.nodes[idx]
        if node.op == "affine":
            for i, w in zip(node.inputs, node.weights, strict=True):
                _acc(A, i, a @ w)
            if node.bias is not None:
                bias = bias + a @ node.bias
            continue
        if node.op == "input":
            a_in = a
            continue
        r = relax[idx] if hook is None else hook(target, idx, relax[idx], bounds)
        pos = a >= 0
        if node.op == "mul":
            a_l, c_l, e_l, a_u, c_u, e_u = r
            _acc(A, node.inputs[0], torch.where(pos, a_u, a_l) * a)
            _acc(A, node.inputs[1], torch.where(pos, c_u, c_l) * a)
            bias = bias + (torch.where(pos, e_u, e_l) * a).sum(-1)
        else:
            k_l, b_l, k_u, b_u = r
            _acc(A, node.inputs[0], torch.where(pos, k_u, k_l) * a)
            if node.primitive.lower_bias_zero:
                bias = bias + (a.clamp(min=0) * b_u).sum(-1)
            else:
                bias = bias + (torch.where(pos, b_u, b_l) * a).sum(-1)
    if a_in is not None:
        center, radius = input_cr if input_cr is not None else _center_radius(bounds[0])
        bias = bias + torch.baddbmm((a_in.abs() @ radius), a_in, center).squeeze(-1)
    if not isinstance(bias, torch.Tensor):
        bias = torch.zeros(batch, 2 * d, dtype=lo_in.dtype, device=lo_in.device)
    return -bias[:, d:], bias[:, :d]


def relax_node(graph: ConcreteGraph, idx: int, bounds: list[Bounds | None]) -> tuple:
    """Default relaxation of a nonlinear node from its inputs' bounds (tensors ``[B, d]``)."""
    rel, _ = _relax_and_interval(graph, idx, bounds)
    return type(rel)(*(t.squeeze(1) for t in rel))


def _relax_and_interval(graph: ConcreteGraph, idx: int, bounds: list[Bounds | None]) -> tuple[tuple, Bounds]:
    """Default relaxation of a nonlinear node (tensors ``[B, 1, d]``) and its interval (``[B, d]``)."""
    node = graph.nodes[idx]
    if node.op == "mul":
        (lx, ux), (ly, uy) = bounds[node.inputs[0]], bounds[node.inputs[1]]
        rel, (lo, up) = node.primitive.relax_interval(lx.unsqueeze(1), ux.unsqueeze(1), ly.unsqueeze(1),
                                                      uy.unsqueeze(1))
    else:
        lo, up = bounds[node.inputs[0]]
        rel, (lo, up) = node.primitive.relax_interval(lo.unsqueeze(1), up.unsqueeze(1), node.params)
    return rel, (lo.squeeze(1), up.squeeze(1))


def crown_bounds(
    graph: ConcreteGraph,
    lower: torch.Tensor,
    upper: torch.Tensor,
    hook: RelaxHook | None = None,
    return_all: bool = False,
    known: dict[int, Bounds] | None = None,
) -> Bounds | tuple[Bounds, list[Bounds | None]]:
    """CROWN bounds of the graph output over the input box ``[lower, upper]`` (shape ``[B, n]``).

    With ``return_all`` also returns the bounds of every node (the intermediate bounds). ``hook`` lets
    alpha-CROWN substitute optimised relaxations per backward pass. ``known`` maps node indices to bounds
    ``(lower, upper)`` (shape ``[B, size]``) already known to hold; each is intersected with what CROWN
    computes for that node, before any later node uses it (the unrolled bounds of
    [reachopt.bounds.unrolled][] pass the earlier reachable boxes and node bounds this way).
    """
    n = len(graph.nodes)
    bounds: list[Bounds | None] = [None] * n
    relax: list[tuple | None] = [None] * n
    bounds[0] = (lower, upper)
    input_cr = _center_radius(bounds[0])
    for node in graph.nodes[1 : graph.output + 1]:
        idx = node.index
        wants = idx == graph.output or idx in graph.needs_bounds
        interval = None
        if node.op != "affine":
            relax[idx], interval = _relax_and_interval(graph, idx, bounds)
        if wants and node.op in ("affine", "mul") and not node.exact_from_input:
            lo, up = backward_bound(graph, idx, bounds, relax, hook, input_cr)
            ilo, iup = interval if interval is not None else ibp_node(node, bounds)  # never looser than IBP
            bounds[idx] = (torch.maximum(lo, ilo), torch.minimum(up, iup))
        else:
            bounds[idx] = interval if interval is not None else ibp_node(node, bounds)
        if known is not None and idx in known:
            (lo, up), (klo, kup) = bounds[idx], known[idx]
            bounds[idx] = (torch.maximum(lo, klo), torch.minimum(up, kup))
    if return_all:
        return bounds[graph.output], bounds
    return bounds[graph.output]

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
from ..primitives.rounding import is_rigorous, widen_interval, widen_relaxation
from .ibp import ibp_node
from .rounding_ledger import RoundingLedger, rigorous_radius

__all__ = ["backward_bound", "backward_pass", "crown_bounds", "linear_bounds", "relax_node"]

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
    """``(center, radius)`` of the input box as ``[B, n, 1]`` columns (in float64 the radius is rounded up, so
    that ``[center - radius, center + radius]`` contains the box)."""
    lo, up = box
    center = (lo + up) / 2
    radius = rigorous_radius(lo, up, center) if is_rigorous(lo) else (up - lo) / 2
    return center.unsqueeze(-1), radius.unsqueeze(-1)


def _through_relaxation(node, a: torch.Tensor, r: tuple, A: dict, ledger: RoundingLedger | None,
                        default: bool) -> torch.Tensor:
    """Replace a nonlinear node by its relaxation's planes in the multipliers ``A``; returns the bias term."""
    pos = a >= 0
    if node.op == "mul":
        a_l, c_l, e_l, a_u, c_u, e_u = r
        terms = [(node.inputs[0], torch.where(pos, a_u, a_l) * a), (node.inputs[1], torch.where(pos, c_u, c_l) * a)]
        offset = torch.where(pos, e_u, e_l) * a
    else:
        k_l, b_l, k_u, b_u = r
        terms = [(node.inputs[0], torch.where(pos, k_u, k_l) * a)]
        offset = a.clamp(min=0) * b_u if node.primitive.lower_bias_zero else torch.where(pos, b_u, b_l) * a
    if ledger is not None:
        ledger.through_relaxation(a, node, r, default)
    for i, t in terms:
        _acc(A, i, t)
    return offset.sum(-1)


def _hooked(graph: ConcreteGraph, target: int, idx: int, relax: list, bounds: list, hook: RelaxHook | None):
    """The relaxation of node ``idx`` in ``target``'s pass: the default one, or the hook's (rounded outward)."""
    if hook is None:
        return relax[idx]
    r = hook(target, idx, relax[idx], bounds)
    if r is relax[idx] or not is_rigorous(bounds[0][0]):
        return r
    node = graph.nodes[idx]
    inputs = tuple((bounds[i][0].unsqueeze(1), bounds[i][1].unsqueeze(1)) for i in node.inputs)
    out = bounds[idx] if bounds[idx] is not None else ibp_node(node, bounds)  # a product's own pass: not yet bounded
    return widen_relaxation(r, inputs, (out[0].unsqueeze(1), out[1].unsqueeze(1)))


def backward_pass(graph: ConcreteGraph, target: int, bounds: list[Bounds | None], relax: list[tuple | None],
                  hook: RelaxHook | None = None, mags: dict | None = None) -> tuple:
    """CROWN's backward pass from node ``target``, before the input is concretized: ``(a_in, bias, ledger)``.

    Rows ``0..d-1`` of ``a_in`` (``[B, 2d, n]``) and ``bias`` bound the node from above, rows ``d..2d-1`` its
    negation: ``y <= a_in[:, :d] x + bias[:, :d]`` and ``-y <= a_in[:, d:] x + bias[:, d:]`` for ``x`` in the input
    box ``bounds[0]``; ``a_in`` is ``None`` when the node does not depend on the input. ``ledger`` is the pass's
    [RoundingLedger][reachopt.bounds.rounding_ledger.RoundingLedger] in float64 (``None`` otherwise): its ``close``
    makes the bias rigorous.
    """
    lo_in = bounds[0][0]
    batch = lo_in.shape[0]
    d = graph.nodes[target].size
    ledger = None
    if is_rigorous(lo_in):
        ledger = RoundingLedger(bounds, 2 * d, max(n.size for n in graph.nodes), len(graph.nodes), mags)
    A: dict[int, torch.Tensor] = {target: _spec(d, lo_in.dtype, lo_in.device).expand(batch, 2 * d, d)}
    bias: torch.Tensor | float = 0.0
    a_in = None
    for idx in range(target, -1, -1):
        a = A.pop(idx, None)
        if a is None:
            continue
        node = graph.nodes[idx]
        if node.op == "affine":
            if ledger is not None:
                ledger.through_affine(a, node)
            for i, w in zip(node.inputs, node.weights, strict=True):
                _acc(A, i, a @ w)
            if node.bias is not None:
                bias = bias + a @ node.bias
        elif node.op == "input":
            a_in = a
        else:
            r = _hooked(graph, target, idx, relax, bounds, hook)
            bias = bias + _through_relaxation(node, a, r, A, ledger, r is relax[idx])
    return a_in, bias, ledger


def backward_bound(
    graph: ConcreteGraph,
    target: int,
    bounds: list[Bounds | None],
    relax: list[tuple | None],
    hook: RelaxHook | None = None,
    input_cr: tuple[torch.Tensor, torch.Tensor] | None = None,
    mags: dict | None = None,
) -> Bounds:
    """CROWN bounds ``(lower, upper)`` of node ``target`` over the input box ``bounds[0]``.

    ``input_cr`` optionally passes the input box's ``(center, radius)`` columns, shared by all passes, and ``mags``
    a dict in which the passes of one computation share the nodes' magnitudes (for the rounding ledger).

    ``relax[i]`` holds the relaxation of nonlinear node ``i`` with tensors shaped ``[B, 1, d]``. In float64 the
    pass's rounding errors are bounded and added ([reachopt.bounds.rounding_ledger][]): the bounds are rigorous.
    """
    a_in, bias, ledger = backward_pass(graph, target, bounds, relax, hook, mags)
    lo_in = bounds[0][0]
    batch, d = lo_in.shape[0], graph.nodes[target].size
    if a_in is not None:
        center, radius = input_cr if input_cr is not None else _center_radius(bounds[0])
        bias = bias + torch.baddbmm((a_in.abs() @ radius), a_in, center).squeeze(-1)
        if ledger is not None:
            ledger.concretized(a_in, center, radius)
    if not isinstance(bias, torch.Tensor):
        bias = torch.zeros(batch, 2 * d, dtype=lo_in.dtype, device=lo_in.device)
    if ledger is not None:
        bias = ledger.close(bias)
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
        inputs = ((lx.unsqueeze(1), ux.unsqueeze(1)), (ly.unsqueeze(1), uy.unsqueeze(1)))
        rel, (lo, up) = node.primitive.relax_interval(*inputs[0], *inputs[1])
    else:
        lo, up = bounds[node.inputs[0]]
        inputs = ((lo.unsqueeze(1), up.unsqueeze(1)),)
        rel, (lo, up) = node.primitive.relax_interval(*inputs[0], node.params)
    if is_rigorous(lo) and not getattr(node.primitive, "rounded", False):  # planes and range exact arithmetic holds
        lo, up = widen_interval(lo, up)
        rel = widen_relaxation(rel, inputs, (lo, up))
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
    bounds, _ = _forward(graph, lower, upper, hook, known, graph.output + 1)
    if return_all:
        return bounds[graph.output], bounds
    return bounds[graph.output]


def _forward(graph: ConcreteGraph, lower: torch.Tensor, upper: torch.Tensor, hook: RelaxHook | None,
             known: dict[int, Bounds] | None, stop: int) -> tuple[list[Bounds | None], list[tuple | None]]:
    """The bounds of nodes ``1 .. stop - 1`` and the relaxations of the nonlinear ones among them."""
    n = len(graph.nodes)
    bounds: list[Bounds | None] = [None] * n
    relax: list[tuple | None] = [None] * n
    bounds[0] = (lower, upper)
    input_cr = _center_radius(bounds[0])
    mags: dict = {}
    for node in graph.nodes[1:stop]:
        idx = node.index
        wants = idx == graph.output or idx in graph.needs_bounds
        interval = None
        if node.op != "affine":
            relax[idx], interval = _relax_and_interval(graph, idx, bounds)
        if wants and node.op in ("affine", "mul") and not node.interval_suffices:
            lo, up = backward_bound(graph, idx, bounds, relax, hook, input_cr, mags)
            ilo, iup = interval if interval is not None else ibp_node(node, bounds)  # never looser than IBP
            bounds[idx] = (torch.maximum(lo, ilo), torch.minimum(up, iup))
        else:
            bounds[idx] = interval if interval is not None else ibp_node(node, bounds)
        if known is not None and idx in known:
            (lo, up), (klo, kup) = bounds[idx], known[idx]
            bounds[idx] = (torch.maximum(lo, klo), torch.minimum(up, kup))
    return bounds, relax


def linear_bounds(graph: ConcreteGraph, lower: torch.Tensor, upper: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """CROWN's linear bounds of the graph output over the input box: ``(A_l, b_l, A_u, b_u)`` with
    ``A_l x + b_l <= y(x) <= A_u x + b_u`` for every ``x`` in ``[lower, upper]`` (``A`` ``[B, d, n]``, ``b``
    ``[B, d]``). In float64 the biases carry the pass's rounding errors: the planes hold in exact arithmetic."""
    bounds, relax = _forward(graph, lower, upper, None, None, graph.output)  # every node before the output
    out = graph.nodes[graph.output]
    if out.op != "affine":
        relax[out.index] = _relax_and_interval(graph, out.index, bounds)[0]
    a_in, bias, ledger = backward_pass(graph, graph.output, bounds, relax)
    batch, d, n = lower.shape[0], graph.nodes[graph.output].size, lower.shape[-1]
    if a_in is None:
        a_in = torch.zeros(batch, 2 * d, n, dtype=lower.dtype, device=lower.device)
    if not isinstance(bias, torch.Tensor):
        bias = torch.zeros(batch, 2 * d, dtype=lower.dtype, device=lower.device)
    if ledger is not None:
        center, radius = _center_radius(bounds[0])
        ledger.concretized(a_in, center, radius)
        bias = ledger.close(bias)
    return -a_in[:, d:], -bias[:, d:], a_in[:, :d], bias[:, :d]

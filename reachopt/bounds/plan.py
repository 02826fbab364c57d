"""Planned CROWN: the bounds of [`crown_bounds`][reachopt.bounds.crown.crown_bounds] with far fewer operations.

A [`CrownPlan`][reachopt.bounds.plan.CrownPlan] is built once per graph structure. It fixes, ahead of time,
which node gets which bound (interval rule or a backward pass), which nodes each backward pass visits (in
descending order, only those its target reaches), and which per-epoch tensors every operation reads. At run
time the step is a straight sequence of tensor operations on a flat list of tensors, which is also what
makes it traceable and compilable once (see [`reachopt.bounds.compiled`][reachopt.bounds.compiled]).

The arithmetic is CROWN's own, with five savings that do not change the bounds (beyond rounding):

* a backward pass from an affine target starts at the stacked ``[W; -W]`` (and ``[b; -b]``) instead of
  multiplying an identity ``[I; -I]`` through it;
* its coefficient matrices stay two-dimensional (the same for every box of the batch) until the pass meets
  the first relaxation, so products of consecutive weights are computed once, not once per box;
* a pass that meets no relaxation is exact (an affine map of the input box), so it skips the
  intersection with the node's interval bound, which it can only match;
* at large batches, coefficients still shared by every box that meet a relaxation stay factored into the shared
  matrix and the per-box slopes (``_Factored``) until the next affine node or the
  input contracts them, instead of being expanded into one ``[B, rows, d]`` tensor;
* independent nonlinear nodes whose primitives share a
  [`group_key`][reachopt.primitives.base.Primitive.group_key] (the products of a plant, its sines and cosines)
  are relaxed in one call over their inputs side by side, the same arithmetic per element with a fraction of the
  operations.

The per-epoch tensors ([`CrownPlan.tensors`][reachopt.bounds.plan.CrownPlan.tensors]) are derived from a
[`ConcreteGraph`][reachopt.graph.graph.ConcreteGraph] once per reach and keep the parameters' gradients.
"""

from __future__ import annotations

import contextvars
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

import torch

from ..graph.graph import ConcreteGraph

__all__ = ["CrownPlan", "batchable_derivatives", "step_vjp"]

Bounds = tuple[torch.Tensor, torch.Tensor]


@dataclass(frozen=True)
class _Node:
    """Static description of one node: what it is and which tensor slots it reads."""

    index: int
    op: str
    inputs: tuple[int, ...]
    size: int
    weights: tuple[int, ...] = ()  # slots of W_i (affine)
    bias: int | None = None  # slot of b (affine)
    interval: tuple[int, ...] = ()  # slots of the interval matrices [[W+, W-], [W-, W+]]^T (affine)
    params: tuple[tuple[str, int], ...] = ()  # (name, slot) of per-element parameters (elementwise)
    backward: int | None = None  # index into CrownPlan.passes when CROWN bounds this node


@dataclass(frozen=True)
class _Group:
    """Nonlinear nodes relaxed in one call: their inputs are all bounded before the first member is reached."""

    members: tuple[int, ...]  # node indices, ascending
    sizes: tuple[int, ...]
    primitive: object  # the primitive relaxing the concatenation
    params: tuple[tuple[str, int], ...]  # (name, slot) of the concatenated per-element parameters


@dataclass(frozen=True)
class _Pass:
    """One backward pass: its start (slots of ``[W_i; -W_i]`` per input, or of ``[I; -I]``) and its visits."""

    target: int
    size: int
    start: tuple[tuple[int, int], ...]  # (input node, slot of [W_i; -W_i]); empty: start at the target
    start_bias: int | None  # slot of [b; -b]
    spec: int | None  # slot of [I; -I] when the pass starts at the target itself (a product)
    visits: tuple[int, ...]  # nodes receiving coefficients, in descending order
    relaxed: bool  # whether the pass meets a relaxation (else it is exact)


class CrownPlan:
    """The static schedule of one CROWN step on a graph's structure (see the module docstring).

    A plan depends only on the graph's structure (ops, edges, sizes, which nodes need bounds), never on
    weight values: one plan serves every epoch of a training run.
    """

    def __init__(self, graph: ConcreteGraph) -> None:
        self.output = graph.output
        self.input_size = graph.nodes[0].size
        self.output_size = graph.nodes[graph.output].size
        self.primitives = {n.index: n.primitive for n in graph.nodes}
        self._slots: list[tuple] = []  # how each per-epoch tensor is derived from the concrete graph
        self.passes: list[_Pass] = []
        self.nodes: list[_Node] = []
        for n in graph.nodes[: graph.output + 1]:
            self.nodes.append(self._plan_node(graph, n))
        self.groups: dict[int, _Group] = self._plan_groups(graph)  # first member -> group
        #: elements of the per-box coefficient matrices one box's step builds (in every backward pass, those of
        #: the nodes after its first relaxation): a measure of the step's arithmetic per box
        self.box_coefficients = sum(self._box_coefficients(p) for p in self.passes)
        #: whether every node's relaxation is elementwise in its inputs' bounds
        #: ([`Primitive.elementwise`][reachopt.primitives.base.Primitive.elementwise])
        self.elementwise = all(prim.elementwise for prim in self.primitives.values())
        with torch.no_grad():
            self.shapes = [tuple(t.shape) for t in self.tensors(graph)]

    # ------------------------------------------------------------------ building
    def _slot(self, recipe: tuple) -> int:
        if recipe not in self._slots:
            self._slots.append(recipe)
        return self._slots.index(recipe)

    def _plan_node(self, graph: ConcreteGraph, n) -> _Node:
        if n.op == "input":
            return _Node(n.index, n.op, n.inputs, n.size)
        if n.op != "affine":
            params = tuple((k, self._slot(("param", n.index, k))) for k in sorted(n.params))
            node = _Node(n.index, n.op, n.inputs, n.size, params=params)
        else:
            w = tuple(self._slot(("weight", n.index, j)) for j in range(len(n.inputs)))
            b = self._slot(("bias", n.index)) if n.bias is not None else None
            m = tuple(self._slot(("interval", n.index, j)) for j in range(len(n.inputs)))
            node = _Node(n.index, n.op, n.inputs, n.size, weights=w, bias=b, interval=m)
        wants = n.index == graph.output or n.index in graph.needs_bounds
        if wants and n.op in ("affine", "mul") and not n.interval_suffices:
            self.passes.append(self._plan_pass(graph, n))
            node = _Node(**{**node.__dict__, "backward": len(self.passes) - 1})
        return node

    def _plan_groups(self, graph: ConcreteGraph) -> dict[int, _Group]:
        """Groups of independent nonlinear nodes with one relaxation call each (single nodes are not grouped)."""
        found: dict[int, list[int]] = {}
        open_group: dict[object, int] = {}  # key -> first member of the group still collecting
        for n in graph.nodes[1 : graph.output + 1]:
            key = n.primitive.group_key() if n.op != "affine" else None
            if key is None:
                continue
            first = open_group.get(key)
            if first is not None and all(i < first for i in n.inputs):
                found[first].append(n.index)
            else:
                open_group[key], found[n.index] = n.index, [n.index]
        groups = {}
        for first, members in found.items():
            if len(members) < 2:
                continue
            sizes = tuple(graph.nodes[i].size for i in members)
            prim, pieces = graph.nodes[first].primitive.grouped([graph.nodes[i].primitive for i in members], sizes)
            params = tuple((k, self._slot(("group", tuple(v)))) for k, v in sorted(pieces.items()))
            groups[first] = _Group(tuple(members), sizes, prim, params)
        return groups

    def _box_coefficients(self, p: _Pass) -> int:
        total, per_box = 0, False
        for idx in p.visits:
            node = self.nodes[idx]
            total += 2 * p.size * node.size if per_box else 0
            per_box = per_box or node.op not in ("input", "affine")
        return total

    def _plan_pass(self, graph: ConcreteGraph, target) -> _Pass:
        reached = {target.index}
        for idx in range(target.index, -1, -1):
            if idx in reached:
                reached.update(graph.nodes[idx].inputs)
        if target.op == "affine":
            start = tuple((i, self._slot(("stacked", target.index, j))) for j, i in enumerate(target.inputs))
            bias = self._slot(("stacked_bias", target.index)) if target.bias is not None else None
            spec, visits = None, sorted(reached - {target.index}, reverse=True)
        else:
            start, bias, spec = (), None, self._slot(("spec", target.size))
            visits = sorted(reached, reverse=True)
        relaxed = any(graph.nodes[i].op not in ("input", "affine") for i in visits)
        return _Pass(target.index, target.size, start, bias, spec, tuple(visits), relaxed)

    # ------------------------------------------------------------------ per-epoch tensors
    @property
    def n_tensors(self) -> int:
        """Length of the list [`tensors`][reachopt.bounds.plan.CrownPlan.tensors] returns."""
        return len(self._slots)

    def tensors(self, graph: ConcreteGraph) -> list[torch.Tensor]:
        """The per-epoch tensors the step reads, derived from ``graph`` (differentiable in its weights)."""
        return [_derive(graph, recipe) for recipe in self._slots]

    # ------------------------------------------------------------------ the step
    def bounds(self, tensors: Sequence[torch.Tensor], lower: torch.Tensor, upper: torch.Tensor) -> Bounds:
        """CROWN bounds ``(lower, upper)`` of the graph output over the boxes ``[lower, upper]`` (``[B, n]``)."""
        n = len(self.nodes)
        bounds: list[Bounds | None] = [None] * n
        relax: list[tuple | None] = [None] * n
        bounds[0] = (lower, upper)
        cr = ((lower + upper) / 2, (upper - lower) / 2)
        grouped: dict[int, tuple] = {}
        for node in self.nodes[1:]:
            interval = None
            if node.index in self.groups:
                grouped.update(self._relax_group(self.groups[node.index], tensors, bounds))
            if node.index in grouped:
                relax[node.index], interval = grouped.pop(node.index)
            elif node.op != "affine":
                relax[node.index], interval = self._relax(node, tensors, bounds)
            if node.backward is None:
                bounds[node.index] = interval if interval is not None else _ibp_affine(node, tensors, bounds)
                continue
            p = self.passes[node.backward]
            lo, up = self._backward(p, tensors, relax, cr)
            if p.relaxed:  # never looser than the interval rule (an exact pass cannot be)
                ilo, iup = interval if interval is not None else _ibp_affine(node, tensors, bounds)
                lo, up = _intersect(lo, up, ilo, iup)
            bounds[node.index] = (lo, up)
        return bounds[self.output]

    def _relax(self, node: _Node, tensors, bounds) -> tuple[tuple, Bounds]:
        """Default relaxation (tensors ``[B, 1, d]``) and interval (``[B, d]``) of a nonlinear node."""
        prim = self.primitives[node.index]
        if node.op == "mul":
            (lx, ux), (ly, uy) = bounds[node.inputs[0]], bounds[node.inputs[1]]
            rel, (lo, up) = prim.relax_interval(lx.unsqueeze(1), ux.unsqueeze(1), ly.unsqueeze(1), uy.unsqueeze(1))
        else:
            lo, up = bounds[node.inputs[0]]
            params = {k: tensors[s] for k, s in node.params}
            rel, (lo, up) = prim.relax_interval(lo.unsqueeze(1), up.unsqueeze(1), params)
        return rel, (lo.squeeze(1), up.squeeze(1))

    def _relax_group(self, group: _Group, tensors, bounds) -> dict[int, tuple]:
        """Relaxations and intervals of every member of ``group`` from one call over their inputs side by side."""
        nodes = [self.nodes[i] for i in group.members]
        sides = []
        for j in range(len(nodes[0].inputs)):
            for k in range(2):
                sides.append(torch.cat([bounds[n.inputs[j]][k] for n in nodes], -1).unsqueeze(1))
        if nodes[0].op == "mul":
            rel, (lo, up) = group.primitive.relax_interval(*sides)
        else:
            rel, (lo, up) = group.primitive.relax_interval(*sides, {k: tensors[s] for k, s in group.params})
        parts = [t.split(group.sizes, -1) for t in rel]
        los, ups = lo.squeeze(1).split(group.sizes, -1), up.squeeze(1).split(group.sizes, -1)
        return {n.index: (type(rel)(*(p[m] for p in parts)), (los[m], ups[m])) for m, n in enumerate(nodes)}

    def _backward(self, p: _Pass, tensors, relax, cr, per_row: bool = False) -> Bounds:
        """One backward pass: ``max C y`` for ``C = [I; -I]`` over the input box, as ``(lower, upper)``; ``per_row``:
        relaxations and ``cr`` given per row of the pass, ``[B, rows, d]`` (as ``StepJacobian`` gives them)."""
        A: dict[int, torch.Tensor | _Factored] = {}
        for i, s in p.start:
            _acc(A, i, tensors[s])
        if p.spec is not None:
            A[p.target] = tensors[p.spec]
        bias = tensors[p.start_bias] if p.start_bias is not None else None
        for idx in p.visits:
            a = A.pop(idx)
            node = self.nodes[idx]
            if node.op == "input":
                term = (a * cr[0]).sum(-1) + (a.abs() * cr[1]).sum(-1) if per_row else (
                    a.concretize(cr) if isinstance(a, _Factored) else _concretize(a, cr))
                bias = _add(bias, term)
            elif node.op == "affine":
                for i, s in zip(node.inputs, node.weights, strict=True):
                    _acc(A, i, a @ tensors[s])
                if node.bias is not None:
                    bias = _add(bias, _times_vector(a, tensors[node.bias]))
            else:
                bias = _add(bias, self._through_relaxation(node, _dense(a), relax[idx], A, cr[0].shape[0],
                                                           factored=not per_row))
        if bias.dim() == 1:  # no box-dependent term (cannot happen with an input term, kept for safety)
            bias = bias.expand(cr[0].shape[0], -1)
        d = p.size
        return -bias[:, d:], bias[:, :d]

    def _through_relaxation(self, node: _Node, a: torch.Tensor, r: tuple, A: dict, boxes: int,
                            factored: bool = True) -> torch.Tensor:
        """Push coefficients ``a`` through a relaxed node; returns the bias term it adds (``[B, rows]``).

        Coefficients still shared by every box (``a`` two-dimensional) leave factored when the node they reach is
        affine or the input and the batch is large (see ``_Factored``), unless ``factored`` is false.
        """
        if node.op == "mul":
            a_l, c_l, e_l, a_u, c_u, e_u = r
            slopes, offsets = ((node.inputs[0], a_l, a_u), (node.inputs[1], c_l, c_u)), (e_l, e_u)
            bias_zero = False
        else:
            k_l, b_l, k_u, b_u = r
            slopes, offsets = ((node.inputs[0], k_l, k_u),), (b_l, b_u)
            bias_zero = self.primitives[node.index].lower_bias_zero
        if factored and a.dim() == 2 and boxes * a.numel() >= FACTORED_MIN:
            coef = _Factored.split(a)
            for i, lo, up in slopes:
                if self.nodes[i].op in ("affine", "input"):
                    _acc(A, i, coef.scaled(lo, up, boxes))
                else:
                    _acc(A, i, coef.scaled(lo, up, boxes).dense())
            if bias_zero:
                return _rows2(offsets[1], boxes) @ coef.pos.T
            return coef.scaled(*offsets, boxes).apply(None)
        if _BATCHABLE.get():  # the same products as below, without a selection (see _split)
            a_pos, a_neg = _split(a)
            for i, lo, up in slopes:
                _acc(A, i, a_pos * up + a_neg * lo)
            if bias_zero:
                return (a_pos * offsets[1]).sum(-1)
            return (a_pos * offsets[1] + a_neg * offsets[0]).sum(-1)
        pos = a >= 0
        for i, lo, up in slopes:
            _acc(A, i, torch.where(pos, up, lo) * a)
        if bias_zero:
            return (a.clamp(min=0) * offsets[1]).sum(-1)
        return (torch.where(pos, offsets[1], offsets[0]) * a).sum(-1)


#: a relaxation met by coefficients shared by all boxes keeps them factored from this many elements of the dense
#: ``[B, rows, d]`` product on (below it, at a few boxes, the extra operations cost more than they save)
FACTORED_MIN = 8192


class _Factored:
    """Per-box coefficients ``a+ diag(up_b) + a- diag(lo_b)`` kept as their factors.

    A relaxation met by coefficients ``a`` (``[rows, d]``) still shared by every box gives each box ``b`` the
    coefficients ``where(a >= 0, up_b, lo_b) * a``. Materialised, that is a ``[B, rows, d]`` tensor built by
    elementwise operations, which the next affine node or the input then only contracts. Kept as the shared
    ``coef = [a+, a-]`` (``[rows, 2d]``) times the per-box diagonal ``scale = [up_b, lo_b]`` (``[B, 2d]``), the
    contraction is one matrix product with the smaller side scaled first. The products per element are the same
    (one of ``a+``, ``a-`` is zero there), summed in another order.
    """

    __slots__ = ("coef", "scale")

    def __init__(self, coef: torch.Tensor, scale: torch.Tensor | None = None) -> None:
        self.coef, self.scale = coef, scale

    @staticmethod
    def split(a: torch.Tensor) -> _Factored:
        """The factors of ``a`` (``[rows, d]``), not yet scaled."""
        return _Factored(torch.cat(_split(a), -1))

    @property
    def pos(self) -> torch.Tensor:
        """``a+`` (``[rows, d]``)."""
        return self.coef[:, : self.coef.shape[1] // 2]

    def scaled(self, lo: torch.Tensor, up: torch.Tensor, boxes: int) -> _Factored:
        """These factors with the per-box slopes ``lo``, ``up`` (``[B, 1, d]``, or broadcastable to it)."""
        return _Factored(self.coef, torch.cat([_rows2(up, boxes), _rows2(lo, boxes)], -1))

    def dense(self) -> torch.Tensor:
        """The coefficients materialised, ``[B, rows, d]``."""
        d = self.coef.shape[1] // 2
        return self.coef[:, :d] * self.scale[:, None, :d] + self.coef[:, d:] * self.scale[:, None, d:]

    def __matmul__(self, w: torch.Tensor) -> torch.Tensor:
        """``a @ w`` per box (``[B, rows, n]``) for a weight ``w`` (``[d, n]``)."""
        return self.coef @ (self.scale.unsqueeze(-1) * torch.cat([w, w]))

    def apply(self, v: torch.Tensor | None) -> torch.Tensor:
        """``a @ v`` per box (``[B, rows]``) for a vector ``v`` (``[d]``; ``None``: ones)."""
        s = self.scale if v is None else self.scale * torch.cat([v, v])
        return s @ self.coef.T

    def concretize(self, cr: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        """``max`` of ``a x`` over the boxes ``center +- radius`` (as ``_concretize``: ``a c + |a| r``)."""
        center, radius = (torch.cat([t, t], -1) for t in cr)
        d = self.coef.shape[1] // 2
        magnitude = torch.cat([self.coef[:, :d], -self.coef[:, d:]], -1)
        return (self.scale * center) @ self.coef.T + (self.scale.abs() * radius) @ magnitude.T


def step_vjp(
    fn: Callable[..., Bounds], params: Sequence[torch.Tensor], lower: torch.Tensor, upper: torch.Tensor,
    g_lower: torch.Tensor, g_upper: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
    """Vector-Jacobian product of one step ``fn(params, lower, upper) -> (lower', upper')`` by autograd.

    Returns the cotangents of ``lower``, ``upper`` and of every tensor of ``params`` for the output cotangent
    ``(g_lower, g_upper)`` (zeros where the output does not depend on an input). Also what the compiled backward
    kernel ([`reachopt.bounds.compiled`][reachopt.bounds.compiled]) is traced from.
    """
    with torch.enable_grad():
        ps = [_leaf(p) for p in params]
        lo, up = _leaf(lower), _leaf(upper)
        out = fn(ps, lo, up)
        grads = torch.autograd.grad(out, (lo, up, *ps), (g_lower, g_upper), allow_unused=True)
    g = [torch.zeros_like(x) if gr is None else gr for gr, x in zip(grads, (lo, up, *ps), strict=True)]
    return g[0], g[1], g[2:]


def _leaf(x: torch.Tensor) -> torch.Tensor:
    """A fresh autograd leaf with ``x``'s value (copied out of an inference tensor, which cannot be one)."""
    return (x.clone() if x.is_inference() else x.detach()).requires_grad_(True)


def _acc(A: dict, i: int, a) -> None:
    prev = A.get(i)
    A[i] = a if prev is None else _dense(prev) + _dense(a)


_BATCHABLE: contextvars.ContextVar[bool] = contextvars.ContextVar("reachopt_batchable_derivatives", default=False)


@contextmanager
def batchable_derivatives() -> Iterator[None]:
    """Steps bounded within this context are recorded for a backward over many cotangents at once.

    Autograd's batched backward (``torch.autograd.grad(..., is_grads_batched=True)``) batches most derivatives
    but loops one cotangent at a time through those of ``where``, ``clamp``, ``maximum``/``minimum`` and
    matrix-vector products. Within this context the plan computes the same values by operations whose derivatives
    it batches (and with the same derivatives); outside it keeps the forms with the fewest operations.
    """
    token = _BATCHABLE.set(True)
    try:
        yield
    finally:
        _BATCHABLE.reset(token)


def _intersect(lo: torch.Tensor, up: torch.Tensor, ilo: torch.Tensor, iup: torch.Tensor) -> Bounds:
    """``[max(lo, ilo), min(up, iup)]``; for a batched backward as reductions over the stacked pairs (the same
    values and the same derivative: ties share the cotangent equally)."""
    if not _BATCHABLE.get():
        return torch.maximum(lo, ilo), torch.minimum(up, iup)
    return torch.stack([lo, ilo]).amax(0), torch.stack([up, iup]).amin(0)


def _split(a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(a+, a-)`` with ``a = a+ + a-`` exactly (one of them is zero per element; ``a+`` where ``a >= 0``).

    Built from a product with the sign mask and a difference: the same derivative as the selection
    ``where(a >= 0, ...)`` (zeros count as positive), and one that a batched backward batches.
    """
    a_pos = a * (a >= 0).to(a.dtype)
    return a_pos, a - a_pos


def _times_vector(a, v: torch.Tensor) -> torch.Tensor:
    """``a @ v`` of coefficients ``a`` (``[rows, d]``, ``[B, rows, d]`` or factored) and a vector ``v`` (``[d]``);
    for a batched backward per box as a matrix product with one column."""
    if isinstance(a, _Factored):
        return a.apply(v)
    if a.dim() == 2 or not _BATCHABLE.get():
        return a @ v
    return (a @ v.unsqueeze(-1)).squeeze(-1)


def _dense(a) -> torch.Tensor:
    return a.dense() if isinstance(a, _Factored) else a


def _rows2(t: torch.Tensor, boxes: int) -> torch.Tensor:
    """A relaxation tensor (``[B, 1, d]``, or broadcastable to it) as ``[B, d]``."""
    return t.expand(boxes, 1, t.shape[-1])[:, 0]


def _add(x: torch.Tensor | None, y: torch.Tensor) -> torch.Tensor:
    return y if x is None else x + y


def _concretize(a: torch.Tensor, cr: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """``max`` of ``a x`` over the boxes ``center +- radius``: ``a c + |a| r`` (``[B, rows]``)."""
    center, radius = cr
    if a.dim() == 2:
        return center @ a.T + radius @ a.abs().T
    return torch.baddbmm(a.abs() @ radius.unsqueeze(-1), a, center.unsqueeze(-1)).squeeze(-1)


def _ibp_affine(node: _Node, tensors, bounds) -> Bounds:
    """Interval of an affine node from its inputs' intervals (the stacked ``[l, u] @ M`` rule)."""
    out = None
    for i, s in zip(node.inputs, node.interval, strict=True):
        term = torch.cat(bounds[i], -1) @ tensors[s]
        out = term if out is None else out + term
    lo, up = out[:, : node.size], out[:, node.size :]
    if node.bias is not None:
        lo, up = lo + tensors[node.bias], up + tensors[node.bias]
    return lo, up


def _derive(graph: ConcreteGraph, recipe: tuple) -> torch.Tensor:
    """One per-epoch tensor of a plan from the concrete graph."""
    kind = recipe[0]
    if kind == "group":  # concatenated constants of a group, from (value, size) pieces
        return torch.cat([torch.full((size,), float(value), dtype=graph.dtype, device=graph.device)
                          for value, size in recipe[1]])
    if kind == "spec":
        eye = torch.eye(recipe[1], dtype=graph.dtype, device=graph.device)
        return torch.cat([eye, -eye])
    node = graph.nodes[recipe[1]]
    if kind == "weight":
        return node.weights[recipe[2]]
    if kind == "bias":
        return node.bias
    if kind == "param":
        return node.params[recipe[2]]
    if kind == "interval":
        return node.interval_weights[recipe[2]]
    if kind == "stacked":
        w = node.weights[recipe[2]]
        return torch.cat([w, -w])
    return torch.cat([node.bias, -node.bias])  # "stacked_bias"

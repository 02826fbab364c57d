"""The captured one-step graph: nodes of primitives over flat per-sample vectors.

A [`Graph`][reachopt.graph.graph.Graph] is produced once per closed loop by
[`reachopt.capture.capture`][reachopt.graph.capture.capture]. Every value is
a flat vector per sample (shape ``[B, size]``); structural operations (indexing, stacking,
reshaping) and all affine arithmetic have been folded into ``affine`` nodes ``y = sum_i W_i x_i + b``.
The remaining nodes are primitive records from
[`reachopt.primitives.PRIMITIVES`][reachopt.primitives.PRIMITIVES].

[`Graph.materialize`][reachopt.graph.graph.Graph.materialize] evaluates the weight expressions for one dtype/device,
giving a
[`ConcreteGraph`][reachopt.graph.graph.ConcreteGraph] that the bound methods read; it is cheap and keeps parameter
gradients.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ..primitives import PRIMITIVES, Primitive
from .expr import Expr
from .expr import add as add_expr
from .expr import matmul as matmul_expr

__all__ = ["ConcreteGraph", "ConcreteNode", "Graph", "Node"]


@dataclass
class Node:
    """One operation of a captured graph.

    Attributes:
        index: position in topological order (node 0 is the input).
        op: primitive name (``"input"``, ``"affine"``, ``"relu"``, ``"mul"``, ...).
        inputs: indices of the input nodes.
        size: flat per-sample size of the value.
        weights: for ``affine``, one weight expression ``[size, input size]`` per input.
        bias: for ``affine``, the bias expression ``[size]`` (or ``None``).
        params: per-element parameters of elementwise primitives (e.g. clamp limits).
        origin: where the operation came from in the user's code.
    """

    index: int
    op: str
    inputs: tuple[int, ...]
    size: int
    weights: tuple[Expr, ...] = ()
    bias: Expr | None = None
    params: dict[str, Expr] = field(default_factory=dict)
    origin: str = ""

    @property
    def primitive(self) -> Primitive:
        """The primitive record of this node."""
        return PRIMITIVES[self.op]


@dataclass
class ConcreteNode:
    """A node with its weights and parameters evaluated for one dtype/device."""

    index: int
    op: str
    inputs: tuple[int, ...]
    size: int
    weights: tuple[torch.Tensor, ...]
    bias: torch.Tensor | None
    params: dict[str, torch.Tensor]
    primitive: Primitive
    #: an affine node whose interval rule is as tight as a CROWN pass (see
    #: [`Graph.interval_suffices`][reachopt.graph.graph.Graph.interval_suffices]): bound methods skip its pass
    interval_suffices: bool

    _interval: tuple[torch.Tensor, ...] | None = None
    _abs: tuple[tuple[torch.Tensor, ...], torch.Tensor | None] | None = None
    _rounding: tuple | None = None  # cached by reachopt.graph.interval_rule (the affine rule's error terms)

    @property
    def abs_weights(self) -> tuple[tuple[torch.Tensor, ...], torch.Tensor | None]:
        """``(|W_i| per input, |b|)``, for the rounding error bounds of float64 bounds (computed once)."""
        if self._abs is None:
            self._abs = (tuple(w.abs() for w in self.weights), None if self.bias is None else self.bias.abs())
        return self._abs

    @property
    def interval_weights(self) -> tuple[torch.Tensor, ...]:
        """Per input ``[[W+^T, W-^T], [W-^T, W+^T]]``: ``[l, u] @ M = [lower, upper]`` of ``W x`` (computed once)."""
        if self._interval is None:
            mats = []
            for w in self.weights:
                wp, wn = w.clamp(min=0).T, w.clamp(max=0).T
                mats.append(torch.cat([torch.cat([wp, wn], 1), torch.cat([wn, wp], 1)], 0))
            self._interval = tuple(mats)
        return self._interval


@dataclass
class ConcreteGraph:
    """A graph whose weights are tensors of one dtype/device (see
    [`Graph.materialize`][reachopt.graph.graph.Graph.materialize])."""

    nodes: list[ConcreteNode]
    output: int
    needs_bounds: frozenset[int]
    dtype: torch.dtype
    device: torch.device

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Exact evaluation of the graph on a batch ``[B, input size]`` (flat output)."""
        vals: list[torch.Tensor | None] = [None] * len(self.nodes)
        for node in self.nodes:
            if node.op == "input":
                vals[node.index] = x
            elif node.op == "affine":
                out = node.bias.expand(x.shape[0], -1) if node.bias is not None else 0
                for i, w in zip(node.inputs, node.weights, strict=True):
                    out = out + vals[i] @ w.T
                vals[node.index] = out
            elif node.op == "mul":
                vals[node.index] = vals[node.inputs[0]] * vals[node.inputs[1]]
            else:
                vals[node.index] = node.primitive.forward(vals[node.inputs[0]], node.params)
        return vals[self.output]


@dataclass
class Graph:
    """A captured closed-loop step ``x -> x_next`` (or any ``R^n -> R^m`` module)."""

    nodes: list[Node]
    output: int
    input_size: int
    output_shape: tuple[int, ...]
    #: per-graph memo of derived artefacts (e.g. compiled bound functions); not part of the graph's value
    cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def output_size(self) -> int:
        """Flat size of the output."""
        return self.nodes[self.output].size

    @property
    def needs_bounds(self) -> frozenset[int]:
        """Nodes whose bounds a relaxation needs (inputs of every non-affine primitive)."""
        out: set[int] = set()
        for n in self.nodes:
            if n.op not in ("input", "affine"):
                out.update(n.inputs)
        return frozenset(out)

    @property
    def interval_suffices(self) -> frozenset[int]:
        """Affine nodes whose interval rule bounds them as tightly as a CROWN pass would (computed once).

        These are the affine nodes of the graph input alone (interval arithmetic is exact there), and *selections*:
        nodes with constant weights and at most one nonzero weight per row (slices, concatenations, scalings of
        single coordinates) of nodes that are themselves *tight*: the input, an affine node bounded by its own
        CROWN pass, a selection of tight nodes, or an elementwise one-input primitive of a tight node. A CROWN pass
        on ``w y_j`` for a tight ``y`` is ``w`` times a pass on ``y_j`` (CROWN is positively homogeneous), and a
        pass through a relaxation of ``f(s_j)`` reaches at best the planes' extremes over ``s_j``'s bounds, which
        the exact range of ``f`` there contains. Every bound method takes the better of pass and interval, so
        skipping such a pass changes no bound (beyond rounding) and saves its cost: in a sampled-data loop, the
        plant's input ``z = [x; u]`` and its coordinates are such selections.
        """
        if "interval_suffices" not in self.cache:
            needs, tight, skip = self.needs_bounds, {0}, set()
            for n in self.nodes[1:]:
                if n.op == "affine":
                    if all(i == 0 for i in n.inputs) or (all(i in tight for i in n.inputs) and _selection(n)):
                        skip.add(n.index)
                        tight.add(n.index)
                    elif n.index == self.output or n.index in needs:
                        tight.add(n.index)  # bounded by its own pass
                elif n.op != "input" and n.primitive.arity == 1 and n.primitive.elementwise and n.inputs[0] in tight:
                    tight.add(n.index)
            self.cache["interval_suffices"] = frozenset(skip)
        return self.cache["interval_suffices"]

    def op_counts(self) -> dict[str, int]:
        """How many nodes of each primitive the graph holds."""
        counts: dict[str, int] = {}
        for n in self.nodes:
            counts[n.op] = counts.get(n.op, 0) + 1
        return counts

    def __repr__(self) -> str:
        lines = [f"Graph(input {self.input_size} -> output {self.output_shape}, {len(self.nodes)} nodes)"]
        for n in self.nodes:
            lines.append(f"  %{n.index} = {n.op}{list(n.inputs)} size={n.size}")
        return "\n".join(lines)

    def materialize(self, dtype: torch.dtype, device: torch.device | str = "cpu",
                    cache: dict[int, torch.Tensor] | None = None) -> ConcreteGraph:
        """Evaluate every weight expression for ``dtype``/``device`` (differentiable in parameters).

        ``cache`` maps ``id(expression)`` to a tensor to use for that expression (e.g. leaves read from a flat
        parameter vector); evaluated subexpressions are added to it.
        """
        device = torch.device(device)
        cache = {} if cache is None else cache
        suffices = self.interval_suffices
        nodes = []
        for n in self.nodes:
            w = tuple(e.evaluate(dtype, device, cache) for e in n.weights)
            b = n.bias.evaluate(dtype, device, cache) if n.bias is not None else None
            p = {k: e.evaluate(dtype, device, cache) for k, e in n.params.items()}
            nodes.append(ConcreteNode(n.index, n.op, n.inputs, n.size, w, b, p, n.primitive, n.index in suffices))
        return ConcreteGraph(nodes, self.output, self.needs_bounds, dtype, device)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Exact evaluation through the captured primitives (reshaped to the output shape)."""
        flat = self.materialize(x.dtype, x.device).forward(x)
        return flat.reshape(x.shape[0], *self.output_shape)

    # ----------------------------------------------------------------- passes
    def simplified(self) -> Graph:
        """Fuse affine chains and drop dead nodes; returns a new, renumbered graph."""
        nodes = {n.index: n for n in self.nodes}
        consumers = _consumers(nodes)
        changed = True
        while changed:
            changed = False
            for idx in sorted(nodes):
                n = nodes.get(idx)
                if n is None or n.op != "affine" or idx == self.output:
                    continue
                users = consumers.get(idx, set())
                if not users or any(nodes[c].op != "affine" for c in users):
                    continue
                for c in users:
                    nodes[c] = _inline(nodes[c], n)
                del nodes[idx]
                consumers = _consumers(nodes)
                changed = True
        return _renumber(nodes, self.output, self.input_size, self.output_shape)


def _consumers(nodes: dict[int, Node]) -> dict[int, set[int]]:
    out: dict[int, set[int]] = {}
    for n in nodes.values():
        for i in n.inputs:
            out.setdefault(i, set()).add(n.index)
    return out


def _inline(consumer: Node, inner: Node) -> Node:
    """Substitute the affine node ``inner`` into the affine node ``consumer``."""
    terms: dict[int, Expr] = {}
    bias = consumer.bias
    for i, w in zip(consumer.inputs, consumer.weights, strict=True):
        if i == inner.index:
            for j, wj in zip(inner.inputs, inner.weights, strict=True):
                terms[j] = add_expr(terms.get(j), matmul_expr(w, wj))
            if inner.bias is not None:
                bias = add_expr(bias, matmul_expr(w, inner.bias))
        else:
            terms[i] = add_expr(terms.get(i), w)
    order = sorted(terms)
    return Node(consumer.index, "affine", tuple(order), consumer.size, tuple(terms[i] for i in order), bias,
                {}, consumer.origin)


def _renumber(nodes: dict[int, Node], output: int, input_size: int, output_shape) -> Graph:
    live: set[int] = set()
    stack = [output]
    while stack:
        i = stack.pop()
        if i in live:
            continue
        live.add(i)
        stack.extend(nodes[i].inputs)
    live.add(0)
    order = sorted(live)
    new_index = {old: k for k, old in enumerate(order)}
    out_nodes = []
    for old in order:
        n = nodes[old]
        out_nodes.append(Node(new_index[old], n.op, tuple(new_index[i] for i in n.inputs), n.size, n.weights,
                              n.bias, n.params, n.origin))
    return Graph(out_nodes, new_index[output], input_size, tuple(output_shape))


def _selection(node: Node) -> bool:
    """Whether an affine node has constant weights with at most one nonzero per row (over all its inputs)."""
    if not node.weights or not all(w.is_const for w in node.weights):
        return False
    cpu = torch.device("cpu")
    nonzero = sum((w.evaluate(torch.float64, cpu, {}) != 0).sum(1) for w in node.weights)
    return bool((nonzero <= 1).all())

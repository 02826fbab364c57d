"""Reachable sets bounded over the unrolled loop: each ``R_t`` from ``R_{t-k}`` through ``k`` copies of the step.

Iterated one-step bounds squash the state into a box after every step, and the box forgets how the
coordinates depend on each other (the wrapping effect). Bounding ``k`` steps at once keeps that dependence
for ``k`` steps: the linear bound of ``x_t`` is propagated back through ``k`` copies of the captured
one-step graph to ``x_{t-k}``, and only there concretised over the box ``R_{t-k}``.

Algorithm ([UnrolledBounds][reachopt.bounds.unrolled.UnrolledBounds]), for ``t = 1 .. T`` with window
``m = min(k, t)`` copies starting at ``s = t - m``:

1. one-step CROWN from ``R_{t-1}`` gives every node bound of the step ``t-1 -> t`` and the iterated
   box (the reference every unrolled box is intersected with);
2. the ``m``-copy graph ([unroll_graph][reachopt.bounds.unrolled.unroll_graph], composed once per ``m``
   and reused) is bounded by CROWN from ``R_s`` with ``known`` bounds: copy ``j`` (the step
   ``s + j -> s + j + 1``) takes the node bounds stored when that step was the last copy of its own
   window, its output (the state ``x_{s+j+1}``) the box ``R_{s+j+1}``, and the last copy the bounds of 1.
   With ``intermediate="window"`` the last copy's relaxation inputs (pre-activations, product factors)
   also get backward passes through the whole window -- except those whose relaxations are already exact
   over their one-step bounds (stable ReLUs, clamps within one piece) and single state coordinates, where
   tighter bounds cannot change anything; with ``"step"`` only the output does;
3. ``R_t`` is the window's output bound intersected with the one-step box; the last copy's node bounds
   are stored for the next windows.

Every backward pass crosses at most ``k`` copies, and every step's node bounds and relaxations are computed
once (when the step is the last copy of its window; later windows read the stored relaxations instead of
recomputing them), so a step costs about ``k`` one-step output passes (plus, for ``"window"``, ``k`` passes
per relaxation input of one copy that is not yet exact): linear in ``k``, not quadratic.

Soundness (for reachability from ``X_0``). By induction on ``t``: assume every earlier box ``R_s``
contains the states reachable at ``s``, and every stored node bound contains that node's value on every
trajectory from ``X_0``. A reachable trajectory then passes through ``R_s`` at the window start, and its
node values in every copy lie within the known bounds used to build the relaxations, so each relaxation
inequality holds along it; CROWN's backward substitution is a chain of these inequalities, so its bound
holds for the trajectory, and the concretisation over ``R_s`` contains its start. Hence the last copy's
new node bounds and ``R_t`` contain the reachable values, which is the hypothesis at ``t``. The known
bounds need *not* hold for every point of the box ``R_s`` -- only for the trajectories that are really
reachable, which is all a reachable set claims. Intersections of sound bounds are sound; with
``partition`` each cell is its own ``X_0`` and the argument holds per cell.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch

from ..errors import ConfigError
from ..graph.graph import ConcreteGraph, ConcreteNode
from ..graph.interval_rule import error_terms
from ..primitives import PRIMITIVES, Primitive
from .alpha_crown import AlphaCrownOptions, alpha_crown_bounds
from .crown import crown_bounds
from .ibp import ibp_bounds

__all__ = ["INTERMEDIATE_MODES", "UnrolledBounds", "UnrolledGraph", "unroll_graph"]

Bounds = tuple[torch.Tensor, torch.Tensor]

INTERMEDIATE_MODES = ("window", "step")
"""How the last copy's relaxation inputs are bounded: through the whole window, or from one step."""


@dataclass(frozen=True)
class UnrolledGraph:
    """``copies`` copies of a one-step graph, copy ``j``'s state input wired to copy ``j - 1``'s output.

    Attributes:
        graph: the composed graph (input: the state at the window start; output: the last copy's output).
        index: ``index[j][i]`` is the composed index of node ``i`` of copy ``j``.
        candidates: the last copy's nodes that may get backward passes (composed index -> one-step index).
    """

    graph: ConcreteGraph
    index: tuple[tuple[int, ...], ...]
    candidates: dict[int, int]

    @property
    def copies(self) -> int:
        """Number of copies of the one-step graph."""
        return len(self.index)


def unroll_graph(step: ConcreteGraph, copies: int, bounded: str = "window") -> UnrolledGraph:
    """Compose ``copies`` copies of the one-step graph ``step`` (its input and output of equal size).

    The weight tensors are shared with ``step`` (gradients flow to the same parameters). ``bounded`` says
    which nodes get CROWN backward passes besides the output: ``"window"`` the relaxation inputs of the
    last copy, ``"step"`` none (all others take their bounds from interval arithmetic and ``known``).
    """
    if copies < 1:
        raise ConfigError(f"copies must be >= 1, got {copies}")
    if step.nodes[step.output].size != step.nodes[0].size:
        raise ConfigError("only a graph whose output is the next state (same size as its input) can be unrolled")
    for n in step.nodes:
        if n.op == "affine":  # computed once, shared by every copy (the interval rule's and the ledger's terms)
            n.interval_weights  # noqa: B018
            n.abs_weights  # noqa: B018
            if step.dtype == torch.float64:
                error_terms(n)
    nodes: list[ConcreteNode] = [step.nodes[0]]
    index: list[tuple[int, ...]] = []
    state = 0
    for j in range(copies):
        mapping = [state]
        for n in step.nodes[1:]:
            mapping.append(len(nodes))
            inputs = tuple(mapping[i] for i in n.inputs)
            nodes.append(ConcreteNode(mapping[-1], n.op, inputs, n.size, n.weights, n.bias, n.params, n.primitive,
                                      n.interval_suffices and j == 0, n._interval, n._abs, n._rounding))
        index.append(tuple(mapping))
        state = mapping[step.output]
    last = index[-1]
    candidates: dict[int, int] = {}
    if bounded == "window":
        skip = _coordinate_nodes(step)
        candidates = {last[i]: i for i in step.needs_bounds if i != 0 and i not in skip}
    graph = ConcreteGraph(nodes, state, frozenset(candidates), step.dtype, step.device)
    return UnrolledGraph(graph, tuple(index), candidates)


def _coordinate_nodes(step: ConcreteGraph) -> set[int]:
    """Affine nodes that scale and shift single coordinates of the step's input (each weight row has at most one
    non-zero, composed through affine nodes): interval arithmetic on the box of the state is exact for them,
    so a backward pass through the window would only re-derive the state's box."""
    maps: dict[int, torch.Tensor] = {0: torch.eye(step.nodes[0].size, dtype=step.dtype, device=step.device)}
    out = set()
    for n in step.nodes[1:]:
        if n.op != "affine" or not all(i in maps for i in n.inputs):
            continue
        maps[n.index] = sum(w.detach() @ maps[i] for i, w in zip(n.inputs, n.weights, strict=True))
        if bool(((maps[n.index] != 0).sum(-1) <= 1).all()):
            out.add(n.index)
    return out


class _Stored(Primitive):
    """A node's relaxation and output interval computed earlier, returned as they are (no recomputation).

    Sound wherever the node's input lies within the bounds they were computed from, which the windows ensure:
    a node's input bounds in a later window are those stored bounds intersected with more.
    """

    def __init__(self, base: Primitive, relaxation: tuple, interval: Bounds) -> None:
        super().__init__()
        self.name, self.arity, self.encodings = base.name, base.arity, base.encodings
        self.base, self.relaxation, self.range = base, relaxation, interval
        self.lower_bias_zero = False
        self.rounded = True  # stored as CROWN computed them: in float64 already rounded outward

    def forward(self, *args):
        """The operation itself (that of the original record)."""
        return self.base.forward(*args)

    def relax_interval(self, *args):
        """The stored relaxation and interval (tensors ``[B, 1, d]``), whatever the bounds passed."""
        return self.relaxation, self.range


class _Capture:
    """A CROWN hook that records the default relaxations met in the output pass (and changes nothing)."""

    def __init__(self, output: int, wanted: dict[int, int]) -> None:
        self.output, self.wanted, self.found = output, wanted, {}

    def __call__(self, target: int, idx: int, default: tuple, bounds: list) -> tuple:
        if target == self.output and idx in self.wanted:
            self.found[self.wanted[idx]] = default
        return default


def _exact_relaxation(node: ConcreteNode, lo: torch.Tensor, up: torch.Tensor) -> bool:
    """Whether ``node``'s relaxation is exact over its input bounds for every element (one linear piece, as its
    record says: [linear_over][reachopt.primitives.base.Primitive.linear_over]), so that tighter input bounds
    cannot change it."""
    return node.op in PRIMITIVES and PRIMITIVES[node.op].linear_over(lo, up, node.params)


class UnrolledBounds:
    """The state of one unrolled reach computation: the boxes so far and every step's node bounds.

    Args:
        step: the materialised one-step graph.
        unroll: ``k``, the most copies of the step a window holds (``1``: iterated one-step bounds).
        method: ``"ibp"``, ``"crown"`` or ``"alpha-crown"``.
        intermediate: ``"window"`` or ``"step"`` (see the module docstring).
        alpha: options of alpha-CROWN (its relaxations are optimised for the output pass of every window
            and for the one-step box; node bounds come from CROWN).

    For IBP unrolling changes nothing: interval arithmetic is compositional, so the ``k``-step interval
    bound from ``R_{t-k}``, intersected with the boxes on the way, is the iterated one.
    """

    def __init__(self, step: ConcreteGraph, unroll: int, method: str = "crown", intermediate: str = "window",
                 alpha: AlphaCrownOptions | None = None) -> None:
        if int(unroll) < 1:
            raise ConfigError(f"unroll must be >= 1, got {unroll}")
        if method not in ("ibp", "crown", "alpha-crown"):
            raise ConfigError(f"unrolled bounds support ibp, crown and alpha-crown, not {method!r}")
        if intermediate not in INTERMEDIATE_MODES:
            raise ConfigError(f"unroll_intermediate must be one of {INTERMEDIATE_MODES}, got {intermediate!r}")
        self.step_graph, self.unroll, self.method = step, int(unroll), method
        self.intermediate, self.alpha = intermediate, alpha or AlphaCrownOptions()
        self.boxes: list[Bounds] = []
        self.nodes: list[list[Bounds]] = []
        self.relaxations: list[dict[int, tuple]] = []  # per step, the relaxation of each nonlinear node
        self._nonlinear = {n.index: n.index for n in step.nodes if n.op not in ("input", "affine")}
        self._composed: dict[int, UnrolledGraph] = {}
        self._consumers: dict[int, list[ConcreteNode]] = {}
        for n in step.nodes:
            if n.op not in ("input", "affine"):
                for i in n.inputs:
                    self._consumers.setdefault(i, []).append(n)

    def start(self, lower: torch.Tensor, upper: torch.Tensor) -> None:
        """Begin a new computation from ``R_0 = [lower, upper]`` (shape ``[B, n]``)."""
        self.boxes, self.nodes, self.relaxations = [(lower, upper)], [], []

    def composed(self, copies: int) -> UnrolledGraph:
        """The ``copies``-copy graph (composed on first use)."""
        if copies not in self._composed:
            self._composed[copies] = unroll_graph(self.step_graph, copies, self.intermediate)
        return self._composed[copies]

    def next(self) -> Bounds:
        """Bound the next box ``R_t`` (``t = len(boxes)``), record it and return it."""
        if not self.boxes:
            raise ConfigError("call start() with R_0 first")
        prev = self.boxes[-1]
        if self.method == "ibp":
            out = ibp_bounds(self.step_graph, *prev)
            self.boxes.append(out)
            return out
        capture = _Capture(self.step_graph.output, self._nonlinear)
        out1, one = crown_bounds(self.step_graph, *prev, hook=capture, return_all=True)
        if self.method == "alpha-crown":
            lo1, up1 = alpha_crown_bounds(self.step_graph, *prev, self.alpha)
            out1 = (torch.maximum(lo1, out1[0]), torch.minimum(up1, out1[1]))
        copies = min(self.unroll, len(self.boxes))
        relaxations = capture.found
        if copies == 1:
            out, last = out1, one
        else:
            out, last, found = self._window(copies, one)
            out = (torch.maximum(out[0], out1[0]), torch.minimum(out[1], out1[1]))
            relaxations = {**relaxations, **found}
        last = list(last)
        last[0], last[self.step_graph.output] = prev, out
        self.nodes.append(last)
        self.relaxations.append({i: (r, tuple(b.unsqueeze(1) for b in last[i])) for i, r in relaxations.items()})
        self.boxes.append(out)
        return out

    def _window(self, copies: int, one: list[Bounds]) -> tuple[Bounds, list[Bounds], dict[int, tuple]]:
        """Output bound of the window of ``copies`` steps ending now, its last copy's node bounds and relaxations."""
        composed = self.composed(copies)
        first = len(self.boxes) - copies
        known: dict[int, Bounds] = {}
        nodes = list(composed.graph.nodes)
        for j, idx in enumerate(composed.index):
            source = self.nodes[first + j] if j < copies - 1 else one
            for i in range(1, len(idx)):
                known[idx[i]] = source[i]
            if j < copies - 1:
                known[idx[self.step_graph.output]] = self.boxes[first + j + 1]
                for i, (rel, interval) in self.relaxations[first + j].items():  # computed once, when it was last
                    nodes[idx[i]] = replace(nodes[idx[i]], primitive=_Stored(nodes[idx[i]].primitive, rel, interval))
        needs = frozenset(c for c, i in composed.candidates.items()
                          if not all(_exact_relaxation(n, *one[i]) for n in self._consumers.get(i, [])))
        graph = ConcreteGraph(nodes, composed.graph.output, needs, self.step_graph.dtype, self.step_graph.device)
        capture = _Capture(graph.output, {composed.index[-1][i]: i for i in self._nonlinear})
        out, bounds = crown_bounds(graph, *self.boxes[first], known=known, return_all=True, hook=capture)
        last = [bounds[i] for i in composed.index[-1]]
        if self.method == "alpha-crown":
            final = dict(known)
            final.update({i: bounds[i] for i in composed.index[-1][1:]})
            alpha_graph = _without_passes(composed.graph)
            lo, up = alpha_crown_bounds(alpha_graph, *self.boxes[first], self.alpha, known=final)
            out = (torch.maximum(lo, out[0]), torch.minimum(up, out[1]))
        return out, last, capture.found


def _without_passes(graph: ConcreteGraph) -> ConcreteGraph:
    """The same graph with no intermediate backward passes (every node bound is known)."""
    return ConcreteGraph(graph.nodes, graph.output, frozenset(), graph.dtype, graph.device)

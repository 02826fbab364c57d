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
   also get backward passes through the whole window; with ``"step"`` only the output does;
3. ``R_t`` is the window's output bound intersected with the one-step box; the last copy's node bounds
   are stored for the next windows.

Every backward pass crosses at most ``k`` copies and every step's node bounds are computed once, so a
step costs about ``k`` one-step output passes (plus, for ``"window"``, ``k`` passes per relaxation
input of one copy): linear in ``k``, not quadratic.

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

from dataclasses import dataclass

import torch

from ..graph.graph import ConcreteGraph, ConcreteNode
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
    """

    graph: ConcreteGraph
    index: tuple[tuple[int, ...], ...]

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
        raise ValueError(f"copies must be >= 1, got {copies}")
    if step.nodes[step.output].size != step.nodes[0].size:
        raise ValueError("only a graph whose output is the next state (same size as its input) can be unrolled")
    for n in step.nodes:
        if n.op == "affine":
            n.interval_weights  # noqa: B018 - computed once, shared by every copy
    nodes: list[ConcreteNode] = [step.nodes[0]]
    index: list[tuple[int, ...]] = []
    state = 0
    for j in range(copies):
        mapping = [state]
        for n in step.nodes[1:]:
            mapping.append(len(nodes))
            inputs = tuple(mapping[i] for i in n.inputs)
            nodes.append(ConcreteNode(mapping[-1], n.op, inputs, n.size, n.weights, n.bias, n.params, n.primitive,
                                      n.exact_from_input and j == 0, n._interval))
        index.append(tuple(mapping))
        state = mapping[step.output]
    last = index[-1]
    needs = frozenset()
    if bounded == "window":
        skip = _coordinate_nodes(step)
        needs = frozenset(last[i] for i in step.needs_bounds if i != 0 and i not in skip)
    graph = ConcreteGraph(nodes, state, needs, step.dtype, step.device)
    return UnrolledGraph(graph, tuple(index))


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
            raise ValueError(f"unroll must be >= 1, got {unroll}")
        if method not in ("ibp", "crown", "alpha-crown"):
            raise ValueError(f"unrolled bounds support ibp, crown and alpha-crown, not {method!r}")
        if intermediate not in INTERMEDIATE_MODES:
            raise ValueError(f"intermediate must be one of {INTERMEDIATE_MODES}, got {intermediate!r}")
        self.step_graph, self.unroll, self.method = step, int(unroll), method
        self.intermediate, self.alpha = intermediate, alpha or AlphaCrownOptions()
        self.boxes: list[Bounds] = []
        self.nodes: list[list[Bounds]] = []
        self._composed: dict[int, UnrolledGraph] = {}

    def start(self, lower: torch.Tensor, upper: torch.Tensor) -> None:
        """Begin a new computation from ``R_0 = [lower, upper]`` (shape ``[B, n]``)."""
        self.boxes, self.nodes = [(lower, upper)], []

    def composed(self, copies: int) -> UnrolledGraph:
        """The ``copies``-copy graph (composed on first use)."""
        if copies not in self._composed:
            self._composed[copies] = unroll_graph(self.step_graph, copies, self.intermediate)
        return self._composed[copies]

    def next(self) -> Bounds:
        """Bound the next box ``R_t`` (``t = len(boxes)``), record it and return it."""
        if not self.boxes:
            raise RuntimeError("call start() with R_0 first")
        prev = self.boxes[-1]
        if self.method == "ibp":
            out = ibp_bounds(self.step_graph, *prev)
            self.boxes.append(out)
            return out
        out1, one = crown_bounds(self.step_graph, *prev, return_all=True)
        if self.method == "alpha-crown":
            lo1, up1 = alpha_crown_bounds(self.step_graph, *prev, self.alpha)
            out1 = (torch.maximum(lo1, out1[0]), torch.minimum(up1, out1[1]))
        copies = min(self.unroll, len(self.boxes))
        if copies == 1:
            out, last = out1, one
        else:
            out, last = self._window(copies, one)
            out = (torch.maximum(out[0], out1[0]), torch.minimum(out[1], out1[1]))
        last = list(last)
        last[0], last[self.step_graph.output] = prev, out
        self.nodes.append(last)
        self.boxes.append(out)
        return out

    def _window(self, copies: int, one: list[Bounds]) -> tuple[Bounds, list[Bounds]]:
        """Output bound of the window of ``copies`` steps ending now, and its last copy's node bounds."""
        composed = self.composed(copies)
        first = len(self.boxes) - copies
        known: dict[int, Bounds] = {}
        for j, idx in enumerate(composed.index):
            source = self.nodes[first + j] if j < copies - 1 else one
            for i in range(1, len(idx)):
                known[idx[i]] = source[i]
            if j < copies - 1:
                known[idx[self.step_graph.output]] = self.boxes[first + j + 1]
        out, bounds = crown_bounds(composed.graph, *self.boxes[first], known=known, return_all=True)
        last = [bounds[i] for i in composed.index[-1]]
        if self.method == "alpha-crown":
            final = dict(known)
            final.update({i: bounds[i] for i in composed.index[-1][1:]})
            alpha_graph = _without_passes(composed.graph)
            lo, up = alpha_crown_bounds(alpha_graph, *self.boxes[first], self.alpha, known=final)
            out = (torch.maximum(lo, out[0]), torch.minimum(up, out[1]))
        return out, last


def _without_passes(graph: ConcreteGraph) -> ConcreteGraph:
    """The same graph with no intermediate backward passes (every node bound is known)."""
    return ConcreteGraph(graph.nodes, graph.output, frozenset(), graph.dtype, graph.device)

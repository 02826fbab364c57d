"""Taylor coefficients of the solution of ``z' = [rhs(z); 0]`` by Taylor-mode recurrences on the captured rhs.

The right-hand side is captured once into a graph of primitives. Along a solution every node's value ``v(t)`` has
normalised Taylor coefficients ``v_[k] = v^(k)(0) / k!``; each primitive has a recurrence that gives ``v_[k]`` from
the coefficients ``0..k`` of its inputs and ``0..k-1`` of its own (the standard rules of automatic Taylor
differentiation: Cauchy products, and ``y' = w(y) a'`` for ``sin / cos / tanh / sigmoid / tan / exp``; ``1/a`` from
``y a = 1``). The state's coefficients follow from ``x_[k+1] = rhs_[k] / (k + 1)``; the held control has only
``u_[0] = u``.

The recurrences are plain torch code on the primitives' own operations, so the same function serves three uses:
evaluated on points (the polynomial part of simulation), traced into a loop's captured graph (where every bound
method bounds it with its dependence on the state), and captured on its own to give interval bounds of the
coefficients over boxes (the Lagrange remainder).

A recurrence is registered per primitive as its ``"taylor"`` encoding. Non-smooth primitives (``relu``, ``abs``,
``clamp``) are accepted only on quantities that are constant over a period (functions of the held control): the
Taylor expansion of a kink in time is not valid.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from ..errors import UnsupportedOperationError
from ..graph.graph import ConcreteGraph, ConcreteNode
from ..primitives import PRIMITIVES, register_encoding

__all__ = ["Series", "constant_nodes", "solution_series"]

Series = list[torch.Tensor | None]
"""Normalised Taylor coefficients ``v_[0], v_[1], ...``; ``None`` is a coefficient known to be 0."""

Rule = Callable[[ConcreteNode, int, list[Series], dict], torch.Tensor | None]

_ZERO_ORDER: dict[str, Callable[..., torch.Tensor]] = {
    "sin": torch.sin, "cos": torch.cos, "tanh": torch.tanh, "sigmoid": torch.sigmoid, "exp": torch.exp,
    "tan": torch.tan, "reciprocal": torch.reciprocal, "square": torch.square, "relu": torch.relu, "abs": torch.abs,
}


def _sum(terms: list[torch.Tensor]) -> torch.Tensor | None:
    out = None
    for t in terms:
        out = t if out is None else out + t
    return out


def _cauchy(pairs: list[tuple[torch.Tensor, torch.Tensor, float]]) -> torch.Tensor | None:
    """``sum c a b`` over ``(a, b, c)``, as one product of stacked factors (one ``mul`` node in a captured graph)."""
    if not pairs:
        return None
    if len(pairs) == 1:
        a, b, c = pairs[0]
        return a * b if c == 1.0 else (a * c) * b
    left = torch.stack([a if c == 1.0 else a * c for a, _, c in pairs], 1)
    right = torch.stack([b for _, b, _ in pairs], 1)
    return (left * right).sum(1)


def _weighted(a: Series, w: Series, k: int) -> torch.Tensor | None:
    """``sum_{j=1..k} (j / k) a_[j] w_[k-j]``: coefficient ``k`` of ``y`` where ``y' = w a'``."""
    return _cauchy([(a[j], w[k - j], j / k) for j in range(1, k + 1) if a[j] is not None and w[k - j] is not None])


def _square_coefficient(y: Series, i: int) -> torch.Tensor | None:
    """Coefficient ``i`` of ``y^2``."""
    pairs = [(y[j], y[i - j], 2.0) for j in range((i + 1) // 2) if y[j] is not None and y[i - j] is not None]
    cross = _cauchy(pairs)
    mid = y[i // 2] if i % 2 == 0 else None
    return _sum([t for t in (cross, None if mid is None else torch.square(mid)) if t is not None])


# ----------------------------------------------------------------------------- rules
def _affine(node: ConcreteNode, k: int, s: list[Series], aux: dict) -> torch.Tensor | None:
    # constants are float64 and follow the traced value's dtype through ``type_as``: a captured graph reads them
    # exactly (capture treats ``type_as`` as the identity), eager evaluation computes in the input's dtype
    out = None
    for i, wt in zip(node.inputs, aux["wt"], strict=True):
        c = s[i][k]
        if c is not None:
            term = torch.matmul(c, wt.type_as(c))
            out = term if out is None else out + term
    if out is not None and k == 0 and node.bias is not None:
        out = out + aux["bias"].type_as(out)
    return out


def _mul(node: ConcreteNode, k: int, s: list[Series], aux: dict) -> torch.Tensor | None:
    a, b = s[node.inputs[0]], s[node.inputs[1]]
    return _cauchy([(a[j], b[k - j], 1.0) for j in range(k + 1) if a[j] is not None and b[k - j] is not None])


def _square(node: ConcreteNode, k: int, s: list[Series], aux: dict) -> torch.Tensor | None:
    a = s[node.inputs[0]]
    return torch.square(a[0]) if k == 0 else _square_coefficient(a, k)


def _sin_cos(which: str) -> Rule:
    """``sin`` / ``cos`` of one input share one pair of series (``s' = c a'``, ``c' = -s a'``), computed once per
    order with a single product of stacked factors."""

    def rule(node, k, s, aux):
        a = s[node.inputs[0]]
        pair = aux["shared"].setdefault(("sincos", node.inputs[0]), {"sin": [], "cos": []})
        sin, cos = pair["sin"], pair["cos"]
        if len(sin) == k:
            if k == 0:
                sin.append(torch.sin(a[0]))
                cos.append(torch.cos(a[0]))
            else:
                js = [j for j in range(1, k + 1) if a[j] is not None]
                terms = [(a[j], cos[k - j], j / k) for j in js if cos[k - j] is not None]
                terms += [(a[j], sin[k - j], -j / k) for j in js if sin[k - j] is not None]
                _split_sums(terms, len([j for j in js if cos[k - j] is not None]), sin, cos)
        return pair[which][k]

    return rule


def _split_sums(terms, first: int, out_a: Series, out_b: Series) -> None:
    """Append ``sum`` of ``terms[:first]`` to ``out_a`` and of ``terms[first:]`` to ``out_b``, from one product."""
    if not terms:
        out_a.append(None)
        out_b.append(None)
        return
    if len(terms) == 1:
        value = _cauchy(terms)
        (out_a if first else out_b).append(value)
        (out_b if first else out_a).append(None)
        return
    prod = torch.stack([a * c for a, _, c in terms], 1) * torch.stack([b for _, b, _ in terms], 1)
    out_a.append(prod[:, :first].sum(1) if first else None)
    out_b.append(prod[:, first:].sum(1) if first < len(terms) else None)


def _derivative_rule(op: str, w_of: Callable[[Series, int], torch.Tensor | None]) -> Rule:
    """Rules for ``y = f(a)`` with ``f' = w(f)``: ``y_[k] = sum (j/k) a_[j] w_[k-j]``, ``w`` from ``y`` itself."""

    def rule(node, k, s, aux):
        a = s[node.inputs[0]]
        if k == 0:
            return _ZERO_ORDER[op](a[0])
        w = aux.setdefault("w", [])
        while len(w) < k:
            w.append(w_of(s[node.index], len(w)))
        return _weighted(a, w, k)

    return rule


def _unit(i: int, sign: float, sq: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor | None:
    """Coefficient ``i`` of ``[i == 0] + sign * y^2`` (``sq`` is that of ``y^2``)."""
    term = None if sq is None else (sq if sign > 0 else -sq)
    if i == 0:
        return 1.0 + term if term is not None else torch.ones_like(like)
    return term


def _tanh_w(y: Series, i: int):
    return _unit(i, -1.0, _square_coefficient(y, i), y[0])


def _tan_w(y: Series, i: int):
    return _unit(i, 1.0, _square_coefficient(y, i), y[0])


def _sigmoid_w(y: Series, i: int):
    sq = _square_coefficient(y, i)
    return _sum([t for t in (y[i], None if sq is None else -sq) if t is not None])


def _exp(node, k, s, aux):
    a, y = s[node.inputs[0]], s[node.index]
    return torch.exp(a[0]) if k == 0 else _weighted(a, y, k)


def _reciprocal(node, k, s, aux):
    a, y = s[node.inputs[0]], s[node.index]
    if k == 0:
        return torch.reciprocal(a[0])
    total = _cauchy([(a[j], y[k - j], 1.0) for j in range(1, k + 1) if a[j] is not None and y[k - j] is not None])
    return None if total is None else -(y[0] * total)


def _constant_only(op: str) -> Rule:
    def rule(node, k, s, aux):
        a = s[node.inputs[0]][0]
        if op == "clamp":
            return torch.maximum(torch.minimum(a, aux["hi"].type_as(a)), aux["lo"].type_as(a))
        return _ZERO_ORDER[op](a)

    return rule


for _op, _rule in {
    "affine": _affine, "mul": _mul, "square": _square, "exp": _exp, "reciprocal": _reciprocal,
    "sin": _sin_cos("sin"), "cos": _sin_cos("cos"),
    "tanh": _derivative_rule("tanh", _tanh_w), "tan": _derivative_rule("tan", _tan_w),
    "sigmoid": _derivative_rule("sigmoid", _sigmoid_w),
    "relu": _constant_only("relu"), "abs": _constant_only("abs"), "clamp": _constant_only("clamp"),
}.items():
    register_encoding(_op, "taylor")(_rule)

NONSMOOTH = frozenset({"relu", "abs", "clamp"})
"""Primitives allowed in a right-hand side only on functions of the held control."""


# ----------------------------------------------------------------------------- driver
def constant_nodes(rhs: ConcreteGraph, state_dim: int) -> list[bool]:
    """Per node of the rhs graph: whether its value is constant along solutions (depends on the control only).

    Raises:
        UnsupportedOperationError: a non-smooth primitive acts on a quantity that varies in time.
    """
    const: list[bool] = []
    for node in rhs.nodes:
        if node.op == "input":
            const.append(False)
        elif node.op == "affine":
            const.append(all(const[i] or not bool((w[:, :state_dim] if i == 0 else w).ne(0).any())
                             for i, w in zip(node.inputs, node.weights, strict=True)))
        else:
            const.append(all(const[i] for i in node.inputs))
        if node.op in NONSMOOTH and not const[-1]:
            raise UnsupportedOperationError(
                f"{node.op} acts on a quantity that changes within a control period (rhs node {node.index}): "
                "validated Taylor integration needs a smooth right-hand side; non-smooth operations (relu, abs, "
                "clamp, min/max) may only act on the held control")
    return const


def _aux(node: ConcreteNode) -> dict:
    if node.op == "affine":
        aux = {"wt": [w.to(torch.float64).T.contiguous() for w in node.weights]}
        if node.bias is not None:
            aux["bias"] = node.bias.to(torch.float64)
        return aux
    if node.op == "clamp":
        return {"lo": node.params["lo"].to(torch.float64), "hi": node.params["hi"].to(torch.float64)}
    return {}


def solution_series(rhs: ConcreteGraph, const: list[bool], z: torch.Tensor, state_dim: int,
                    order: int) -> Series:
    """State coefficients ``x_[0] .. x_[order]`` of the solution through ``z = [x; u]`` (``[B, n + m]``).

    ``rhs`` is the captured right-hand side (input ``z``, output ``x'``, float64 weights), ``const`` its
    [`constant_nodes`][reachopt.integration.series.constant_nodes]. Works on points and under ``torch.fx`` tracing.
    """
    n = state_dim
    xs: Series = [z[:, :n]]
    zero_u = torch.zeros_like(z[:, n:])
    series: list[Series] = [[] for _ in rhs.nodes]
    shared: dict = {}
    aux = [{**_aux(node), "shared": shared} for node in rhs.nodes]
    for k in range(order):
        for node in rhs.nodes[: rhs.output + 1]:
            if node.op == "input":
                c = z if k == 0 else (None if xs[k] is None else torch.cat([xs[k], zero_u], 1))
            elif k > 0 and const[node.index]:
                c = None
            else:
                c = PRIMITIVES[node.op].encoding("taylor")(node, k, series, aux[node.index])
            series[node.index].append(c)
        f_k = series[rhs.output][k]
        xs.append(None if f_k is None else f_k * (1.0 / (k + 1)))
    return xs

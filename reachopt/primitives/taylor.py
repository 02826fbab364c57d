"""The arithmetic of Taylor-mode recurrences, which the records' ``series`` rules are written in.

Along a solution every node's value ``v(t)`` has normalised Taylor coefficients ``v_[k] = v^(k)(0) / k!`` (a
[`Series`][reachopt.primitives.taylor.Series]). A record's ``series(node, k, s, aux)`` returns coefficient ``k`` of
its node from the coefficients ``0..k`` of its inputs (``s[i]`` for input ``i``) and ``0..k-1`` of its own
(``s[node.index]``); ``aux`` is that node's scratch dictionary, with ``aux["params"]`` its float64 parameters and
``aux["shared"]`` one dictionary shared by all nodes (holding the start point ``"z"``, the state's coefficients so
far ``"state"`` and the control's zero coefficient ``"zero_u"``). The standard rules: Cauchy products, and
``y' = w(y) a'`` for functions whose derivative is a function of themselves
([`derivative_rule`][reachopt.primitives.taylor.derivative_rule]).
The driver is [reachopt.integration.series][]; the recurrences are plain torch code, evaluated on points and traced
into captured graphs alike.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

__all__ = ["Series", "add_all", "as_series", "cauchy", "constant_rule", "derivative_rule", "split_sums",
           "square_coefficient", "unit", "weighted"]

Series = list[torch.Tensor | None]
"""Normalised Taylor coefficients ``v_[0], v_[1], ...``; ``None`` is a coefficient known to be 0."""


def add_all(terms: list[torch.Tensor]) -> torch.Tensor | None:
    """The sum of ``terms`` (``None`` for none)."""
    out = None
    for t in terms:
        out = t if out is None else out + t
    return out


def cauchy(pairs: list[tuple[torch.Tensor, torch.Tensor, float]]) -> torch.Tensor | None:
    """``sum c a b`` over ``(a, b, c)``, as one product of stacked factors (one ``mul`` node in a captured graph)."""
    if not pairs:
        return None
    if len(pairs) == 1:
        a, b, c = pairs[0]
        return a * b if c == 1.0 else (a * c) * b
    left = torch.stack([a if c == 1.0 else a * c for a, _, c in pairs], 1)
    right = torch.stack([b for _, b, _ in pairs], 1)
    return (left * right).sum(1)


def weighted(a: Series, w: Series, k: int) -> torch.Tensor | None:
    """``sum_{j=1..k} (j / k) a_[j] w_[k-j]``: coefficient ``k`` of ``y`` where ``y' = w a'``."""
    return cauchy([(a[j], w[k - j], j / k) for j in range(1, k + 1) if a[j] is not None and w[k - j] is not None])


def square_coefficient(y: Series, i: int) -> torch.Tensor | None:
    """Coefficient ``i`` of ``y^2``."""
    pairs = [(y[j], y[i - j], 2.0) for j in range((i + 1) // 2) if y[j] is not None and y[i - j] is not None]
    cross = cauchy(pairs)
    mid = y[i // 2] if i % 2 == 0 else None
    return add_all([t for t in (cross, None if mid is None else torch.square(mid)) if t is not None])


def split_sums(terms, first: int, out_a: Series, out_b: Series) -> None:
    """Append ``sum`` of ``terms[:first]`` to ``out_a`` and of ``terms[first:]`` to ``out_b``, from one product."""
    if not terms:
        out_a.append(None)
        out_b.append(None)
        return
    if len(terms) == 1:
        value = cauchy(terms)
        (out_a if first else out_b).append(value)
        (out_b if first else out_a).append(None)
        return
    prod = torch.stack([a * c for a, _, c in terms], 1) * torch.stack([b for _, b, _ in terms], 1)
    out_a.append(prod[:, :first].sum(1) if first else None)
    out_b.append(prod[:, first:].sum(1) if first < len(terms) else None)


def unit(i: int, sign: float, sq: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor | None:
    """Coefficient ``i`` of ``[i == 0] + sign * y^2`` (``sq`` is that of ``y^2``)."""
    term = None if sq is None else (sq if sign > 0 else -sq)
    if i == 0:
        return 1.0 + term if term is not None else torch.ones_like(like)
    return term


def derivative_rule(zero_order: Callable[[torch.Tensor], torch.Tensor],
                    w_of: Callable[[Series, int], torch.Tensor | None]) -> Callable[..., Any]:
    """The series rule of ``y = f(a)`` with ``f' = w(f)``: ``y_[0] = f(a_[0])``, ``y_[k] = sum (j/k) a_[j] w_[k-j]``,
    the coefficients of ``w`` from those of ``y`` itself (``w_of(y, i)``)."""

    def rule(self, node, k, s, aux):
        a = s[node.inputs[0]]
        if k == 0:
            return zero_order(a[0])
        w = aux.setdefault("w", [])
        while len(w) < k:
            w.append(w_of(s[node.index], len(w)))
        return weighted(a, w, k)

    return as_series(rule)


def constant_rule(fn: Callable[[torch.Tensor], torch.Tensor]) -> Callable[..., Any]:
    """The series rule of a non-smooth ``y = fn(a)`` (``smooth = False``): the driver calls it only on quantities
    constant over the period, whose one coefficient is ``fn(a_[0])``."""

    def rule(self, node, k, s, aux):
        return fn(s[node.inputs[0]][0])

    return as_series(rule)


def as_series(rule: Callable[..., Any]) -> Callable[..., Any]:
    """``rule`` named as the ``series`` attribute it is stored under, so that a bound rule pickles by that name."""
    rule.__name__ = "series"
    rule.__qualname__ = "series"
    return rule

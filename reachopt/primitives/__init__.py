"""Primitive records: one per operation that a captured graph may hold, each the one declaration of its operation.

A record ([Primitive][reachopt.primitives.base.Primitive]) holds the operation's evaluation, interval rule, linear
relaxation, the torch functions graph capture turns into it, its Taylor rule for validated integration and its
CasADi / LP / MILP encodings; every other table (capture rules, integrator rules, solver encodings) is read from the
records. Adding a primitive is one module here plus its entry in [`PRIMITIVES`][reachopt.primitives.PRIMITIVES], or,
from outside the package, one call of [`register`][reachopt.primitives.register].
[`supports`][reachopt.primitives.supports] says what a primitive supports. Backends outside the package attach more
encodings with [`register_encoding`][reachopt.primitives.register_encoding].
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from ..errors import UnknownNameError
from .abs import Abs
from .base import RULES as RULES
from .base import BilinearRelaxation as BilinearRelaxation
from .base import Elementwise as Elementwise
from .base import Primitive as Primitive
from .base import Relaxation as Relaxation
from .bilinear import Bilinear as Bilinear
from .clamp import Clamp
from .exp import Exp
from .flow import FlowEnclosure, FlowRemainder
from .mul_abs import MulAbs
from .reciprocal import Reciprocal
from .relu import ReLU
from .sigmoid import Sigmoid
from .square import Square
from .structural import Affine, Input
from .tan import Tan
from .tanh import Tanh
from .trig import Cos, Sin

__all__ = [
    "PRIMITIVES",
    "RULES",
    "Bilinear",
    "BilinearRelaxation",
    "Elementwise",
    "Primitive",
    "Relaxation",
    "register",
    "register_encoding",
    "supports",
    "unregister",
]

PRIMITIVES: dict[str, Primitive] = {
    rec.name: rec
    for rec in (Input(), Affine(), ReLU(), Tanh(), Sigmoid(), Sin(), Cos(), Square(), Abs(), Clamp(),
                Bilinear(), MulAbs(), Reciprocal(), Tan(), Exp(), FlowRemainder(), FlowEnclosure())
}
"""The registry of primitive records, by name. Adding a primitive is one module plus one entry here (or
[`register`][reachopt.primitives.register])."""


def _captured(rec: Primitive) -> set[Any]:
    return set(rec.captures) | set(rec.capture_rules())


def register(record: Primitive) -> Primitive:
    """Add ``record`` to [`PRIMITIVES`][reachopt.primitives.PRIMITIVES]: graph capture, every bound method and every
    backend then handle it (as its declaration says). Returns the record.

    Raises:
        ValueError: the name is taken, a rule of [`RULES`][reachopt.primitives.base.RULES] is neither given nor set
            to ``None``, or a torch operation it captures is captured by another primitive already.
    """
    if record.name in PRIMITIVES:
        raise ValueError(f"a primitive named {record.name!r} is registered already")
    missing = record.undeclared()
    if missing:
        raise ValueError(f"primitive {record.name!r} declares no {missing} rule(s): give each, or set it to None "
                         "for unsupported")
    mine = _captured(record)
    for other in PRIMITIVES.values():
        shared = mine & _captured(other)
        if shared:
            raise ValueError(f"primitive {record.name!r} captures {sorted(map(str, shared))}, which primitive "
                             f"{other.name!r} captures already")
    PRIMITIVES[record.name] = record
    return record


def unregister(name: str) -> Primitive:
    """Remove the primitive ``name`` from the registry (graphs captured with it stop working); returns its record."""
    return PRIMITIVES.pop(name)


def supports(op: str, rule: str) -> bool:
    """Whether primitive ``op`` supports ``rule``: a key of [`RULES`][reachopt.primitives.base.RULES] (``"interval"``,
    ``"relax"``, ``"series"``: validated integration, ``"casadi"``, ``"cvxpy-lp"``, ``"cvxpy-milp"``) or
    ``"capture"``; a backend name attached with [`register_encoding`][reachopt.primitives.register_encoding] too.

    Raises:
        UnknownNameError: no primitive is called ``op``.
        ValueError: ``rule`` is none of those.
    """
    rec = PRIMITIVES.get(op)
    if rec is None:
        raise UnknownNameError(f"no primitive {op!r}; registered: {sorted(PRIMITIVES)}")
    if rule not in RULES and rule != "capture" and not any(rule in r.encodings for r in PRIMITIVES.values()):
        raise ValueError(f"unknown rule {rule!r}; rules are {[*RULES, 'capture']} and attached backends")
    return rule in rec.rules() or rule in rec.encodings


def register_encoding(primitive: str, backend: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorator for backend modules: ``@register_encoding("relu", "lp")`` attaches an encoding."""

    def deco(fn: Callable[..., Any]) -> Callable[..., Any]:
        PRIMITIVES[primitive].encodings[backend] = fn
        return fn

    return deco

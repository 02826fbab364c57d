"""Primitive records: one per operation that a captured graph may hold.

Every bound method (IBP, CROWN, alpha-CROWN) and every verifier backend (LP, MILP, SDP, CasADi) reads this
one table. Each record lives in its own small module; adding a primitive is one module here plus one line in
[`PRIMITIVES`][reachopt.primitives.PRIMITIVES]. Backends attach their per-primitive encodings with
[`register_encoding`][reachopt.primitives.register_encoding] from their
own modules, so adding a backend never edits a record.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from .abs import Abs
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
    "Bilinear",
    "BilinearRelaxation",
    "Elementwise",
    "Primitive",
    "Relaxation",
    "register_encoding",
]

PRIMITIVES: dict[str, Primitive] = {
    rec.name: rec
    for rec in (Input(), Affine(), ReLU(), Tanh(), Sigmoid(), Sin(), Cos(), Square(), Abs(), Clamp(),
                Bilinear(), MulAbs(), Reciprocal(), Tan(), Exp(), FlowRemainder(), FlowEnclosure())
}
"""The registry of primitive records, by name. Adding a primitive is one module plus one entry here."""


def register_encoding(primitive: str, backend: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorator for backend modules: ``@register_encoding("relu", "lp")`` attaches an encoding."""

    def deco(fn: Callable[..., Any]) -> Callable[..., Any]:
        PRIMITIVES[primitive].encodings[backend] = fn
        return fn

    return deco

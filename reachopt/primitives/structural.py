"""The graph input and affine nodes (exact under every method; no relaxation)."""

from __future__ import annotations

from .base import Primitive

__all__ = ["Affine", "Input"]


class Affine(Primitive):
    """``y = sum_i W_i x_i + b`` over flat vectors; exact under every method."""

    name = "affine"
    arity = -1  # any number of inputs


class Input(Primitive):
    """The graph input (the state)."""

    name = "input"
    arity = 0

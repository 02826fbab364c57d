"""The values met while capturing: state-dependent ``Var`` nodes, capture-time constants, live parameters."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import fx

from .expr import Expr

__all__ = ["SAMPLE_BATCH", "ConstVal", "LiveParam", "Var", "flatten", "is_sym"]

SAMPLE_BATCH = 7
"""The batch size of the capture-time evaluation: an unusual one, so that batch mixing is detected."""


@dataclass(frozen=True)
class Var:
    """A value that depends on the input: a node of the graph under construction."""

    node: int
    shape: tuple[int, ...]

    @property
    def size(self) -> int:
        return math.prod(self.shape)


@dataclass(frozen=True)
class ConstVal:
    """A value fixed at capture time. ``batched`` ones were made from an input's shape."""

    value: Any
    batched: bool = False


@dataclass(frozen=True)
class LiveParam:
    """A trainable parameter read from the module (kept live, never copied)."""

    expr: Expr
    value: torch.Tensor


def is_sym(v: Any) -> bool:
    """Whether ``v`` depends on the input or on a trainable parameter."""
    return isinstance(v, Var | LiveParam)


def flatten(tree: Any) -> list[Any]:
    """The leaves of a nested argument structure, in order."""
    out: list[Any] = []
    fx.node.map_aggregate(tree, lambda v: out.append(v) or v)
    return out

"""Weight expressions of captured affine nodes.

Affine weights in a captured graph are either constants (the dynamics) or *live* references to a
module's parameters (the policy), possibly composed by matrix products when capture fuses chains of
affine operations. Evaluating the expressions once per bound computation keeps the bounds
differentiable in the current parameter values without re-tracing.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["Add", "Const", "Expr", "MatMul", "Param", "Transpose", "add", "matmul"]


class Expr:
    """A tensor-valued expression, evaluated for a dtype and device."""

    def evaluate(self, dtype: torch.dtype, device: torch.device, cache: dict[int, torch.Tensor]) -> torch.Tensor:
        """The value, memoised in ``cache`` for one evaluation pass."""
        key = id(self)
        if key not in cache:
            cache[key] = self._compute(dtype, device, cache)
        return cache[key]

    def _compute(self, dtype, device, cache) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    @property
    def is_const(self) -> bool:
        """Whether the value is fixed at capture time."""
        return False


class Const(Expr):
    """A constant tensor (stored in float64 and converted per dtype/device on demand)."""

    def __init__(self, value: torch.Tensor) -> None:
        self.value = value.detach().to(torch.float64)
        self._converted: dict[tuple[torch.dtype, torch.device], torch.Tensor] = {}

    def _compute(self, dtype, device, cache):
        key = (dtype, torch.device(device))
        if key not in self._converted:
            self._converted[key] = self.value.to(dtype=dtype, device=device)
        return self._converted[key]

    @property
    def is_const(self) -> bool:
        return True


class Param(Expr):
    """The live value of ``getattr(owner, name)`` (a parameter or buffer of a module)."""

    def __init__(self, owner: nn.Module, name: str) -> None:
        self.owner = owner
        self.name = name

    def _compute(self, dtype, device, cache):
        return getattr(self.owner, self.name).to(dtype=dtype, device=device)


class MatMul(Expr):
    """``a @ b``."""

    def __init__(self, a: Expr, b: Expr) -> None:
        self.a, self.b = a, b

    def _compute(self, dtype, device, cache):
        return self.a.evaluate(dtype, device, cache) @ self.b.evaluate(dtype, device, cache)


class Add(Expr):
    """``a + b``."""

    def __init__(self, a: Expr, b: Expr) -> None:
        self.a, self.b = a, b

    def _compute(self, dtype, device, cache):
        return self.a.evaluate(dtype, device, cache) + self.b.evaluate(dtype, device, cache)


class Transpose(Expr):
    """``a.T`` of a matrix."""

    def __init__(self, a: Expr) -> None:
        self.a = a

    def _compute(self, dtype, device, cache):
        return self.a.evaluate(dtype, device, cache).T


def matmul(a: Expr, b: Expr) -> Expr:
    """``a @ b``, folded at capture time when both are constants."""
    if a.is_const and b.is_const:
        return Const(a.value @ b.value)  # type: ignore[attr-defined]
    return MatMul(a, b)


def add(a: Expr | None, b: Expr | None) -> Expr | None:
    """``a + b`` with ``None`` as zero, folded when both are constants."""
    if a is None:
        return b
    if b is None:
        return a
    if a.is_const and b.is_const:
        return Const(a.value + b.value)  # type: ignore[attr-defined]
    return Add(a, b)

"""The verifier interface: capabilities as data, a one-step ``bounds`` and a typed result."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch

from ..errors import VerifierRejectedError
from ..sets import Box

__all__ = ["AbstractVerifier", "Capabilities", "StepResult"]


@dataclass(frozen=True)
class Capabilities:
    """What a verifier offers and needs.

    Attributes:
        sound: its boxes contain every reachable state (outer bounds). ``False`` for inner bounds
            (sampling, falsification).
        exact_for_piecewise_linear: exact one-step bounds when every primitive is piecewise linear.
        needs_linear_plant: accepts only loops whose dynamics are affine in ``(x, u)``.
        primitives: primitive names it supports (``None``: all of the core's).
        differentiable: its bounds carry gradients to the policy parameters.
        solver: name of the optimisation solver it calls (``None``: none).
    """

    sound: bool = True
    exact_for_piecewise_linear: bool = False
    needs_linear_plant: bool = False
    primitives: frozenset[str] | None = None
    differentiable: bool = False
    solver: str | None = None


@dataclass
class StepResult:
    """Result of one-step bounds: the box, wall time in seconds, a solver status, extra info."""

    box: Box
    time: float
    status: str = "ok"
    exact: bool = False
    info: dict[str, Any] = field(default_factory=dict)


class AbstractVerifier:
    """Base class of verifiers. Subclasses set ``name`` and ``capabilities`` and implement ``_bounds``.

    ``bounds(loop, box)`` returns a [`StepResult`][reachopt.reach.interface.StepResult] for one step;
    [`stepper`][reachopt.reach.interface.AbstractVerifier.stepper] returns a
    function reused across the steps of one reach computation (subclasses may prepare work once).
    """

    name: ClassVar[str] = "abstract"
    capabilities: ClassVar[Capabilities] = Capabilities()

    def accepts(self, loop, box: Box) -> str | None:
        """``None`` if the problem is accepted, else the reason it is not."""
        allowed = self.capabilities.primitives
        if allowed is not None:
            ops = set(loop.graph.op_counts()) - {"input", "affine"}
            missing = sorted(ops - set(allowed))
            if missing:
                return f"{self.name} does not support primitive(s) {missing}"
        return None

    def check(self, loop, box: Box) -> None:
        """Raise [`VerifierRejectedError`][reachopt.errors.VerifierRejectedError] with the reason if the problem is not
        accepted."""
        reason = self.accepts(loop, box)
        if reason is not None:
            raise VerifierRejectedError(f"verifier {self.name!r} rejects this problem: {reason}")

    def bounds(self, loop, box: Box) -> StepResult:
        """One-step bounds of ``loop`` over ``box``."""
        self.check(loop, box)
        start = time.perf_counter()
        result = self._bounds(loop, box)
        if isinstance(result, StepResult):
            return result
        return StepResult(result, time.perf_counter() - start)

    def _bounds(self, loop, box: Box) -> Box | StepResult:  # pragma: no cover - abstract
        raise NotImplementedError(f"{type(self).__name__} must implement _bounds")

    def rigorous(self) -> AbstractVerifier:
        """This verifier with every bound rounded outward in float64 (what certificates and ``verify`` use): the
        verifier itself, unless it has a faster path that is not (CROWN's fast path gives its reference)."""
        return self

    def stepper(self, loop, dtype: torch.dtype, device: torch.device) -> Callable[[Box], StepResult]:
        """A one-step function for repeated use within one reach computation."""
        return lambda box: self.bounds(loop, box)

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"

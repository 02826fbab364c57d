"""Exceptions raised by reachopt. Each names the problem it reports."""

from __future__ import annotations

__all__ = [
    "InvalidSetError",
    "ReachoptError",
    "RunExistsError",
    "SolverError",
    "UnsupportedOperationError",
    "VerifierRejectedError",
]


class ReachoptError(Exception):
    """Base class of every error raised on purpose by reachopt."""


class InvalidSetError(ReachoptError, ValueError):
    """A set (box, ball) was built from bad data: wrong shape, NaN/inf, or lower > upper."""


class UnsupportedOperationError(ReachoptError, TypeError):
    """Graph capture met an operation that has no primitive record.

    The message names the operation and the place in the user's code it came from.
    """


class VerifierRejectedError(ReachoptError, ValueError):
    """A verifier does not accept the given problem; the message carries its reason."""


class RunExistsError(ReachoptError, FileExistsError):
    """A run directory already holds a run, and neither resuming nor overwriting was asked for."""


class SolverError(ReachoptError, RuntimeError):
    """An optimisation solver failed or returned a status that gives no sound bound."""

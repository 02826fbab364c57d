"""Exceptions raised by reachopt. Each names the problem it reports."""

from __future__ import annotations

__all__ = [
    "CertificateError",
    "CompileError",
    "ConfigError",
    "DomainError",
    "IntegrationError",
    "InvalidSetError",
    "ReachoptError",
    "RunExistsError",
    "SolverError",
    "UnknownNameError",
    "UnknownVerifierError",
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


class UnknownNameError(ReachoptError, KeyError):
    """A name a user typed (experiment, system, verifier, instance, ...) is not known; the message lists the closest.

    ``str()`` gives the message itself (not the quoted key that ``KeyError`` would show).
    """

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


class ConfigError(ReachoptError, ValueError):
    """A setting or option value is invalid (out of range, wrong type, inconsistent); the message says which."""


class UnknownVerifierError(UnknownNameError, VerifierRejectedError):
    """An unknown verifier (bound method) name; the message lists the closest registered ones."""


class CertificateError(ReachoptError, ValueError):
    """A certificate file cannot be read or is malformed (a mismatch on recheck is reported, not raised)."""


class CompileError(ReachoptError, RuntimeError):
    """A bound computation could not be compiled (e.g. no C++ compiler for Inductor); the message says how to
    run without compiling."""


class DomainError(ReachoptError, ValueError):
    """A primitive was asked for bounds over an interval that leaves its domain (a divisor whose interval contains 0,
    ``tan`` across a pole, ``exp`` overflowing); no finite sound bound exists, so none is returned."""


class IntegrationError(ReachoptError, ArithmeticError):
    """Validated integration of a continuous-time plant failed: the right-hand side is not finite over a box, or no
    a-priori enclosure of the flow exists over a step (the solution may blow up). The message names the step and box.
    """

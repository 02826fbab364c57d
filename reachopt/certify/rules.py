"""The certification rules shared by certificates and by the training loss that anticipates them.

* **Tolerance.** Bounds are computed in float64 without directed rounding. Every computed box is inflated
  outward by a tolerance (default [DEFAULT_TOLERANCE][reachopt.certify.rules.DEFAULT_TOLERANCE], far above the
  float64 rounding of these computations) before it is compared, so each check holds with at least that margin.
* **Containment.** A box lies inside another when every side does, after inflation.
* **Candidate padding.** Candidate invariant boxes get an absolute pad per side
  ([CERT_ABS_PAD][reachopt.certify.rules.CERT_ABS_PAD]) so that a coordinate of zero width can be contained.
* **Rest and step-sign rules** live in [reachopt.certify.rest][]: where a dead-zone policy provably outputs 0 the
  state is a fixed point, and proven control signs give proven directions of motion.
"""

from __future__ import annotations

import torch

__all__ = ["CERT_ABS_PAD", "DEFAULT_TOLERANCE", "inflate", "inside"]

DEFAULT_TOLERANCE = 1e-9
"""Outward inflation of every computed box before a check (float64)."""

CERT_ABS_PAD = 1e-3
"""Absolute padding (per side) of candidate invariant boxes, so that a coordinate of zero width can be contained."""


def inflate(lower: torch.Tensor, upper: torch.Tensor, tol: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Box corners moved outward by ``tol`` on every side."""
    return lower - tol, upper + tol


def inside(inner_lo: torch.Tensor, inner_up: torch.Tensor, outer_lo: torch.Tensor,
           outer_up: torch.Tensor) -> torch.Tensor:
    """Whether each inner box lies in the outer box (over the last dimension; broadcasts over the others)."""
    return ((inner_lo >= outer_lo) & (inner_up <= outer_up)).all(-1)

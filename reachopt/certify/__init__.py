"""Certification of closed loops in float64: the rules, invariant boxes, and reach-avoid / invariance certificates.

Modules: [rules][reachopt.certify.rules] (tolerances, containment), [rest][reachopt.certify.rest] (rest and
step-sign rules of dead-zone policies), [invariant][reachopt.certify.invariant] (the invariance check and the
search for ``S``), [loop][reachopt.certify.loop] (a certificate for a loop, ``X_0`` and spec),
[refine][reachopt.certify.refine] (branch and bound over cells of ``X_0``).
"""

from .invariant import check_invariant_boxes as check_invariant_boxes
from .invariant import find_invariant_set as find_invariant_set
from .loop import certify as certify
from .refine import RefineOptions as RefineOptions
from .refine import RefineResult as RefineResult
from .refine import refine as refine
from .rules import CERT_ABS_PAD as CERT_ABS_PAD
from .rules import DEFAULT_TOLERANCE as DEFAULT_TOLERANCE

__all__ = ["CERT_ABS_PAD", "DEFAULT_TOLERANCE", "RefineOptions", "RefineResult", "certify", "check_invariant_boxes",
           "find_invariant_set", "refine"]

"""The certification rules shared by certificates and by the training loss that anticipates them.

* **Sound verifiers only.** A certificate is a proof, so only a verifier whose boxes contain every reachable state
  (``capabilities.sound``; [sound_verifiers][reachopt.certify.rules.sound_verifiers]) may write one. Inner methods
  (``sampling``, ``nlp``) can falsify, never prove; [require_sound][reachopt.certify.rules.require_sound] refuses
  them.
* **Tolerance.** Bounds are computed in float64 and rounded outward, so they hold in exact arithmetic
  ([reachopt.primitives.rounding][]). Every computed box is moreover inflated outward by a tolerance (default
  [DEFAULT_TOLERANCE][reachopt.certify.rules.DEFAULT_TOLERANCE]) before it is compared, so each check holds with at
  least that margin.
  A certificate of a run directory always uses ``DEFAULT_TOLERANCE``: ``reachopt check`` never reads the tolerance
  from the file it checks, and rejects a file that states another one.
* **Containment.** A box lies inside another when every side does, after inflation.
* **Candidate padding.** Candidate invariant boxes get an absolute pad per side
  ([CERT_ABS_PAD][reachopt.certify.rules.CERT_ABS_PAD]) so that a coordinate of zero width can be contained.
* **Recheck.** ``reachopt check`` recomputes a certificate; the recomputation is deterministic, so recorded and
  recomputed numbers must agree to [CHECK_RTOL][reachopt.certify.rules.CHECK_RTOL] of their field's scale
  ([numbers_agree][reachopt.certify.rules.numbers_agree]); integers, booleans and strings must be equal.
* **Rest and step-sign rules** live in [reachopt.certify.rest][]: where a dead-zone policy provably outputs 0 the
  state is a fixed point, and proven control signs give proven directions of motion.
"""

from __future__ import annotations

import importlib
import math
from typing import Any

import torch

from ..engine.registry import VERIFIERS
from ..errors import ConfigError

__all__ = ["CERT_ABS_PAD", "CHECK_ATOL", "CHECK_RTOL", "DEFAULT_TOLERANCE", "inflate", "inside", "numbers_agree",
           "require_sound", "sound_verifiers"]

DEFAULT_TOLERANCE = 1e-9
"""Outward inflation of every computed box before a check (float64). Fixed by the library for certificates of run
directories: ``reachopt check`` recomputes with it and rejects a certificate that states another tolerance."""

CERT_ABS_PAD = 1e-3
"""Absolute padding (per side) of candidate invariant boxes, so that a coordinate of zero width can be contained."""

CHECK_RTOL = 1e-12
"""Relative tolerance of ``reachopt check`` when it compares a recorded number with its recomputation: they agree
when ``|a - b| <= CHECK_RTOL * scale + CHECK_ATOL``, ``scale`` being the largest magnitude recomputed for the same
field (list positions ignored: all box coordinates, all obstacle margins, ...). The recomputation is deterministic,
so this only absorbs float64 rounding of another machine; a box side moved by ``5e-10`` is a mismatch."""

CHECK_ATOL = 1e-300
"""Absolute floor of the comparison of [CHECK_RTOL][reachopt.certify.rules.CHECK_RTOL] (for fields that are all 0)."""


def inflate(lower: torch.Tensor, upper: torch.Tensor, tol: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Box corners moved outward by ``tol`` on every side."""
    return lower - tol, upper + tol


def inside(inner_lo: torch.Tensor, inner_up: torch.Tensor, outer_lo: torch.Tensor,
           outer_up: torch.Tensor) -> torch.Tensor:
    """Whether each inner box lies in the outer box (over the last dimension; broadcasts over the others)."""
    return ((inner_lo >= outer_lo) & (inner_up <= outer_up)).all(-1)


def numbers_agree(a: float, b: float, scale: float) -> bool:
    """Whether a recorded float ``a`` and its recomputation ``b`` agree (see
    [CHECK_RTOL][reachopt.certify.rules.CHECK_RTOL]); non-finite values agree only with the same value."""
    if not (math.isfinite(a) and math.isfinite(b)):
        return a == b or (math.isnan(a) and math.isnan(b))
    return abs(a - b) <= CHECK_RTOL * max(abs(a), abs(b), scale) + CHECK_ATOL


def _soundness(name: str) -> bool | None:
    """``capabilities.sound`` of a registered verifier class (``None``: its module cannot be imported)."""
    mod_name, _, cls_name = VERIFIERS[name].partition(":")
    try:
        cls = getattr(importlib.import_module(mod_name), cls_name)
    except (ImportError, AttributeError):
        return None
    caps = getattr(cls, "capabilities", None)
    return bool(getattr(caps, "sound", False))


def sound_verifiers() -> list[str]:
    """Names of the registered verifiers whose boxes are outer bounds (``capabilities.sound``), registry order."""
    return [name for name in VERIFIERS if _soundness(name)]


def require_sound(verifier: Any) -> None:
    """Refuse a verifier that cannot prove: ``verifier`` is a registered name or a verifier object.

    Raises:
        UnknownVerifierError: an unknown name (the message lists the closest registered ones).
        ConfigError: the verifier gives inner bounds (``capabilities.sound`` is ``False``, or an object declares no
            ``capabilities``); the message lists the sound verifiers.
    """
    if isinstance(verifier, str):
        name, sound = verifier, _soundness(verifier)  # an unknown name raises here; None: fails on use instead
    else:
        name = getattr(verifier, "name", type(verifier).__name__)
        sound = bool(getattr(getattr(verifier, "capabilities", None), "sound", False))
    if sound is False:
        raise ConfigError(f"verifier {name!r} gives inner bounds (it can falsify, never prove), so it cannot "
                          f"certify; use a sound verifier: {', '.join(sound_verifiers())}")

"""Registry of verifiers by name. Entries are import paths, so solvers load only when used."""

from __future__ import annotations

import importlib
from typing import Any

from ..errors import UnknownVerifierError
from ..names import NameTable

__all__ = ["VERIFIERS", "get_verifier", "register_verifier", "verifier_class"]

VERIFIERS: NameTable[str] = NameTable("method", {
    "ibp": "reachopt.verifiers.core:IBP",
    "crown": "reachopt.verifiers.core:CROWN",
    "alpha-crown": "reachopt.verifiers.core:AlphaCROWN",
    "nlp": "reachopt.verifiers.nlp:NLP",
    "sampling": "reachopt.verifiers.sampling:Sampling",
    "lp": "reachopt.verifiers.lp:LP",
    "milp": "reachopt.verifiers.milp:MILP",
    "milp-unrolled": "reachopt.verifiers.milp_unrolled:MILPUnrolled",
    "sdp": "reachopt.verifiers.sdp:SDP",
}, error=UnknownVerifierError)
"""Verifier name -> ``"module:Class"``. Adding a verifier is one module plus one line here."""


def register_verifier(name: str, target: str) -> None:
    """Register ``"module:Class"`` under ``name`` (for third-party verifiers)."""
    VERIFIERS[name] = target


def verifier_class(name: str) -> type:
    """The class registered under ``name`` (imported now; ``UnknownVerifierError`` naming the closest names)."""
    mod_name, _, cls_name = VERIFIERS[name].partition(":")
    return getattr(importlib.import_module(mod_name), cls_name)


def get_verifier(method: Any, rigorous: bool = False, **options: Any):
    """A verifier instance from a name (with constructor ``options``) or an instance itself.

    ``rigorous``: the verifier whose bounds are rounded outward in float64
    ([rigorous][reachopt.reach.interface.AbstractVerifier.rigorous]; CROWN's reference path instead of its fast
    path), as certificates and ``verify`` need.
    """
    if not isinstance(method, str):
        if not hasattr(method, "bounds"):
            raise TypeError(f"method must be a verifier name or object with .bounds(), got {method!r}")
        if options:
            raise TypeError("options apply only when the method is given by name")
        verifier = method
    else:
        verifier = verifier_class(method)(**options)
    return verifier.rigorous() if rigorous and hasattr(verifier, "rigorous") else verifier

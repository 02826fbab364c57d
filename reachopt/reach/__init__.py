"""Reachable sets: the verifier interface, the registry of verifier names, and iterated one-step bounds.

[reach][reachopt.reach.tube.reach] asks the registry ([get_verifier][reachopt.reach.registry.get_verifier]) for a
verifier by name; backends are imported only when their name is looked up, so this stage never imports the
verifier layer above it.
"""

from .interface import AbstractVerifier as AbstractVerifier
from .interface import Capabilities as Capabilities
from .interface import StepResult as StepResult
from .registry import VERIFIERS as VERIFIERS
from .registry import get_verifier as get_verifier
from .registry import register_verifier as register_verifier
from .tube import ReachTube as ReachTube
from .tube import reach as reach
from .tube import reach_cells as reach_cells
from .tube import simulate as simulate

__all__ = ["VERIFIERS", "AbstractVerifier", "Capabilities", "ReachTube", "StepResult", "get_verifier", "reach",
           "reach_cells", "register_verifier", "simulate"]

"""The vocabulary of reachable sets: the verifier interface, reach tubes, cells of an initial set, simulation.

The computation itself (the one tube loop, the verifier registry, ``reach``) is the engine stage above the
verifier backends: [reachopt.engine][].
"""

from .interface import AbstractVerifier as AbstractVerifier
from .interface import Capabilities as Capabilities
from .interface import StepResult as StepResult
from .tube import ReachTube as ReachTube
from .tube import simulate as simulate

__all__ = ["AbstractVerifier", "Capabilities", "ReachTube", "StepResult", "simulate"]

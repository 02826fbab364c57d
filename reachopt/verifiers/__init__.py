"""The verifier backends (IBP, CROWN, alpha-CROWN, LP, MILP, SDP, NLP, sampling) behind one interface.

Backends are imported by name through the registry of the engine stage above
([get_verifier][reachopt.engine.registry.get_verifier]), so a solver loads only when its verifier is used.
"""

from ..reach.interface import AbstractVerifier as AbstractVerifier
from ..reach.interface import Capabilities as Capabilities
from ..reach.interface import StepResult as StepResult

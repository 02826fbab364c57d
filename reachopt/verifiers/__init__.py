"""The verifier layer: one interface, a registry of names, and backends imported lazily."""

from ..reach.interface import AbstractVerifier as AbstractVerifier
from ..reach.interface import Capabilities as Capabilities
from ..reach.interface import StepResult as StepResult
from ..reach.registry import VERIFIERS as VERIFIERS
from ..reach.registry import get_verifier as get_verifier
from ..reach.registry import register_verifier as register_verifier

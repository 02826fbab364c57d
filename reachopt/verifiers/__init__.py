"""The verifier layer: one interface, a registry of names, and backends imported lazily."""

from .base import AbstractVerifier as AbstractVerifier
from .base import Capabilities as Capabilities
from .base import StepResult as StepResult
from .registry import VERIFIERS as VERIFIERS
from .registry import get_verifier as get_verifier
from .registry import register_verifier as register_verifier

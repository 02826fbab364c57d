"""reachopt: learn neural-network control policies that relaxed verification can prove, and certify them.

The public surface::

    import reachopt as ro
    system = ro.System.from_function(step, state_dim=3, control_dim=2)
    loop = ro.ClosedLoop(system, ro.policies.MLP(3, [16, 32, 16], 2))
    boxes = ro.reach(loop, ro.Box(lower, upper), horizon=24, method="crown")

The package is layered by stage (``docs/architecture.md``): sets, systems, policies, primitives, graph capture,
bounds, reach, verifiers, engine, specs, certification, training, plotting, workflows, command line. Heavier entry
points load on first use: ``ro.train``, ``ro.certify_run``, ``ro.check_certificate``, ``ro.compare``,
``ro.get_experiment``, ``ro.get_verifier``, and the subpackages (``ro.verifiers``, ``ro.certify``, ...).
"""

from . import policies as policies
from . import systems as systems
from ._version import __version__ as __version__
from .engine.tube import reach as reach
from .errors import DomainError as DomainError
from .errors import IntegrationError as IntegrationError
from .errors import InvalidSetError as InvalidSetError
from .errors import ReachoptError as ReachoptError
from .errors import SolverError as SolverError
from .errors import UnknownNameError as UnknownNameError
from .errors import UnsupportedOperationError as UnsupportedOperationError
from .errors import VerifierRejectedError as VerifierRejectedError
from .graph.closed_loop import ClosedLoop as ClosedLoop
from .io.controller import load_controller as load_controller
from .reach.tube import ReachTube as ReachTube
from .reach.tube import simulate as simulate
from .sets import Ball as Ball
from .sets import Box as Box
from .specs import Goal as Goal
from .specs import Invariance as Invariance
from .specs import Obstacle as Obstacle
from .specs import ReachAvoid as ReachAvoid
from .systems import System as System
from .training.runs import load_run as load_run

_LAZY = {
    "certify_run": ("reachopt.workflows.certify_run", "certify_run"),
    "check_certificate": ("reachopt.workflows.certify_run", "check_certificate"),
    "compare": ("reachopt.workflows.compare", "compare"),
    "Objective": ("reachopt.training.losses", "Objective"),
    "get_experiment": ("reachopt.training.experiments", "get_experiment"),
    "get_verifier": ("reachopt.engine.registry", "get_verifier"),
    "train": ("reachopt.training.train", "train"),
}
_SUBPACKAGES = ("bounds", "certify", "cli", "engine", "graph", "integration", "io", "plotting", "primitives",
                "training", "verifiers", "workflows")


def __getattr__(name: str):
    """Lazy access to the heavier entry points (``ro.certify_run``, ``ro.train``, ...) and to subpackages."""
    import importlib

    if name in _LAZY:
        mod, attr = _LAZY[name]
        return getattr(importlib.import_module(mod), attr)
    if name in _SUBPACKAGES:
        return importlib.import_module(f"reachopt.{name}")
    raise AttributeError(f"module 'reachopt' has no attribute {name!r}")

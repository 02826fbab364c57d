"""reachopt: learn neural-network control policies that relaxed verification can prove, and certify them.

The public surface::

    import reachopt as ro
    system = ro.System.from_function(step, state_dim=3, control_dim=2)
    loop = ro.ClosedLoop(system, ro.policies.MLP(3, [16, 32, 16], 2))
    boxes = ro.reach(loop, ro.Box(lower, upper), horizon=24, method="crown")

Heavier layers are submodules, imported on use: ``reachopt.train.train``, ``reachopt.certify``,
``reachopt.verifiers``, ``reachopt.experiments``, ``reachopt.compare.compare``.
"""

from . import policies as policies
from . import systems as systems
from .closed_loop import ClosedLoop as ClosedLoop
from .errors import InvalidSetError as InvalidSetError
from .errors import ReachoptError as ReachoptError
from .errors import SolverError as SolverError
from .errors import UnsupportedOperationError as UnsupportedOperationError
from .errors import VerifierRejectedError as VerifierRejectedError
from .reach import ReachTube as ReachTube
from .reach import reach as reach
from .reach import simulate as simulate
from .runs import load_run as load_run
from .sets import Ball as Ball
from .sets import Box as Box
from .specs import Goal as Goal
from .specs import Invariance as Invariance
from .specs import Obstacle as Obstacle
from .specs import ReachAvoid as ReachAvoid
from .systems import System as System

__version__ = "0.1.0"


def __getattr__(name: str):
    """Lazy access to entry points of the heavier submodules (``ro.certify_run``, ``ro.get_experiment``, ...)."""
    import importlib

    lazy = {
        "certify_run": ("reachopt.certify", "certify_run"),
        "check_certificate": ("reachopt.certify", "check_certificate"),
        "Objective": ("reachopt.losses", "Objective"),
        "get_experiment": ("reachopt.experiments", "get_experiment"),
        "get_verifier": ("reachopt.verifiers.registry", "get_verifier"),
    }
    if name in lazy:
        mod, attr = lazy[name]
        return getattr(importlib.import_module(mod), attr)
    raise AttributeError(f"module 'reachopt' has no attribute {name!r}")

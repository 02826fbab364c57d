"""reachopt: learn neural-network control policies that relaxed verification can prove, and certify them.

The public surface::

    import reachopt as ro
    system = ro.System.from_function(step, state_dim=3, control_dim=2)
    loop = ro.ClosedLoop(system, ro.policies.MLP(3, [16, 32, 16], 2))
    boxes = ro.reach(loop, ro.Box(lower, upper), horizon=24, method="crown")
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
from .sets import Ball as Ball
from .sets import Box as Box
from .systems import System as System

__version__ = "0.1.0"

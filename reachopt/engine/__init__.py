"""The reach engine: one tube loop that every reachable-set computation runs through.

[reach][reachopt.engine.tube.reach] and [reach_cells][reachopt.engine.tube.reach_cells] look a verifier up by name
([get_verifier][reachopt.engine.registry.get_verifier]; backends are imported on lookup), pick a chain for it
([make_chain][reachopt.engine.chains.make_chain]) and drive it ([drive][reachopt.engine.loop.drive]); certification,
training and ``verify`` drive the same chains (``verify`` with a monitor that drops failing cells). This stage sits
above the verifier backends it names.
"""

from .chains import make_chain as make_chain
from .loop import drive as drive
from .registry import VERIFIERS as VERIFIERS
from .registry import get_verifier as get_verifier
from .registry import register_verifier as register_verifier
from .tube import reach as reach
from .tube import reach_cells as reach_cells

__all__ = ["VERIFIERS", "drive", "get_verifier", "make_chain", "reach", "reach_cells", "register_verifier"]

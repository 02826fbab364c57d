"""Named reach problems for the command line: a preset system, a fixed-seed policy, an initial set."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..graph.closed_loop import ClosedLoop
from ..names import NameTable
from ..policies.networks import MLP
from ..sets import Box
from ..systems import PRESETS

__all__ = ["REACH_PROBLEMS", "ReachProblem", "reach_problem"]


@dataclass(frozen=True)
class ReachProblem:
    """A system preset with default policy sizes and initial set."""

    system: str
    hidden: tuple[int, ...]
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    horizon: int

    def build(self, seed: int = 0, dtype: torch.dtype = torch.float32) -> tuple[ClosedLoop, Box]:
        """The closed loop with a ``glorot``-initialised policy from ``seed``, and ``X_0``."""
        system = PRESETS[self.system]()
        gen = torch.Generator().manual_seed(seed)
        policy = MLP(system.state_dim, list(self.hidden), system.control_dim, init="glorot", generator=gen)
        loop = ClosedLoop(system, policy).to(dtype)
        return loop, Box(list(self.lower), list(self.upper), dtype=dtype)


REACH_PROBLEMS: NameTable[ReachProblem] = NameTable("system", {
    "unicycle": ReachProblem("unicycle", (16, 32, 16), (-0.1, 0.9, 0.0), (0.1, 1.1, 0.1), 24),
    "quadrotor6d": ReachProblem("quadrotor6d", (24, 48, 24), (0, 0, 0, -0.5, -0.5, -0.5),
                                (1, 1, 1, 0.5, 0.5, 0.5), 20),
    "double-integrator": ReachProblem("double-integrator", (10, 5), (2.5, -0.25), (3.0, 0.25), 5),
    "van-der-pol": ReachProblem("van-der-pol", (16, 16), (0.9, 0.9), (1.1, 1.1), 14),
    "pendulum": ReachProblem("pendulum", (16, 16), (0.0, 0.0), (0.1, 0.1), 10),
    "cruise-control": ReachProblem("cruise-control", (16, 16), (30.0, 19.0), (32.0, 20.0), 10),
    "unicycle-ct": ReachProblem("unicycle-ct", (16, 16), (-0.1, -0.1, -0.05), (0.1, 0.1, 0.05), 8),
})
"""Default reach problems by system name."""



def reach_problem(name: str) -> ReachProblem:
    """Look up a reach problem by system name (clear error on an unknown name)."""
    return REACH_PROBLEMS[name]

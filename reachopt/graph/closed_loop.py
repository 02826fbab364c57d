"""The closed loop ``x_{t+1} = f(x_t, pi(x_t))`` and its captured one-step graph."""

from __future__ import annotations

import torch
from torch import nn

from ..errors import UnsupportedOperationError
from ..systems.base import ODESystem, System
from .capture import capture
from .graph import Graph

__all__ = ["ClosedLoop"]


class ClosedLoop(nn.Module):
    """A system driven by a state-feedback controller.

    ``loop(x)`` maps a batch of states ``[B, n]`` to next states. The one-step function (controller,
    then dynamics) is captured into a graph of primitives once, on first use
    ([`graph`][reachopt.graph.closed_loop.ClosedLoop.graph]); the
    graph reads the controller's parameters live, so training needs no re-capture. Call
    [`recapture`][reachopt.graph.closed_loop.ClosedLoop.recapture] after changing the controller's *structure*.
    """

    def __init__(self, system: System, controller: nn.Module) -> None:
        super().__init__()
        if not isinstance(system, System):
            raise TypeError(f"system must be a reachopt System, got {type(system).__name__}")
        if not isinstance(controller, nn.Module):
            raise TypeError(f"controller must be a torch.nn.Module, got {type(controller).__name__}")
        self.system = system
        self.controller = controller
        self._graph: Graph | None = None

    @property
    def state_dim(self) -> int:
        """State dimension ``n``."""
        return self.system.state_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Next states of a batch ``[B, n]``."""
        return self.system.step(x, self.controller(x))

    def __call__(self, x: torch.Tensor) -> torch.Tensor:  # validate before tracing/eager dispatch
        if isinstance(x, torch.Tensor) and (x.dim() != 2 or x.shape[-1] != self.state_dim):
            raise ValueError(f"expected states of shape [batch, {self.state_dim}], got {tuple(x.shape)}")
        return super().__call__(x)

    @property
    def graph(self) -> Graph:
        """The captured one-step graph (captured on first access).

        Raises:
            UnsupportedOperationError: the plant is continuous-time (an
                [ODESystem][reachopt.systems.base.ODESystem]); its ``step`` is a simulation, not a bound.
        """
        if self._graph is None:
            if isinstance(self.system, ODESystem):
                raise UnsupportedOperationError(
                    f"{type(self.system).__name__} is a continuous-time plant: its step() is a numerical "
                    "simulation, and bounding it would not be sound; validated integration is required")
            self._graph = capture(_Traceable(self), self.state_dim)
        return self._graph

    def recapture(self) -> Graph:
        """Capture the graph again (after a structural change of the controller or system)."""
        self._graph = None
        return self.graph

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_graph"] = None
        return state


class _Traceable(nn.Module):
    """The loop's forward as a module fx can trace (no input validation)."""

    def __init__(self, loop: ClosedLoop) -> None:
        super().__init__()
        self.loop = loop

    def forward(self, x):
        return self.loop.system.step(x, self.loop.controller(x))

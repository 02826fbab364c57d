"""The closed loop ``x_{t+1} = f(x_t, pi(x_t))`` and its captured one-step graph."""

from __future__ import annotations

import torch
from torch import nn

from ..systems.base import ODESystem, System
from .capture import capture
from .graph import Graph

__all__ = ["ClosedLoop", "EnclosureView"]


class ClosedLoop(nn.Module):
    """A system driven by a state-feedback controller.

    ``loop(x)`` maps a batch of states ``[B, n]`` to next states. The one-step function (controller,
    then dynamics) is captured into a graph of primitives once, on first use
    ([`graph`][reachopt.graph.closed_loop.ClosedLoop.graph]); the
    graph reads the controller's parameters live, so training needs no re-capture. Call
    [`recapture`][reachopt.graph.closed_loop.ClosedLoop.recapture] after changing the controller's *structure*.

    For a continuous-time plant (an [ODESystem][reachopt.systems.base.ODESystem], control held over each period)
    ``loop(x)`` simulates one period, and the graph is the sampled-data step of validated integration
    ([reachopt.integration.sampled_data][]): the controller, then the plant's Taylor substeps with their remainders
    as interval nodes. [`enclosure_graph`][reachopt.graph.closed_loop.ClosedLoop.enclosure_graph] also outputs
    boxes of the states between sample times.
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
        self._graphs: dict[bool, Graph] = {}
        self._flow = None

    @property
    def state_dim(self) -> int:
        """State dimension ``n``."""
        return self.system.state_dim

    @property
    def sampled_data(self) -> bool:
        """Whether the plant is continuous-time (sample-and-hold control, validated integration)."""
        return isinstance(self.system, ODESystem)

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
            UnsupportedOperationError: an operation of the controller or the dynamics has no primitive record
                (for a continuous-time plant also: a non-smooth operation on the state in the rhs).
        """
        if not self.sampled_data:
            if self._graph is None:
                self._graph = capture(_Traceable(self), self.state_dim)
            return self._graph
        return self._sampled_data_graph(enclosures=False)

    @property
    def enclosure_graph(self) -> Graph:
        """For a continuous-time plant: the one-step graph with the substep enclosures appended to its output.

        Output ``[x((k + 1) h); E_0; ...; E_{S-1}]`` (``n (S + 1)``): bounds of ``E_j`` contain the state over
        substep ``j``. Raises ``TypeError`` for a discrete-time system (no states between steps).
        """
        if not self.sampled_data:
            raise TypeError(f"{type(self.system).__name__} is a discrete-time system: it has no states between steps")
        return self._sampled_data_graph(enclosures=True)

    def enclosure_view(self) -> EnclosureView:
        """This loop as the bound methods see it when they should also bound the between-sample states."""
        return EnclosureView(self)

    def _sampled_data_graph(self, enclosures: bool) -> Graph:
        from ..integration.sampled_data import capture_sampled_data, taylor_flow

        settings = self.system.integration
        if self._flow is None or self._flow[0] != (settings, self.system.period):
            self._flow = ((settings, self.system.period), taylor_flow(self.system))
            self._graphs = {}
        if enclosures not in self._graphs:
            self._graphs[enclosures] = capture_sampled_data(self.controller, self._flow[1], settings.substeps,
                                                            enclosures)
        return self._graphs[enclosures]

    def recapture(self) -> Graph:
        """Capture the graph again (after a structural change of the controller or system)."""
        self._graph, self._graphs, self._flow = None, {}, None
        return self.graph

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_graph"], state["_graphs"], state["_flow"] = None, {}, None
        return state


class EnclosureView(nn.Module):
    """A sampled-data loop whose [`graph`][reachopt.graph.closed_loop.EnclosureView.graph] is its enclosure graph.

    Sound bound methods given this view bound the sample-time state and the between-sample enclosures in one pass
    over one graph ([`reach`][reachopt.engine.tube.reach] uses it). It is not a simulator: calling it raises.
    """

    def __init__(self, loop: ClosedLoop) -> None:
        super().__init__()
        self.loop = loop

    @property
    def graph(self) -> Graph:
        """The loop's [`enclosure_graph`][reachopt.graph.closed_loop.ClosedLoop.enclosure_graph]."""
        return self.loop.enclosure_graph

    @property
    def system(self) -> System:
        """The loop's plant."""
        return self.loop.system

    @property
    def controller(self) -> nn.Module:
        """The loop's controller."""
        return self.loop.controller

    @property
    def state_dim(self) -> int:
        """State dimension ``n`` (the graph's input size)."""
        return self.loop.state_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        raise TypeError("an EnclosureView is for bound methods only; simulate with the ClosedLoop itself")


class _Traceable(nn.Module):
    """The loop's forward as a module fx can trace (no input validation)."""

    def __init__(self, loop: ClosedLoop) -> None:
        super().__init__()
        self.loop = loop

    def forward(self, x):
        return self.loop.system.step(x, self.loop.controller(x))

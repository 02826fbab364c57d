"""Graph capture: a closed loop's one-step function traced once into a small graph of primitives.

[capture][reachopt.graph.capture.capture] traces a module with ``torch.fx``; [Graph][reachopt.graph.graph.Graph]
holds the nodes (affine maps with live parameter references, and primitive records);
[ClosedLoop][reachopt.graph.closed_loop.ClosedLoop] pairs a system with a controller and owns its captured graph.
"""

from .capture import capture as capture
from .closed_loop import ClosedLoop as ClosedLoop
from .graph import ConcreteGraph as ConcreteGraph
from .graph import Graph as Graph
from .graph import Node as Node

__all__ = ["ClosedLoop", "ConcreteGraph", "Graph", "Node", "capture"]

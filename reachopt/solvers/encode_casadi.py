"""CasADi expression of a captured graph, built from the primitive records.

Each record declares its CasADi rule (``casadi``; ``None``: no CasADi encoding), a function of the ``casadi`` module,
CasADi expressions (``SX`` or ``MX`` column vectors) and NumPy parameters: the input's takes ``(ca, x)``, elementwise
ones ``(ca, x, params)``, ``mul`` ``(ca, x, y)``, ``affine`` ``(ca, inputs, weights, bias)``.
[`casadi_step`][reachopt.solvers.encode_casadi.casadi_step] walks the captured one-step graph (float64 weights) and
composes them, so the closed loop's maths is read from the same graph every other backend reads -- never written
again. CasADi is imported lazily:
[`register_casadi_encodings`][reachopt.solvers.encode_casadi.register_casadi_encodings] attaches the records' rules
as ``"casadi"`` encodings on the first call of [`casadi_step`][reachopt.solvers.encode_casadi.casadi_step].
"""

from __future__ import annotations

from functools import partial
from typing import Any

import numpy as np
import torch

from ..errors import UnsupportedOperationError
from ..primitives import PRIMITIVES

__all__ = ["casadi_step", "register_casadi_encodings", "rollout"]


class _CasadiKit:
    """What the records' CasADi rules receive as ``ca``: the ``casadi`` module, plus ``step(graph, x)``, the
    expression of a captured graph (the flow remainder rebuilds its value from the plant's graphs)."""

    def __init__(self, ca: Any) -> None:
        self._ca = ca

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__"):  # pickle and copy probe dunders: not CasADi's
            raise AttributeError(name)
        return getattr(self._ca, name)

    def __reduce__(self):  # records holding their CasADi encoding pickle (Ray workers, the compile worker)
        return _kit, ()

    @staticmethod
    def step(graph: Any, x: Any) -> Any:
        """``casadi_step(graph, x)``."""
        return casadi_step(graph, x)


def _kit() -> _CasadiKit:
    import casadi as ca

    return _CasadiKit(ca)


def register_casadi_encodings() -> None:
    """Attach the ``"casadi"`` encoding of every record that declares one (imports CasADi; records registered later
    are attached on the next call)."""
    import casadi as ca

    kit = _CasadiKit(ca)
    for rec in PRIMITIVES.values():
        if "casadi" not in rec.encodings and getattr(rec, "casadi", None) is not None:
            rec.encodings["casadi"] = partial(rec.casadi, kit)


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().to(torch.float64).cpu().numpy()


def casadi_step(loop_or_graph: Any, x: Any) -> Any:
    """The one-step expression ``x_next(x)`` of a closed loop (or captured graph) as a CasADi vector.

    ``x`` is a CasADi column vector (``SX`` / ``MX``) of the state size; weights are read in float64.

    Raises:
        UnsupportedOperationError: a primitive of the graph has no CasADi encoding (message names it).
    """
    register_casadi_encodings()
    graph = getattr(loop_or_graph, "graph", loop_or_graph)
    concrete = graph.materialize(torch.float64)
    if x.shape[0] != graph.input_size:
        raise ValueError(f"state vector has {x.shape[0]} entries, the graph expects {graph.input_size}")
    vals: list[Any] = [None] * len(concrete.nodes)
    for node in concrete.nodes:
        rec = PRIMITIVES.get(node.op)
        if rec is None:
            raise UnsupportedOperationError(f"no primitive record for graph op {node.op!r}")
        enc = rec.encoding("casadi")
        if rec.arity == 0:
            vals[node.index] = enc(x)
        elif rec.arity < 0:  # affine: any number of inputs, with weights and a bias
            bias = None if node.bias is None else _np(node.bias).reshape(-1, 1)
            vals[node.index] = enc([vals[i] for i in node.inputs], [_np(w) for w in node.weights], bias)
        elif rec.arity == 2:
            vals[node.index] = enc(vals[node.inputs[0]], vals[node.inputs[1]])
        else:
            params = {k: _np(v).reshape(-1) for k, v in node.params.items()}
            vals[node.index] = enc(vals[node.inputs[0]], params)
    return vals[concrete.output]


def rollout(loop_or_graph: Any, horizon: int) -> tuple[Any, list[Any]]:
    """Symbolic trajectory: ``(x0, [x_0, x_1, ..., x_T])`` as CasADi ``SX`` vectors.

    The one-step map is built once as a CasADi ``Function`` and called ``horizon`` times.
    """
    import casadi as ca

    graph = getattr(loop_or_graph, "graph", loop_or_graph)
    n = graph.input_size
    xs = ca.SX.sym("x", n)
    step = ca.Function("step", [xs], [casadi_step(graph, xs)])
    x0 = ca.SX.sym("x0", n)
    states = [x0]
    for _ in range(int(horizon)):
        states.append(step(states[-1]))
    return x0, states

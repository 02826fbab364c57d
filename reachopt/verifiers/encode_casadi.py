"""CasADi expression of a captured graph, built from the primitive records.

Each primitive gets a ``"casadi"`` encoding through [`register_encoding`][reachopt.primitives.register_encoding];
[`casadi_step`][reachopt.verifiers.encode_casadi.casadi_step] walks the captured one-step graph (float64 weights) and
composes those encodings, so the
closed loop's maths is read from the same graph every other backend reads -- never written again.

Encodings are plain functions of CasADi expressions (``SX`` or ``MX`` column vectors) and NumPy parameters:
elementwise ones take ``(x, params)``, ``mul`` takes ``(x, y)``, ``affine`` takes ``(inputs, weights, bias)``.
CasADi is imported lazily: [`register_casadi_encodings`][reachopt.verifiers.encode_casadi.register_casadi_encodings]
    runs on the first call of [`casadi_step`][reachopt.verifiers.encode_casadi.casadi_step].
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ..errors import UnsupportedOperationError
from ..primitives import PRIMITIVES, register_encoding

__all__ = ["casadi_step", "register_casadi_encodings", "rollout"]

_REGISTERED = False


def _elementwise_limits(x, lo: np.ndarray, hi: np.ndarray, ca):
    """``min(max(x_j, lo_j), hi_j)`` per element, skipping infinite limits."""
    size = x.shape[0]
    lo = np.broadcast_to(lo, (size,))
    hi = np.broadcast_to(hi, (size,))
    out = []
    for j in range(size):
        v = x[j]
        if np.isfinite(lo[j]):
            v = ca.fmax(v, float(lo[j]))
        if np.isfinite(hi[j]):
            v = ca.fmin(v, float(hi[j]))
        out.append(v)
    return ca.vertcat(*out)


def register_casadi_encodings() -> None:
    """Attach the ``"casadi"`` encoding to every primitive record (idempotent; imports CasADi)."""
    global _REGISTERED
    if _REGISTERED:
        return
    import casadi as ca

    unary = {
        "relu": lambda x, p: ca.fmax(x, 0),
        "tanh": lambda x, p: ca.tanh(x),
        "sigmoid": lambda x, p: 1 / (1 + ca.exp(-x)),
        "sin": lambda x, p: ca.sin(x),
        "cos": lambda x, p: ca.cos(x),
        "square": lambda x, p: x * x,
        "abs": lambda x, p: ca.fabs(x),
        "mul_abs": lambda x, p: ca.DM(p["scale"]) * x * ca.fabs(x),
        "clamp": lambda x, p: _elementwise_limits(x, p["lo"], p["hi"], ca),
        "reciprocal": lambda x, p: 1 / x,
        "tan": lambda x, p: ca.tan(x),
        "exp": lambda x, p: ca.exp(x),
        # validated integration: the remainder's point value is the Runge-Kutta flow minus the Taylor polynomial
        # (as in torch), so the expression follows the simulated plant; an enclosure node is the substep's start
        "flow-remainder": lambda x, p: _flow_remainder(x, p, ca),
        "flow-enclosure": lambda x, p: x,
    }
    for name, fn in unary.items():
        register_encoding(name, "casadi")(fn)
    register_encoding("mul", "casadi")(lambda x, y: x * y)

    def affine(inputs, weights, bias):
        out = 0
        for x, w in zip(inputs, weights, strict=True):
            out = out + ca.mtimes(ca.DM(w), x)
        if bias is not None:
            out = out + ca.DM(bias)
        return out

    register_encoding("affine", "casadi")(affine)
    _REGISTERED = True


def _flow_remainder(z, params: dict[str, np.ndarray], ca):
    """``RK4(z) - P(z)`` over one substep for ``z = [x; u]`` (control part 0), from the node's integration oracle."""
    from ..primitives.flow import oracle_of

    flow = oracle_of(int(params["flow"].reshape(-1)[0]))
    n = flow.n
    x, u = z[:n], z[n:]
    h = flow.tau / flow.simulation_steps

    def f(state):
        return casadi_step(flow.rhs, ca.vertcat(state, u))

    for _ in range(flow.simulation_steps):
        k1 = f(x)
        k2 = f(x + h / 2 * k1)
        k3 = f(x + h / 2 * k2)
        k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.vertcat(x - casadi_step(flow.polynomial_graph, z), 0 * u)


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
        if node.op == "input":
            vals[node.index] = x
            continue
        enc = rec.encoding("casadi")
        if node.op == "affine":
            bias = None if node.bias is None else _np(node.bias).reshape(-1, 1)
            vals[node.index] = enc([vals[i] for i in node.inputs], [_np(w) for w in node.weights], bias)
        elif node.op == "mul":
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

"""The graph input and affine nodes (exact under every method; no relaxation).

Both are ``structural``: every bound method applies its own exact rule to them (interval arithmetic of the affine
map, CROWN's backward matrix products), so they declare no ``interval`` / ``relax``; their backend rules are exact.
Graph capture folds every affine and structural torch operation into ``affine`` nodes
([reachopt.graph.capture_rules][]).
"""

from __future__ import annotations

import numpy as np
import torch

from .base import Primitive

__all__ = ["Affine", "Input"]


class Affine(Primitive):
    """``y = sum_i W_i x_i + b`` over flat vectors; exact under every method."""

    name = "affine"
    arity = -1  # any number of inputs
    structural = True
    piecewise_linear = True

    def series(self, node, k, s, aux):
        """``y_[k] = sum_i x_i,[k] W_i^T`` (plus ``b`` at order 0)."""
        # constants are float64 and follow the traced value's dtype through ``type_as``: a captured graph reads them
        # exactly (capture treats ``type_as`` as the identity), eager evaluation computes in the input's dtype
        if "wt" not in aux:
            aux["wt"] = [w.to(torch.float64).T.contiguous() for w in node.weights]
        out = None
        for i, wt in zip(node.inputs, aux["wt"], strict=True):
            c = s[i][k]
            if c is not None:
                term = torch.matmul(c, wt.type_as(c))
                out = term if out is None else out + term
        if out is not None and k == 0 and node.bias is not None:
            out = out + node.bias.to(torch.float64).type_as(out)
        return out

    def casadi(self, ca, inputs, weights, bias):
        """``sum_i W_i x_i + b`` (NumPy weights)."""
        out = 0
        for x, w in zip(inputs, weights, strict=True):
            out = out + ca.mtimes(ca.DM(w), x)
        if bias is not None:
            out = out + ca.DM(bias)
        return out

    def lp(self, model, node) -> bool:
        """``y = sum_i x_i W_i^T + b`` (exact)."""
        expr = 0
        for i, w in zip(node.inputs, node.weights, strict=True):
            expr = expr + model.vars[i] @ model.numpy(w).T
        if node.bias is not None:
            expr = expr + np.broadcast_to(model.numpy(node.bias), (model.copies, node.size))
        model.constraints.append(model.vars[node.index] == expr)
        return True

    milp = lp


class Input(Primitive):
    """The graph input (the state): its rules hand on what the backend gives for it."""

    name = "input"
    arity = 0
    structural = True
    piecewise_linear = True

    def series(self, node, k, s, aux):
        """``z`` at order 0, then ``[x_[k]; 0]`` (the held control is constant), from ``aux["shared"]``."""
        start = aux["shared"]
        if k == 0:
            return start["z"]
        xs = start["state"]
        return None if xs[k] is None else torch.cat([xs[k], start["zero_u"]], 1)

    def casadi(self, ca, x):
        """The state vector itself."""
        return x

    def lp(self, model, node) -> bool:
        """The node box ``l <= y <= u`` that every variable gets is the whole encoding (exact)."""
        return True

    milp = lp

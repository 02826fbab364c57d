"""Affine nodes whose interval rule is as tight as a CROWN pass: the pass is skipped, and no bound changes.

[`Graph.interval_suffices`][reachopt.graph.graph.Graph.interval_suffices] marks affine nodes of the input alone and
constant *selections* (at most one nonzero weight per row) of tight nodes. These tests check the marking on the
sampled-data unicycle (its plant input ``z = [x; u]`` and the coordinates read from it), that trainable weights or a
selection of a loose node keep their pass, and that CROWN's bounds, reference and fast path, float64 and float32,
are those of the graph with every pass kept (to rounding) on several loops.
"""

from __future__ import annotations

import pytest
import torch
from torch import nn

import reachopt as ro
from reachopt.bounds.fast import crown_plan
from reachopt.graph import graph as graph_module
from reachopt.graph.capture import capture
from reachopt.training.experiments import get_experiment


def _only_input_affine(self) -> frozenset[int]:
    """The rule before selections were recognised: affine nodes of the graph input alone."""
    return frozenset(n.index for n in self.nodes if n.op == "affine" and all(i == 0 for i in n.inputs))


def test_sampled_data_plant_input_is_a_selection():
    graph = get_experiment("unicycle-ct-reach-avoid").build_loop(seed=0).graph
    plan = crown_plan(graph)
    passes = [n.index for n in plan.nodes if n.backward is not None]
    skipped = sorted(graph.interval_suffices - _only_input_affine(graph))
    # z = [x; u] and its coordinates theta and v are selections of tight nodes; the hidden layer, the policy's
    # output layer and the plant's output keep their passes
    assert len(skipped) == 3 and len(passes) == 3 and graph.output in passes
    for idx in skipped:
        assert graph.nodes[idx].op == "affine" and all(w.is_const for w in graph.nodes[idx].weights)


class _Selections(nn.Module):
    """``x -> [sin(x0 + x1) + relu(x0 - x1) slices]``: a selection of a loose (IBP-only) node keeps its pass."""

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("m", torch.tensor([[1.0, 1.0], [1.0, -1.0]]))
        self.layer = nn.Linear(2, 2)

    def forward(self, x):
        h = torch.relu(x @ self.m.T)            # affine of the input (exact), relu of it (tight)
        loose = h @ self.m.T                     # a constant mixing of tight nodes: not a selection
        s = torch.sin(loose[:, :1])              # a slice of a node that only IBP bounds: needs its pass
        t = torch.tanh(self.layer(h)[:, 1:])     # a trainable layer keeps its pass
        return torch.cat([s, t, h[:, :1]], 1)


def test_selection_needs_constant_weights_and_tight_inputs():
    graph = capture(_Selections(), 2)
    suffices = graph.interval_suffices
    for n in graph.nodes:
        if n.op != "affine":
            continue
        if any(not w.is_const for w in n.weights):
            assert n.index not in suffices
    # the slice feeding sin reads the mixing node, which only IBP bounds: it must keep its pass
    sin = next(n for n in graph.nodes if n.op == "sin")
    assert sin.inputs[0] not in suffices


LOOPS = ["unicycle-ct-reach-avoid", "unicycle-reach-avoid", "quadrotor-obstacles", "van-der-pol", "cruise-control"]


@pytest.mark.parametrize("name", LOOPS)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_bounds_equal_those_with_every_pass(name, dtype, monkeypatch):
    exp = get_experiment(name)
    x0 = exp.build_initial_set(dtype)
    horizon = min(exp.horizon, 6)
    tubes = {}
    for rule in ("selections", "input only"):
        if rule == "input only":
            monkeypatch.setattr(graph_module.Graph, "interval_suffices", property(_only_input_affine))
        loop = exp.build_loop(seed=0)
        with torch.no_grad():
            for fast in (True, False):
                tube = ro.reach(loop, x0, horizon, method="crown", fast=fast)
                tubes[rule, fast] = (torch.stack([b.lower for b in tube]), torch.stack([b.upper for b in tube]))
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    for fast in (True, False):
        (lo, up), (lo0, up0) = tubes["selections", fast], tubes["input only", fast]
        scale = 1 + torch.maximum(lo0.abs(), up0.abs())
        assert bool(((lo - lo0).abs() <= tol * scale).all()) and bool(((up - up0).abs() <= tol * scale).all())

"""Splitting a traced step into forward and backward graphs, and packing the residuals into flat buffers."""

from __future__ import annotations

import pytest
import torch
from torch.fx.experimental.proxy_tensor import make_fx
from torch.fx.interpreter import Interpreter

from reachopt.bounds.partition import pack_residuals, split_joint

# these tests compare the fast path's arithmetic with the reference's; outward rounding is tested apart
pytestmark = pytest.mark.usefixtures("round_to_nearest")


def _joint(transposed: bool):
    """``(a, b, g) -> [out, d<g, out>/da]`` of a small step whose backward reads a concatenation, a
    reduction and matrix products (residuals); with ``transposed`` the concatenation is non-contiguous (it keeps
    its channels-last inputs' order)."""

    def joint(a, b, g):
        with torch.enable_grad():
            x = a.detach().requires_grad_(True)
            out = _step(x, b, transposed)
            (gx,) = torch.autograd.grad(out, (x,), (g,))
        return [out.detach(), gx]

    return joint


def _step(x: torch.Tensor, b: torch.Tensor, transposed: bool) -> torch.Tensor:
    y = x.permute(0, 3, 1, 2) if transposed else x.reshape(1, 3, 4, 2)
    r = torch.cat([y * b, y], 1)  # [1, 6, 4, 2], channels last like y when transposed
    s = r.sin().sum(1)[0]  # [4, 2]
    return (s @ (s.t() @ s)).exp()


class _Recorder(Interpreter):
    """Runs a graph and keeps every node's value."""

    def __init__(self, module):
        super().__init__(module)
        self.values = {}

    def run_node(self, n):
        self.values[n] = super().run_node(n)
        return self.values[n]


def _assert_meta_matches(module, inputs):
    recorder = _Recorder(module)
    outputs = recorder.run(*inputs)
    for node, value in recorder.values.items():
        meta = node.meta.get("val")
        if isinstance(value, torch.Tensor) and isinstance(meta, torch.Tensor):
            assert tuple(meta.shape) == tuple(value.shape), node.name
            assert meta.dtype == value.dtype, node.name
            assert meta.stride() == value.stride(), node.name
    return outputs


@pytest.mark.parametrize("transposed", [False, True], ids=["contiguous", "non-contiguous"])
def test_packed_forward_and_backward_reproduce_the_step_and_their_metadata(transposed):
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(1, 4, 2, 3, generator=gen, dtype=torch.float64)
    b = torch.randn(1, 3, 4, 2, generator=gen, dtype=torch.float64)
    g = torch.randn(4, 2, generator=gen, dtype=torch.float64)
    joint = make_fx(_joint(transposed), tracing_mode="fake")(a, b, g)
    fwd, bwd, n_residuals = split_joint(joint, 2, 1)
    saved = [n.meta["val"] for n in next(n for n in fwd.graph.nodes if n.op == "output").args[0][1:]]
    assert n_residuals == len(saved) > 0
    assert all(r.is_contiguous() for r in saved) != transposed  # the case this parametrisation is about
    n_packed = pack_residuals(fwd, bwd, 1, n_residuals)
    assert n_packed == 1  # one dtype

    out, *buffers = _assert_meta_matches(fwd, [a, b])
    assert len(buffers) == n_packed and buffers[0].dim() == 1
    (gx,) = _assert_meta_matches(bwd, [*buffers, a, b, g])

    x = a.clone().requires_grad_(True)
    expected = _step(x, b, transposed)
    (expected_gx,) = torch.autograd.grad(expected, (x,), (g,))
    torch.testing.assert_close(out, expected.detach(), rtol=0, atol=1e-14)
    torch.testing.assert_close(gx, expected_gx, rtol=0, atol=1e-14)

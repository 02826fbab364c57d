"""The torch.compile-d one-step path gives the eager bounds and is compiled once per loop."""

import torch

import reachopt as ro


def test_compiled_crown_matches_eager_and_is_reused():
    gen = torch.Generator().manual_seed(0)
    policy = ro.policies.MLP(2, [4], 1, init="glorot", generator=gen)
    loop = ro.ClosedLoop(ro.systems.DoubleIntegrator(control_limits=(-1.0, 1.0)), policy)
    x0 = ro.Box([2.5, -0.25], [3.0, 0.25])
    eager = ro.reach(loop, x0, 3, method="crown")
    compiled = ro.reach(loop, x0, 3, method="crown", compile=True)
    for a, b in zip(eager, compiled, strict=True):
        assert torch.allclose(a.lower, b.lower, atol=1e-6) and torch.allclose(a.upper, b.upper, atol=1e-6)
    loss = sum(b.width.sum() for b in compiled[1:])
    loss.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in policy.parameters())
    with torch.no_grad():
        policy[0].weight.mul_(0.5)  # parameters are inputs: no recompilation, new values used
    again = ro.reach(loop, x0, 3, method="crown", compile=True)
    fresh = ro.reach(loop, x0, 3, method="crown")
    assert torch.allclose(again[-1].upper, fresh[-1].upper, atol=1e-6)
    assert len(loop.graph.cache["compiled"]) == 1

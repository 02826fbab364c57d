"""Reach-SDP verifier: soundness by sampling, sdp vs lp and milp on the double integrator, rejections."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

import reachopt as ro
from reachopt.engine import get_verifier
from reachopt.errors import VerifierRejectedError
from reachopt.io import load_controller

DATA = Path(__file__).parent / "data"
TOL = 1e-6


def nfl_di():
    policy = load_controller(DATA / "nfl_veripy" / "DoubleIntegrator", dtype=torch.float64)
    loop = ro.ClosedLoop(ro.systems.DoubleIntegrator(control_limits=(-1.0, 1.0)), policy).double()
    return loop, ro.Box([2.5, -0.25], [3.0, 0.25], dtype=torch.float64)


def reach_sdp_di():
    """Reach-SDP's own double-integrator controller (2-15-10-1), saturated to [-1, 1] in the policy."""
    net = load_controller(DATA / "reach_sdp" / "nnmpc_nets_di_1.mat", dtype=torch.float64)
    policy = torch.nn.Sequential(*net, ro.policies.Clamp(-1.0, 1.0)).double()
    loop = ro.ClosedLoop(ro.systems.DoubleIntegrator(), policy).double()
    return loop, ro.Box([1.0, 1.5], [2.0, 2.5], dtype=torch.float64)


CASES = {"nfl_di": nfl_di, "reach_sdp_di": reach_sdp_di}


def inside(outer, inner, tol=TOL):
    return bool((outer.lower <= inner.lower + tol).all() and (inner.upper <= outer.upper + tol).all())


@pytest.mark.parametrize("case", sorted(CASES))
def test_sdp_sound_and_between_milp_and_lp(case):
    loop, box = CASES[case]()
    horizon = 3
    sdp = ro.reach(loop, box, horizon, method="sdp")
    lp = ro.reach(loop, box, horizon, method="lp")
    traj = ro.simulate(loop, box, horizon, 10_000, generator=torch.Generator().manual_seed(0), include_corners=True)
    for t in range(horizon + 1):
        assert bool(sdp[t].contains(traj[t], tol=1e-9).all()), f"sdp misses samples at step {t}"
    # one-step comparisons over the same input boxes (the SDP's own tube)
    for t in range(horizon):
        s = get_verifier("sdp").bounds(loop, sdp[t]).box
        assert inside(get_verifier("lp").bounds(loop, sdp[t]).box, s), f"sdp looser than lp at step {t}"
        assert inside(s, get_verifier("milp").bounds(loop, sdp[t]).box), f"sdp tighter than exact at step {t}"
    assert bool((sdp[-1].width <= lp[-1].width + TOL).all())


def test_sdp_scs_option_sound():
    loop, box = nfl_di()
    res = get_verifier("sdp", solver="scs").bounds(loop, box)
    with torch.no_grad():
        nxt = loop(torch.cat([box.sample(10_000, generator=torch.Generator().manual_seed(1)), box.corners()]))
    assert bool(res.box.contains(nxt, tol=1e-9).all())
    assert res.info["solver"] == "scs"
    sides = {s for side in ("lower", "upper") for row in res.info["bounds"][side] for s in row}
    assert sides <= {"safe-dual", "crown"} and "safe-dual" in sides


def test_sdp_rejects_nonlinear_plant_with_reason():
    gen = torch.Generator().manual_seed(0)
    loop = ro.ClosedLoop(ro.systems.Unicycle(), ro.policies.MLP(3, [4], 2, init="glorot", generator=gen)).double()
    box = ro.Box([0.0, 0.0, 0.0], [0.1, 0.1, 0.1], dtype=torch.float64)
    with pytest.raises(VerifierRejectedError, match=r"linear plant.*(cos|mul|sin)"):
        ro.reach(loop, box, 1, method="sdp")
    assert get_verifier("sdp").capabilities.needs_linear_plant
    tanh_policy = ro.policies.MLP(2, [4], 1, activation="tanh", init="glorot", generator=gen)
    loop = ro.ClosedLoop(ro.systems.DoubleIntegrator(), tanh_policy).double()
    assert "tanh" in get_verifier("sdp").accepts(loop, None)

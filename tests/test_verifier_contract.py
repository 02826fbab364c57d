"""Contract suite over EVERY registered verifier (names read from the registry at collection time).

For each verifier and preset system (small policies, horizon 2, float64):
* a problem it rejects raises VerifierRejectedError carrying its ``accepts`` reason;
* a sound verifier's boxes contain 10^4 sampled trajectories plus the corners of X_0;
* an inner-bound verifier (sampling, nlp: ``capabilities.sound = False``) stays inside CROWN's boxes;
* one-step ordering on the same box: milp ⊆ lp ⊆ crown ⊆ ibp and alpha-crown ⊆ crown.
Containment tolerance: 1e-7 * (1 + |bound|).
"""

from __future__ import annotations

import pytest
import torch

import reachopt as ro
from reachopt.engine import VERIFIERS, get_verifier
from reachopt.errors import VerifierRejectedError
from reachopt.systems import PRESETS
from reachopt.workflows.reach_problems import REACH_PROBLEMS

HORIZON = 2
SAMPLES = 10_000
MAX_SOLVER_UNITS = 24  # solver-based sound verifiers: at most this many nonlinear units per step (budget)
ORDER = (("milp", "lp"), ("lp", "crown"), ("crown", "ibp"), ("alpha-crown", "crown"))


def _tol(box: ro.Box) -> torch.Tensor:
    return 1e-7 * (1 + torch.maximum(box.lower.abs(), box.upper.abs()))


def _inside(inner: ro.Box, outer: ro.Box) -> bool:
    tol = _tol(outer)
    return bool(((inner.lower >= outer.lower - tol) & (inner.upper <= outer.upper + tol)).all())


def small_problem(name: str):
    """Preset system with a small fixed-seed ReLU policy [8, 8], its X_0 (float64)."""
    prob = REACH_PROBLEMS[name]
    system = PRESETS[prob.system]()
    gen = torch.Generator().manual_seed(11)
    policy = ro.policies.MLP(system.state_dim, [8, 8], system.control_dim, init="glorot", generator=gen)
    loop = ro.ClosedLoop(system, policy).double()
    return loop, ro.Box(list(prob.lower), list(prob.upper), dtype=torch.float64)


def _nonlinear_units(loop) -> int:
    return sum(n.size for n in loop.graph.nodes if n.op not in ("input", "affine"))


def _skip_reason(verifier, loop) -> str | None:
    """Budget rule from capabilities: solver-based verifiers only on small graphs."""
    caps = verifier.capabilities
    units = _nonlinear_units(loop)
    if caps.sound and caps.solver is not None and units > MAX_SOLVER_UNITS:
        return f"{verifier.name}: solver-based ({caps.solver}) on {units} nonlinear units > {MAX_SOLVER_UNITS}"
    return None


@pytest.mark.parametrize("preset", sorted(REACH_PROBLEMS))
@pytest.mark.parametrize("method", sorted(VERIFIERS))
def test_sound_or_rejected(method, preset):
    loop, x0 = small_problem(preset)
    verifier = get_verifier(method)
    reason = verifier.accepts(loop, x0)
    if reason is not None:
        with pytest.raises(VerifierRejectedError, match="rejects"):
            ro.reach(loop, x0, HORIZON, method=verifier)
        assert isinstance(reason, str) and reason
        return
    skip = _skip_reason(verifier, loop)
    if skip:
        pytest.skip(skip)
    tube = ro.reach(loop, x0, HORIZON, method=verifier)
    assert len(tube) == HORIZON + 1
    assert all(b.dtype == torch.float64 for b in tube)
    if verifier.capabilities.sound:
        traj = ro.simulate(loop, x0, HORIZON, SAMPLES, generator=torch.Generator().manual_seed(5),
                           include_corners=True)
        for t, box in enumerate(tube):
            tol = _tol(box)
            inside = ((traj[t] >= box.lower - tol) & (traj[t] <= box.upper + tol)).all(-1)
            assert bool(inside.all()), f"{method} on {preset}: {int((~inside).sum())} sampled states escape R_{t}"
    else:
        crown = ro.reach(loop, x0, HORIZON, method="crown")
        for t in range(HORIZON + 1):
            assert _inside(tube[t], crown[t]), f"{method} inner bound leaves CROWN's box at step {t}"
        assert bool((tube[HORIZON].width > 0).any()), "inner bound found no spread at all"


@pytest.mark.parametrize("preset", sorted(REACH_PROBLEMS))
def test_one_step_ordering(preset):
    loop, x0 = small_problem(preset)
    names = sorted({n for pair in ORDER for n in pair} & set(VERIFIERS))
    crown_box = ro.reach(loop, x0, 1, method="crown")[1]
    for box in (x0, crown_box):  # two input boxes: X_0 and CROWN's R_1
        bounds = {}
        for n in names:
            v = get_verifier(n)
            if v.accepts(loop, box) is None and _skip_reason(v, loop) is None:
                bounds[n] = v.bounds(loop, box).box
        checked = 0
        for a, b in ORDER:
            if a in bounds and b in bounds:
                assert _inside(bounds[a], bounds[b]), f"{preset}: {a} not inside {b} on the same box"
                checked += 1
        assert checked >= 2  # crown ⊆ ibp and alpha-crown ⊆ crown always run


def test_unknown_name_is_rejected_clearly():
    loop, x0 = small_problem("double_integrator")
    with pytest.raises(VerifierRejectedError, match="unknown method"):
        ro.reach(loop, x0, 1, method="no-such-verifier")


@pytest.mark.parametrize("method", sorted(VERIFIERS))
def test_declares_capabilities_and_docstring(method):
    v = get_verifier(method)
    assert v.name == method
    assert isinstance(v.capabilities, ro.verifiers.Capabilities)
    assert type(v).__doc__

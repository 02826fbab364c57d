"""Unrolled bounds (``reach(..., unroll=k)``): composition, soundness by sampling, ordering, cost, gradients.

Soundness: every preset system, ibp / crown / alpha-crown, ``unroll`` 2 and 3 (with and without a partition),
10^4 sampled trajectories plus all corners of X_0 at every step, float64. Ordering: on every tested case the
unrolled CROWN box is inside the iterated one at every step (the unrolled box is intersected with the
one-step box from the same previous box, so per step this holds by construction; over a tube it also needs
CROWN to be monotone in its input box, which holds on all these cases), alpha-CROWN inside CROWN, and IBP
unrolled equals IBP iterated (interval arithmetic is compositional).
"""

from __future__ import annotations

import pytest
import torch

import reachopt as ro
from reachopt.bounds import crown as crown_module
from reachopt.bounds.unrolled import unroll_graph
from reachopt.errors import ConfigError
from reachopt.systems import PRESETS, ODESystem
from reachopt.workflows.reach_problems import REACH_PROBLEMS

DT = torch.float64
N_SAMPLES = 10_000
HORIZON = 4


def _problem(name: str, scale: float = 1.0) -> tuple[ro.ClosedLoop, ro.Box]:
    loop, x0 = REACH_PROBLEMS[name].build(seed=1, dtype=DT)
    return loop, ro.Box.from_center(x0.center, x0.radius * scale)


def _tol(box: ro.Box) -> float:
    return 1e-9 * (1.0 + float(torch.maximum(box.lower.abs(), box.upper.abs()).max().detach()))


def _assert_contains(tube, traj, label):
    for t, box in enumerate(tube):
        box = box.detach()
        assert bool(torch.isfinite(box.lower).all() and torch.isfinite(box.upper).all()), f"{label}: R_{t}"
        inside = box.contains(traj[t], tol=_tol(box))
        assert bool(inside.all()), f"{label}: a trajectory leaves R_{t}"


def _assert_inside(inner, outer, label):
    for t, (a, b) in enumerate(zip(inner, outer, strict=True)):
        a, b = a.detach(), b.detach()
        assert b.contains(a, tol=_tol(b)), f"{label}: R_{t} {a} not inside {b}"


def test_unrolled_graph_is_k_steps_of_the_loop():
    for name in ("unicycle", "quadrotor6d", "double-integrator"):
        loop, x0 = _problem(name)
        step = loop.graph.materialize(DT)
        x = x0.sample(50, generator=torch.Generator().manual_seed(0))
        for k in (1, 2, 4):
            composed = unroll_graph(step, k)
            ref = x
            for _ in range(k):
                ref = loop(ref)
            assert torch.allclose(composed.graph.forward(x), ref, atol=1e-12), (name, k)
            assert composed.copies == k and len(composed.graph.nodes) == 1 + k * (len(step.nodes) - 1)


DISCRETE = sorted(n for n in REACH_PROBLEMS if not issubclass(PRESETS[REACH_PROBLEMS[n].system], ODESystem))


@pytest.mark.parametrize("name", DISCRETE)
def test_unrolled_tubes_sound_and_ordered(name):
    loop, x0 = _problem(name, scale=2.0)
    traj = ro.simulate(loop, x0, HORIZON, N_SAMPLES, generator=torch.Generator().manual_seed(3),
                       include_corners=True)
    with torch.no_grad():
        iterated = {m: ro.reach(loop, x0, HORIZON, method=m, **o)
                    for m, o in (("ibp", {}), ("crown", {}), ("alpha-crown", {"steps": 3}))}
        for k in (2, 3):
            tubes = {m: ro.reach(loop, x0, HORIZON, method=m, unroll=k, **o)
                     for m, o in (("ibp", {}), ("crown", {}), ("alpha-crown", {"steps": 3}))}
            for m, tube in tubes.items():
                _assert_contains(tube, traj, f"{name} {m} unroll={k}")
            _assert_inside(tubes["crown"], iterated["crown"], f"{name} crown unroll={k} vs iterated")
            _assert_inside(tubes["alpha-crown"], tubes["crown"], f"{name} alpha-crown vs crown, unroll={k}")
            for a, b in zip(tubes["ibp"], iterated["ibp"], strict=True):
                assert torch.equal(a.lower, b.lower) and torch.equal(a.upper, b.upper)


@pytest.mark.parametrize("name", ["unicycle", "quadrotor6d", "van-der-pol"])
def test_unrolled_tubes_sound_with_partition_and_step_mode(name):
    loop, x0 = _problem(name, scale=3.0)
    part = (2, 2) + (1,) * (loop.state_dim - 2)
    traj = ro.simulate(loop, x0, HORIZON, N_SAMPLES, generator=torch.Generator().manual_seed(4),
                       include_corners=True)
    with torch.no_grad():
        whole = ro.reach(loop, x0, HORIZON, method="crown", unroll=3)
        for mode in ("window", "step"):
            tube = ro.reach(loop, x0, HORIZON, method="crown", partition=part, unroll=3, unroll_intermediate=mode)
            _assert_contains(tube, traj, f"{name} partition unroll=3 {mode}")
            for t in range(HORIZON + 1):  # each cell's tube holds the trajectories that start in it
                cells = tube.cells[t]
                start = tube.cells[0]
                for c in range(cells.lower.shape[0]):
                    mine = ro.Box(start.lower[c], start.upper[c]).contains(traj[0], tol=0.0)
                    box = ro.Box(cells.lower[c], cells.upper[c])
                    assert bool(box.contains(traj[t][mine], tol=_tol(box)).all())
        step = ro.reach(loop, x0, HORIZON, method="crown", unroll=3, unroll_intermediate="step")
        _assert_inside(whole, ro.reach(loop, x0, HORIZON, method="crown"), f"{name} window vs iterated")
        _assert_contains(step, traj, f"{name} step mode")


def test_unroll_one_is_the_iterated_bound():
    loop, x0 = _problem("unicycle")
    a = ro.reach(loop, x0, 3, method="crown")
    b = ro.reach(loop, x0, 3, method="crown", unroll=1)
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x.lower, y.lower) and torch.equal(x.upper, y.upper)


def test_unrolled_strictly_tighter_on_the_double_integrator():
    loop, x0 = _problem("double-integrator", scale=4.0)
    with torch.no_grad():
        it = ro.reach(loop, x0, 5, method="crown")
        un = ro.reach(loop, x0, 5, method="crown", unroll=5)
    assert float(un[-1].volume()) < 0.9 * float(it[-1].volume())


def test_unrolled_bounds_are_differentiable():
    loop, x0 = _problem("unicycle")
    for m, o in (("crown", {}), ("alpha-crown", {"steps": 2, "differentiable": True})):
        loop.controller.zero_grad()
        tube = ro.reach(loop, x0, 4, method=m, unroll=3, partition=(2, 1, 1), **o)
        tube[-1].width.sum().backward()
        grads = [p.grad for p in loop.controller.parameters()]
        assert all(g is not None and bool(torch.isfinite(g).all()) for g in grads), m
        assert sum(float(g.abs().sum()) for g in grads) > 0, m


def test_cost_grows_linearly_in_k(monkeypatch):
    """Per step, the number of backward passes does not grow with ``k``; each pass crosses at most ``k`` copies."""
    loop, x0 = _problem("quadrotor6d")
    calls: list[int] = []
    original = crown_module.backward_bound

    def counting(graph, target, *args, **kwargs):
        calls.append(target)
        return original(graph, target, *args, **kwargs)

    monkeypatch.setattr(crown_module, "backward_bound", counting)
    per_step = {}
    for k in (2, 4, 8):
        calls.clear()
        with torch.no_grad():
            ro.reach(loop, x0, 12, method="crown", unroll=k)
        tail = 12 - k  # steps with a full window
        per_step[k] = len(calls)
        assert max(calls) < k * len(loop.graph.nodes), "a pass starts beyond the window"
        assert tail > 0
    assert per_step[2] == per_step[4] == per_step[8]


def test_unroll_errors():
    loop, x0 = _problem("double-integrator")
    with pytest.raises(ConfigError, match="unroll"):
        ro.reach(loop, x0, 2, unroll=0)
    with pytest.raises(ConfigError, match="unroll"):
        ro.reach(loop, x0, 2, unroll=2.5)
    with pytest.raises(ConfigError, match="does not support unroll"):
        ro.reach(loop, x0, 2, method="lp", unroll=2)
    with pytest.raises(ConfigError, match="compile"):
        ro.reach(loop, x0, 2, method="crown", compile=True, unroll=2)


def test_unroll_option_errors_name_the_option():
    loop, x0 = _problem("unicycle")
    with pytest.raises(ConfigError, match="unroll_intermediate"):
        ro.reach(loop, x0, 2, unroll=2, unroll_intermediate="all")
    import numpy as np

    a = ro.reach(loop, x0, 2, unroll=np.int64(2))
    b = ro.reach(loop, x0, 2, unroll=2)
    assert torch.equal(a[-1].lower, b[-1].lower)


@pytest.mark.parametrize("name", ["tora", "pendulum-division"])
def test_unroll_for_continuous_time_plants_is_sound_with_enclosures(name):
    """``reach(..., unroll=k)`` on a sampled-data loop: the same engine chain as ``verify`` (unrolled windows with
    substep enclosures); every reference trajectory stays in the sample boxes and in the enclosures, with a
    partition too."""
    from test_sampled_data import check_tube, controller, own_plant

    plant, x0 = own_plant(name)
    loop = ro.ClosedLoop(plant, controller(plant.state_dim, plant.control_dim, "tanh", seed=2))
    for partition in (None, 2):
        tube = ro.reach(loop, x0, 3, method="crown", unroll=2, partition=partition)
        assert tube.substep_enclosures is not None and len(tube.enclosures) == 3
        check_tube(loop, tube, x0, f"{name} unroll=2 partition={partition}", samples=200)

"""Taylor-model arithmetic against high-precision evaluation (mpmath), and Taylor-model tubes against trajectories.

Every operation's result is a model over the same variables ``(z, e)`` as its operands, so a check is exact in
kind: for random points ``z``, ``e`` and remainder values ``delta`` of the operands, the true result (mpmath at 60
digits, from the operands' exact float coefficients) must lie within the result's remainder of the result's
polynomial at the same ``(z, e)``.
"""

from __future__ import annotations

import math
import random

import mpmath
import pytest
import torch

import reachopt as ro
from reachopt.errors import ConfigError
from reachopt.taylor.basis import basis
from reachopt.taylor.functions import apply_function
from reachopt.taylor.model import TaylorModel

mpmath.mp.dps = 60

FUNCTIONS = {
    "sin": mpmath.sin, "cos": mpmath.cos, "exp": mpmath.exp, "tanh": mpmath.tanh,
    "sigmoid": lambda v: 1 / (1 + mpmath.exp(-v)), "reciprocal": lambda v: 1 / v, "tan": mpmath.tan,
}


def _random_model(rng: random.Random, m: int, k: int, q: int, scale: float, offset: float = 0.0) -> TaylorModel:
    bs = basis(m, k)
    coeffs = torch.tensor([[[rng.uniform(-scale, scale) / (1 + bs.degree[i].item()) for i in range(bs.size)]
                            for _ in range(2)] for _ in range(3)], dtype=torch.float64)
    coeffs[..., 0] += offset
    radius = torch.tensor([[rng.uniform(0, scale / 20) for _ in range(2)] for _ in range(3)], dtype=torch.float64)
    gens = torch.tensor([[[rng.uniform(-scale, scale) / 2 for _ in range(q)] for _ in range(2)] for _ in range(3)],
                        dtype=torch.float64).reshape(3, 2, q)
    return TaylorModel(coeffs, radius, bs, gens)


def _value(tm: TaylorModel, b: int, d: int, z: list, e: list) -> mpmath.mpf:
    """The model's polynomial and symbols at ``(z, e)`` in mpmath (the float coefficients are exact binary)."""
    total = mpmath.mpf(0)
    for a, row in enumerate(tm.basis.exponents.tolist()):
        term = mpmath.mpf(float(tm.coeffs[b, d, a]))
        for zi, p in zip(z, row, strict=True):
            term *= mpmath.mpf(zi) ** p
        total += term
    for j in range(tm.symbols):
        total += mpmath.mpf(float(tm.gens[b, d, j])) * mpmath.mpf(e[j])
    return total


def _point(rng: random.Random, tm: TaylorModel) -> tuple[list, list]:
    z = [rng.choice([-1.0, 1.0, rng.uniform(-1, 1)]) for _ in range(tm.basis.variables)]
    e = [rng.choice([-1.0, 1.0, rng.uniform(-1, 1)]) for _ in range(tm.symbols)]
    return z, e


def _operand(tm: TaylorModel, b: int, d: int, z: list, e: list, rng: random.Random) -> mpmath.mpf:
    r = mpmath.mpf(float(tm.radius[b, d]))
    return _value(tm, b, d, z, e) + r * mpmath.mpf(rng.choice([-1.0, 1.0, rng.uniform(-1, 1)]))


def _contains(result: TaylorModel, b: int, d: int, z: list, e: list, exact: mpmath.mpf) -> bool:
    return abs(exact - _value(result, b, d, z, e)) <= mpmath.mpf(float(result.radius[b, d]))


@pytest.mark.parametrize("m,k,q", [(1, 3, 0), (2, 2, 2), (3, 3, 1), (2, 4, 0)])
def test_arithmetic_contains_the_exact_result(m: int, k: int, q: int) -> None:
    """Sum, product, affine maps and bounds hold at random points, in 60-digit arithmetic."""
    rng = random.Random(m * 100 + k * 10 + q)
    for trial in range(4):
        x, y = _random_model(rng, m, k, q, 2.0 + trial), _random_model(rng, m, k, q, 1.5)
        w = torch.tensor([[rng.uniform(-3, 3) for _ in range(2)] for _ in range(2)], dtype=torch.float64)
        bias = torch.tensor([rng.uniform(-1, 1) for _ in range(2)], dtype=torch.float64)
        results = {"add": x + y, "mul": x * y, "affine": x.affine(w, bias)}
        lo, hi = x.bounds()
        for _ in range(16):
            z, e = _point(rng, x)
            b = rng.randrange(3)
            xv = [_operand(x, b, d, z, e, rng) for d in range(2)]
            yv = [_operand(y, b, d, z, e, rng) for d in range(2)]
            for d in range(2):
                assert mpmath.mpf(float(lo[b, d])) <= xv[d] <= mpmath.mpf(float(hi[b, d]))
                assert _contains(results["add"], b, d, z, e, xv[d] + yv[d])
                assert _contains(results["mul"], b, d, z, e, xv[d] * yv[d])
                lin = sum(mpmath.mpf(float(w[d, j])) * xv[j] for j in range(2)) + mpmath.mpf(float(bias[d]))
                assert _contains(results["affine"], b, d, z, e, lin)


@pytest.mark.parametrize("op", sorted(FUNCTIONS))
@pytest.mark.parametrize("k", [2, 3])
def test_functions_contain_the_exact_result(op: str, k: int) -> None:
    """Elementary functions of models: validated remainders against mpmath at random points."""
    rng = random.Random(hash((op, k)) % 1000)
    offset = {"reciprocal": 3.0, "tan": 0.2}.get(op, 0.0)
    scale = {"reciprocal": 0.8, "tan": 0.3, "exp": 1.0}.get(op, 1.5)
    for _ in range(3):
        x = _random_model(rng, 2, k, 2, scale, offset)
        out = apply_function(op, x)
        for _ in range(8):
            z, e = _point(rng, x)
            b, d = rng.randrange(3), rng.randrange(2)
            xv = _operand(x, b, d, z, e, rng)
            assert _contains(out, b, d, z, e, FUNCTIONS[op](xv)), (op, k)


def test_from_box_contains_the_box_exactly() -> None:
    """The initial model of a box with awkward float corners contains the corners (exactly)."""
    lo = torch.tensor([[0.1, -1e-300, 3.0]], dtype=torch.float64)
    hi = torch.tensor([[0.3, 5e-324, 3.0]], dtype=torch.float64)
    tm = TaylorModel.from_box(lo, hi, basis(2, 2))
    l2, h2 = tm.bounds()
    assert bool((l2 <= lo).all()) and bool((h2 >= hi).all())
    for i in range(2):
        for corner in (-1.0, 1.0):
            z = [corner if j == i else 0.0 for j in range(2)]
            target = mpmath.mpf(float((lo if corner < 0 else hi)[0, i]))
            assert abs(_value(tm, 0, i, z, []) - target) <= mpmath.mpf(float(tm.radius[0, i]))


def _quadrotor():
    run = ro.load_run("notebooks/checkpoints/quadrotor-obstacles")
    return run.loop, run.initial_set, run.horizon


def test_discrete_tube_contains_trajectories_and_keeps_the_dependence() -> None:
    """The quadrotor checkpoint: 10^4 trajectories stay in every Taylor-model box, and the final box is no looser
    than the iterated rigorous CROWN box."""
    loop, x0, horizon = _quadrotor()
    tm = ro.reach(loop, x0, horizon, method="crown", sets="taylor", order=2)
    boxes = ro.reach(loop, x0, horizon, method="crown", rigorous=True)
    gen = torch.Generator().manual_seed(0)
    xs = torch.cat([x0.sample(9000, generator=gen).double(), x0.corners().double()[:1000]])
    with torch.no_grad():
        for k in range(1, horizon + 1):
            xs = loop(xs)
            assert bool(tm[k].contains(xs).all()), k
    assert float(tm[horizon].volume().detach()) <= float(boxes[horizon].volume().detach())
    assert isinstance(tm[horizon].bounding_box(), ro.Box)
    pts = tm[horizon].sample_boundary(200, generator=gen)
    assert pts.shape == (200, 6) and bool(tm[horizon].contains(pts, tol=1e-9).all())


def test_unicycle_cells_contain_trajectories() -> None:
    """A plant with sin and cos, a partition of X_0: trajectories of each cell stay in that cell's model's box."""
    gen = torch.Generator().manual_seed(1)
    loop = ro.ClosedLoop(ro.systems.Unicycle(), ro.policies.MLP(3, [16, 16], 2, init="paper", generator=gen))
    x0 = ro.Box([0.0, 0.0, -0.5], [1.0, 1.0, 0.5])
    tm = ro.reach(loop, x0, 8, method="crown", sets="taylor", order=3, partition=[2, 1, 2])
    cells = x0.split([2, 1, 2])
    for c in range(4):
        xs = ro.Box(cells.lower[c], cells.upper[c]).sample(1500, generator=gen).double()
        with torch.no_grad():
            for k in range(1, 9):
                xs = loop.double()(xs)
                box = tm[k].bounding_box()[c]
                assert bool(box.contains(xs).all()), (c, k)


def test_continuous_time_tube_contains_trajectories_and_enclosures() -> None:
    """A continuous-time ARCH-COMP plant (single pendulum): samples and the states between them (RK4 with 40
    substeps) stay in the Taylor-model boxes and enclosures."""
    from importlib import resources

    from reachopt.workflows.arch_comp.problem import load_problem

    path = resources.files("reachopt") / "data" / "arch-comp" / "instances" / "single-pendulum.toml"
    inst = load_problem(str(path))
    x0, steps = inst.initial.to(torch.float64), min(inst.steps, 10)
    tm = ro.reach(inst.loop, x0, steps, method="crown", sets="taylor", order=2)
    gen = torch.Generator().manual_seed(2)
    start = torch.cat([x0.sample(2000, generator=gen).double(), x0.corners().double()])
    sim = inst.simulate(start, substeps=40)
    per = 39
    for k in range(1, steps + 1):
        assert bool(tm[k].contains(sim.samples[k]).all()), k
        dense = sim.dense[(k - 1) * per : k * per]
        assert bool(tm.enclosures[k - 1].contains(dense.reshape(-1, dense.shape[-1])).all()), k


def test_bad_options_get_clear_errors() -> None:
    """Taylor-model sets need CROWN, one period at a time, and a positive integer order."""
    loop, x0, _ = _quadrotor()
    with pytest.raises(ConfigError, match="crown"):
        ro.reach(loop, x0, 2, method="ibp", sets="taylor")
    with pytest.raises(ConfigError, match="unroll"):
        ro.reach(loop, x0, 2, method="crown", sets="taylor", unroll=2)
    with pytest.raises(ConfigError, match="order"):
        ro.reach(loop, x0, 2, method="crown", sets="taylor", order=0)
    with pytest.raises(ConfigError, match="sets"):
        ro.reach(loop, x0, 2, method="crown", sets="zonotope")
    with pytest.raises(ValueError, match="monomials"):
        basis(40, 6)
    assert math.comb(6 + 2, 2) == basis(6, 2).size


def test_problem_files_and_the_command_line_choose_taylor_models(tmp_path) -> None:
    """``[verify] sets`` and ``reachopt verify --sets taylor --order K``: checked at load, written to the JSON."""
    import json
    from importlib import resources

    from reachopt.cli.main import main
    from reachopt.workflows.arch_comp.problem import load_problem, override_verify

    path = str(resources.files("reachopt") / "data" / "arch-comp" / "instances" / "single-pendulum.toml")
    inst = load_problem(path)
    with pytest.raises(ConfigError, match="sets"):
        override_verify(inst, sets="zonotope")
    with pytest.raises(ConfigError, match="crown"):
        override_verify(load_problem(path), sets="taylor", method="ibp")
    with pytest.raises(ConfigError, match="order"):
        override_verify(load_problem(path), sets="taylor", order=0)
    out = tmp_path / "out.json"
    assert main(["verify", path, "--sets", "taylor", "--order", "3", "--json", str(out), "--time-limit", "120"]) == 0
    data = json.loads(out.read_text())
    assert data["verdict"] == "verified" and data["settings"]["method"]["sets"] == "taylor"
    assert data["settings"]["method"]["taylor"]["order"] == 3 and data["cell_sets"]


def test_taylor_sets_are_differentiable_in_the_policy() -> None:
    """The sets keep autograd history: a loss on the final Taylor-model box has gradients in every parameter."""
    loop, x0, _ = _quadrotor()
    tm = ro.reach(loop, x0, 5, method="crown", sets="taylor", order=2)
    (tm[5].upper - tm[5].lower).sum().backward()
    grads = [p.grad for p in loop.controller.parameters()]
    assert grads and all(g is not None and bool(torch.isfinite(g).all()) for g in grads)
    assert any(float(g.abs().sum()) > 0 for g in grads)

"""The primitive contract: every record declares every rule (or declares it unsupported), the backends read those
declarations, and a new primitive is one declaration plus one ``register`` call.

``cube`` below is such a new primitive, declared once in this file: graph capture, IBP, CROWN, the LP, CasADi and
the validated integrator then handle it with no other change. ``softsign`` declares its backend rules unsupported,
and each backend refuses it with its usual error naming it. Fixtures remove both from the registry afterwards.
"""

from __future__ import annotations

import importlib.util

import pytest
import torch
import torch.nn.functional as F
from torch import fx

import reachopt as ro
from reachopt.errors import UnknownNameError, UnsupportedOperationError
from reachopt.graph.capture import capture
from reachopt.graph.capture_rules import capture_tables
from reachopt.integration.reference import reference_trajectories
from reachopt.integration.series import constant_nodes
from reachopt.primitives import PRIMITIVES, RULES, Elementwise, register, supports, unregister
from reachopt.primitives.taylor import cauchy, square_coefficient
from reachopt.systems import TaylorIntegration

DT = torch.float64


def cube(x: torch.Tensor) -> torch.Tensor:
    """``x ** 3`` as a leaf of graph capture (wrapped below), the torch operation the new primitive captures."""
    return x * x * x


fx.wrap("cube")


class Cube(Elementwise):
    """``x ** 3``: its whole declaration."""

    name = "cube"
    captures = (cube,)

    def f(self, x, p):
        return x * x * x

    def df(self, x, p):
        return 3 * x * x

    def stationary(self, k, p):
        r = torch.sqrt((k / 3).clamp(min=0.0))  # 3 x^2 = k
        return torch.stack([r, -r], -1)

    def series(self, node, k, s, aux):
        """``y = a * a^2`` as a Cauchy product."""
        a = s[node.inputs[0]]
        if k == 0:
            return cube(a[0])
        sq = [square_coefficient(a, i) for i in range(k + 1)]
        return cauchy([(a[j], sq[k - j], 1.0) for j in range(k + 1) if a[j] is not None and sq[k - j] is not None])

    def casadi(self, ca, x, p):
        return x * x * x


class Softsign(Elementwise):
    """``x / (1 + |x|)``, with every backend rule declared unsupported."""

    name = "softsign"
    captures = (F.softsign,)
    series = casadi = lp = milp = None

    def f(self, x, p):
        return x / (1 + x.abs())

    def df(self, x, p):
        return 1 / (1 + x.abs()) ** 2

    def stationary(self, k, p):
        r = torch.where(k > 0, torch.rsqrt(k.clamp(min=1e-300)) - 1, torch.zeros_like(k)).clamp(min=0.0)
        return torch.stack([r, -r], -1)


@pytest.fixture
def cube_primitive():
    rec = register(Cube())
    yield rec
    unregister("cube")


@pytest.fixture
def softsign_primitive():
    rec = register(Softsign())
    yield rec
    unregister("softsign")


# ----------------------------------------------------------------------------- the contract
@pytest.mark.parametrize("name", sorted(PRIMITIVES))
def test_every_primitive_declares_every_rule(name):
    """Each rule is a function or an explicit ``None``; declared backend rules are what the backends look up."""
    rec = PRIMITIVES[name]
    assert rec.undeclared() == []
    for rule, attr in RULES.items():
        fn = getattr(rec, attr, None)
        assert fn is None or callable(fn), (name, rule)
        assert supports(name, rule) == (fn is not None or (rec.structural and rule in ("interval", "relax")))
    for backend in ("series", "cvxpy-lp", "cvxpy-milp"):
        assert (backend in rec.encodings) == supports(name, backend)
        if not supports(name, backend):
            with pytest.raises(UnsupportedOperationError, match=name):
                rec.encoding(backend)


def test_capture_tables_are_read_from_the_records():
    """Every torch operation a record captures is in the derived tables, converted to that primitive."""
    functions, modules = capture_tables()
    for rec in PRIMITIVES.values():
        for key in (*rec.captures, *rec.capture_rules()):
            assert key in (modules if isinstance(key, type) else functions), (rec.name, key)
        assert supports(rec.name, "capture") == bool(rec.captures or rec.capture_rules())
    assert supports("tanh", "capture") and not supports("mul", "capture")  # mul comes from the lowering of ``*``


def test_supports_answers_and_refuses_unknown_names():
    assert supports("tanh", "series") and supports("relu", "cvxpy-milp") and supports("affine", "interval")
    assert not supports("mul_abs", "series") and not supports("flow-remainder", "series")
    with pytest.raises(UnknownNameError, match="no primitive 'cube'"):
        supports("cube", "series")
    with pytest.raises(ValueError, match="unknown rule 'taylor'"):
        supports("tanh", "taylor")


def test_register_refuses_incomplete_or_clashing_records():
    class Incomplete(Elementwise):  # gives the bound rules and inherits lp / milp, but no series, no casadi
        name = "incomplete"

    with pytest.raises(ValueError, match=r"declares no \['series', 'casadi'\] rule"):
        register(Incomplete())

    class Clash(Cube):
        name = "clash"
        captures = (torch.tanh,)

    with pytest.raises(ValueError, match="'tanh' captures already"):
        register(Clash())
    with pytest.raises(ValueError, match="registered already"):
        register(type("Dup", (Cube,), {"name": "tanh"})())
    assert not {"incomplete", "clash"} & set(PRIMITIVES)


# ----------------------------------------------------------------------------- a new primitive, declared once
class _Uses(torch.nn.Module):
    def forward(self, x):
        return torch.stack([cube(x[:, 0] - 0.5 * x[:, 1]), x[:, 1] + cube(x[:, 0])], 1)


def test_new_primitive_is_captured_and_bounded_soundly(cube_primitive):
    graph = capture(_Uses(), 2)
    assert graph.op_counts()["cube"] == 2
    x = torch.randn(64, 2, dtype=DT, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(graph.forward(x), _Uses()(x), rtol=1e-12, atol=1e-12)

    step = ro.System.from_function(lambda x, u: x + 0.1 * torch.stack([cube(x[:, 1]), -cube(x[:, 0])], 1) + 0.05 * u,
                                   state_dim=2, control_dim=2)
    loop = ro.ClosedLoop(step, ro.policies.MLP(2, [6], 2, generator=torch.Generator().manual_seed(1))).double()
    box = ro.Box([-0.9, 0.2], [-0.3, 0.8], dtype=DT)
    pts = torch.cat([box.sample(2000, generator=torch.Generator().manual_seed(2)), box.corners()])
    nxt = loop(pts)
    methods = ["ibp", "crown"] + (["lp"] if importlib.util.find_spec("cvxpy") else [])
    for method in methods:
        tube = ro.reach(loop, box, 1, method=method)
        assert bool(tube[1].contains(nxt, tol=1e-12).all()), method
        assert bool(torch.isfinite(tube[1].upper - tube[1].lower).all())


@pytest.mark.skipif(importlib.util.find_spec("casadi") is None, reason="casadi not installed")
def test_new_primitive_has_its_casadi_expression(cube_primitive):
    import casadi as ca

    from reachopt.solvers.encode_casadi import casadi_step

    x = ca.SX.sym("x", 2)
    fn = ca.Function("f", [x], [casadi_step(capture(_Uses(), 2), x)])
    point = torch.tensor([[0.7, -1.3]], dtype=DT)
    assert torch.allclose(torch.as_tensor(fn(point.numpy().T).full().T), _Uses()(point), atol=1e-12)


def test_new_primitive_integrates_an_ode_soundly(cube_primitive):
    """``x1' = x2, x2' = -x1^3 + u``: the Taylor rule in the declaration is all the validated integrator needs."""
    plant = ro.System.from_ode(lambda x, u: torch.stack([x[:, 1], -cube(x[:, 0]) + u[:, 0]], 1), state_dim=2,
                               control_dim=1, period=0.2, integration=TaylorIntegration(order=4, substeps=2))
    loop = ro.ClosedLoop(plant, ro.policies.MLP(2, [6], 1, generator=torch.Generator().manual_seed(3))).double()
    assert loop.graph.op_counts().get("cube", 0) >= 1
    box = ro.Box([0.4, -0.1], [0.5, 0.0], dtype=DT)
    tube = ro.reach(loop, box, 3, method="crown")
    pts = torch.cat([box.sample(300, generator=torch.Generator().manual_seed(4)), box.corners()])
    ref = reference_trajectories(loop, pts, 3)
    for k in range(4):
        assert bool(tube[k].contains(ref.samples[k], tol=1e-9).all()), k


def test_unregistered_primitive_is_no_longer_captured():
    register(Cube())
    try:
        assert capture(_Uses(), 2).op_counts()["cube"] == 2
    finally:
        unregister("cube")
    with pytest.raises(UnsupportedOperationError, match="unsupported operation"):
        capture(_Uses(), 2)


# ----------------------------------------------------------------------------- declared unsupported
class _Soft(torch.nn.Module):
    def forward(self, z):
        return torch.stack([F.softsign(z[:, 0]), z[:, 1]], 1)


def test_backends_refuse_what_a_record_declares_unsupported(softsign_primitive):
    graph = capture(_Soft(), 2)
    assert graph.op_counts()["softsign"] == 1
    with pytest.raises(UnsupportedOperationError, match=r"softsign .*no Taylor rule"):
        constant_nodes(graph.materialize(DT), 1)
    if importlib.util.find_spec("cvxpy"):
        from reachopt.solvers.encode_cvxpy import CvxpyModel

        for backend in ("cvxpy-lp", "cvxpy-milp"):
            with pytest.raises(UnsupportedOperationError, match=f"{backend}.*'softsign'"):
                CvxpyModel(graph.materialize(DT), backend)
    if importlib.util.find_spec("casadi"):
        import casadi as ca

        from reachopt.solvers.encode_casadi import casadi_step

        with pytest.raises(UnsupportedOperationError, match="'casadi' has no encoding for primitive 'softsign'"):
            casadi_step(graph, ca.SX.sym("x", 2))
    # the bound rules come from the generic engine all the same: IBP contains the samples
    x = torch.linspace(-3, 3, 601, dtype=DT)
    lo, hi = softsign_primitive.interval(torch.tensor([-3.0], dtype=DT), torch.tensor([3.0], dtype=DT), {})
    assert bool((softsign_primitive.forward(x, {}) >= lo).all() and (softsign_primitive.forward(x, {}) <= hi).all())


def test_series_none_is_refused_up_front():
    """``mul_abs`` declares ``series = None``: a right-hand side with one is refused when it is captured."""

    class Drag(torch.nn.Module):
        def forward(self, z):
            a = z[:, 0]
            return torch.stack([a * torch.abs(a), z[:, 1]], 1)

    graph = capture(Drag(), 2)
    assert graph.op_counts()["mul_abs"] == 1
    with pytest.raises(UnsupportedOperationError, match=r"mul_abs .*no Taylor rule"):
        constant_nodes(graph.materialize(DT), 1)


def test_every_record_and_its_rules_pickle():
    """Plans and loops travel to the compile worker and to Ray workers by pickle: each record and each of its rules
    (bound methods, some built by helpers) must round-trip."""
    import pickle

    from reachopt.primitives import PRIMITIVES, RULES

    for name, record in PRIMITIVES.items():
        assert type(pickle.loads(pickle.dumps(record))) is type(record), name
        for rule in RULES.values():
            value = getattr(record, rule, None)
            if callable(value):
                pickle.loads(pickle.dumps(value))

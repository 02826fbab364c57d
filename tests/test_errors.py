"""Bad input raises a specific exception naming the cause."""

from __future__ import annotations

import math

import pytest
import torch

import reachopt as ro
from reachopt.engine.registry import get_verifier
from reachopt.errors import InvalidSetError, ReachoptError, UnsupportedOperationError, VerifierRejectedError
from reachopt.workflows.reach_problems import REACH_PROBLEMS, reach_problem


@pytest.fixture(scope="module")
def di():
    return REACH_PROBLEMS["double_integrator"].build(seed=0, dtype=torch.float64)


@pytest.mark.parametrize("lower, upper, pattern", [
    ([0.0, 1.0], [1.0], "shape"),
    ([0.0, math.nan], [1.0, 1.0], r"NaN or infinite values in dimension\(s\) \[1\]"),
    ([0.0, 0.0], [math.inf, 1.0], r"NaN or infinite values in dimension\(s\) \[0\]"),
    ([0.0, 2.0], [1.0, 1.0], r"lower > upper in dimension\(s\) \[1\]"),
])
def test_bad_boxes(lower, upper, pattern):
    with pytest.raises(InvalidSetError, match=pattern):
        ro.Box(lower, upper)


def test_error_hierarchy():
    for cls in (InvalidSetError, UnsupportedOperationError, VerifierRejectedError, ro.SolverError):
        assert issubclass(cls, ReachoptError)


def test_wrong_state_dim_to_reach(di):
    loop, _ = di
    with pytest.raises(InvalidSetError, match="3 dimensions but the system state has 2"):
        ro.reach(loop, ro.Box([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], dtype=torch.float64), horizon=2)
    with pytest.raises(InvalidSetError, match="3 dimensions"):
        ro.simulate(loop, ro.Box([0.0, 0.0, 0.0], [1.0, 1.0, 1.0]), 2, 10)


def test_batched_initial_set_rejected(di):
    loop, x0 = di
    with pytest.raises(InvalidSetError, match="partition="):
        ro.reach(loop, x0.split(2), horizon=1)


def test_initial_set_must_be_a_box(di):
    loop, _ = di
    with pytest.raises(TypeError, match="Box"):
        ro.reach(loop, (torch.zeros(2), torch.ones(2)), horizon=1)


def test_unknown_method_name(di):
    loop, x0 = di
    with pytest.raises(VerifierRejectedError, match=r"unknown method 'crwn'.*crown"):
        ro.reach(loop, x0, horizon=1, method="crwn")
    with pytest.raises(TypeError, match="verifier"):
        get_verifier(42)


def test_unknown_option_for_method(di):
    loop, x0 = di
    with pytest.raises(TypeError):
        ro.reach(loop, x0, horizon=1, method="crown", steps=3)


@pytest.mark.parametrize("horizon", [-1, -10])
def test_negative_horizon(di, horizon):
    loop, x0 = di
    with pytest.raises(ValueError, match="horizon must be >= 0"):
        ro.reach(loop, x0, horizon=horizon)


def test_zero_horizon_returns_initial_set(di):
    loop, x0 = di
    tube = ro.reach(loop, x0, horizon=0)
    assert len(tube) == 1 and tube[0] is x0


def test_bad_partition(di):
    loop, x0 = di
    with pytest.raises(InvalidSetError, match="positive cell counts"):
        ro.reach(loop, x0, horizon=1, partition=(2, 0))
    with pytest.raises(InvalidSetError, match="2 positive cell counts"):
        ro.reach(loop, x0, horizon=1, partition=(2, 2, 2))


def test_unsupported_op_in_reach():
    system = ro.System.from_function(lambda x, u: torch.atan(x) * 0.5 + u, state_dim=2, control_dim=2)
    loop = ro.ClosedLoop(system, ro.policies.MLP(2, [3], 2))
    with pytest.raises(UnsupportedOperationError, match=r"torch\.atan.*test_errors\.py"):
        ro.reach(loop, ro.Box([0.0, 0.0], [1.0, 1.0]), horizon=1)


def test_loop_input_shape_checked(di):
    loop, _ = di
    with pytest.raises(ValueError, match=r"shape \[batch, 2\]"):
        loop(torch.zeros(4, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"shape \[batch, 2\]"):
        loop(torch.zeros(2, dtype=torch.float64))


def test_closed_loop_argument_types():
    with pytest.raises(TypeError, match="System"):
        ro.ClosedLoop(lambda x, u: x, ro.policies.MLP(2, [2], 1))
    with pytest.raises(TypeError, match=r"nn\.Module"):
        ro.ClosedLoop(ro.systems.VanDerPol(), lambda x: x)


def test_bad_policy_and_system_arguments():
    with pytest.raises(ValueError, match="activation"):
        ro.policies.MLP(2, [3], 1, activation="gelu")
    with pytest.raises(ValueError, match="init"):
        ro.policies.MLP(2, [3], 1, init="xavier")
    with pytest.raises(ValueError, match="positive"):
        ro.policies.MLP(2, [0], 1)
    with pytest.raises(ValueError, match="lower <= upper"):
        ro.policies.Clamp([1.0], [0.0])
    with pytest.raises(ValueError, match="lower < upper"):
        ro.systems.Unicycle(v_limits=(1.0, -1.0))
    with pytest.raises(ValueError, match="accel_limit"):
        ro.systems.Quadrotor6D(accel_limit=-1.0)
    with pytest.raises(ValueError, match=">= 1"):
        ro.System.from_function(lambda x, u: x, state_dim=0, control_dim=1)
    with pytest.raises(TypeError, match="callable"):
        ro.System.from_function(3, state_dim=1, control_dim=1)


def test_unknown_preset_name():
    with pytest.raises(KeyError, match="unknown system 'nope'"):
        reach_problem("nope")


def test_verifier_rejects_unsupported_primitive(di):
    from reachopt.reach.interface import AbstractVerifier, Capabilities

    class ReluOnly(AbstractVerifier):
        name = "relu-only"
        capabilities = Capabilities(primitives=frozenset({"relu"}))

        def _bounds(self, loop, box):
            return box

    loop = ro.ClosedLoop(ro.systems.Pendulum(), ro.policies.MLP(2, [3], 1)).double()
    with pytest.raises(VerifierRejectedError, match=r"relu-only.*\['sin'\]"):
        ro.reach(loop, ro.Box([0.0, 0.0], [0.1, 0.1], dtype=torch.float64), 1, method=ReluOnly())
    loop2, x0 = di
    assert ReluOnly().accepts(loop2, x0) is None

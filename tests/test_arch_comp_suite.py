"""The whole ARCH-COMP suite (``pytest -m slow``): every instance's verdict is sound and never contradicts the
published one; verified instances contain scipy trajectories in every box and enclosure, falsified ones have a
counterexample that an independent scipy run confirms."""

from __future__ import annotations

import pytest
from arch_comp_helpers import assert_contained, assert_counterexample

from reachopt.workflows.arch_comp import INSTANCES, instance, run_instance
from reachopt.workflows.arch_comp.report import published

TIME_LIMIT = 600.0


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(INSTANCES))
def test_instance(name: str) -> None:
    out = run_instance(instance(name), time_limit=TIME_LIMIT)
    ref = published()[name]["verdict"]
    if out.verdict == "verified":
        assert ref != "F", f"{name}: verified, but published as falsified"
        assert assert_contained(out, starts=200) > 0
    elif out.verdict == "falsified":
        assert ref != "V", f"{name}: falsified, but published as verified"
        assert assert_counterexample(out) < 0
    else:
        assert out.reason, f"{name}: unknown without a reason"

"""The one tube loop: the fast path is the default, the reference stays equal to it, and every caller drives the
same chains (``reach``, ``reach_cells``, certification tasks, ``verify``'s monitored batches)."""

from __future__ import annotations

import math

import pytest
import torch

import reachopt as ro
from reachopt.engine import drive, get_verifier, make_chain
from reachopt.engine.chains import FastTubeChain, StepperChain
from reachopt.engine.sampled_chain import SampledChain
from reachopt.errors import IntegrationError
from reachopt.workflows.reach_problems import REACH_PROBLEMS

DT = torch.float64


def test_default_crown_is_the_fast_path_and_equals_the_reference():
    """24 unicycle steps: the default (the fast path) equals the reference to 1e-12 of the box scale in the same
    arithmetic (round-to-nearest); the reference as certificates run it (rounded outward) contains the fast boxes
    and is wider by its rounding bounds only."""
    from reachopt.primitives.rounding import outward_rounding

    loop, x0 = REACH_PROBLEMS["unicycle"].build(seed=1, dtype=DT)
    assert isinstance(make_chain(get_verifier("crown"), loop, x0, 1, horizon=24), FastTubeChain)
    fast = ro.reach(loop, x0, 24, method="crown")
    with outward_rounding(False):
        ref = ro.reach(loop, x0, 24, method="crown", fast=False)
    rigorous = ro.reach(loop, x0, 24, method="crown", fast=False)
    for t in range(25):
        a, b, r = fast[t].detach(), ref[t].detach(), rigorous[t].detach()
        scale = max(1.0, float(b.upper.abs().max()), float(b.lower.abs().max()))
        torch.testing.assert_close(a.lower, b.lower, rtol=0, atol=1e-12 * scale)
        torch.testing.assert_close(a.upper, b.upper, rtol=0, atol=1e-12 * scale)
        assert bool((r.lower <= a.lower).all() and (r.upper >= a.upper).all())
        torch.testing.assert_close(r.lower, a.lower, rtol=0, atol=1e-9 * scale)


def test_rigorous_verifiers_are_the_reference():
    """Certificates and ``verify`` ask for the rigorous verifier: CROWN's reference path; others are themselves."""
    crown = get_verifier("crown", rigorous=True)
    assert not crown.fast
    assert get_verifier(get_verifier("crown"), rigorous=True).fast is False
    ibp = get_verifier("ibp")
    assert get_verifier(ibp, rigorous=True) is ibp


def test_the_chain_follows_the_plant_and_unroll():
    loop, x0 = REACH_PROBLEMS["unicycle"].build(seed=1, dtype=DT)
    assert isinstance(make_chain(get_verifier("crown", fast=False), loop, x0, 1, horizon=3), StepperChain)
    assert isinstance(make_chain(get_verifier("crown"), loop, x0, 2, horizon=3), StepperChain)
    ct, c0 = REACH_PROBLEMS["unicycle-ct"].build(seed=1, dtype=DT)
    one = make_chain(get_verifier("crown"), ct, c0, 1, horizon=3)
    assert isinstance(one, StepperChain) and one.enclosures
    assert isinstance(make_chain(get_verifier("crown"), ct, c0, 2, horizon=3), SampledChain)


class _DropSecond:
    """A monitor that drops cell 1 after the first period and records what it saw."""

    def __init__(self):
        self.failed, self.expired, self.seen = [], [], []

    def begin(self, lower, upper):
        return torch.arange(lower.shape[0])

    def observe(self, k, rows, step):
        self.seen.append(rows.tolist())
        return rows != 1

    def fail(self, rows, k, reason):
        self.failed.append((rows, k, reason))

    def expire(self, rows):
        self.expired += rows.tolist()


@pytest.mark.parametrize("fast", [True, False])
def test_monitored_drive_drops_cells_and_pads_nan(fast):
    """A dropped cell reads NaN from the next period on; the others equal an unmonitored run."""
    loop, x0 = REACH_PROBLEMS["unicycle"].build(seed=1, dtype=DT)
    cells = ro.Box(x0.split(2).lower[:4], x0.split(2).upper[:4])
    verifier = get_verifier("crown", fast=fast)
    free = drive(make_chain(verifier, loop, cells, 1, horizon=3), cells, 3)
    monitor = _DropSecond()
    with torch.no_grad():
        watched = drive(make_chain(verifier, loop, cells, 1, horizon=3), cells, 3, monitor=monitor)
    assert monitor.seen == [[0, 1, 2, 3], [0, 2, 3], [0, 2, 3]]
    assert len(watched.boxes) == 4
    for t in range(1, 4):
        keep = [0, 2, 3]
        torch.testing.assert_close(watched.boxes[t].lower[keep], free.boxes[t].lower[keep].detach())
        assert bool(torch.isnan(watched.boxes[t].lower[1]).all()) == (t >= 2)
    late = _DropSecond()
    drive(make_chain(verifier, loop, cells, 1, horizon=3), cells, 3, monitor=late, deadline=-math.inf)
    assert late.expired == [0, 1, 2, 3] and late.seen == []


def test_monitored_drive_isolates_a_cell_whose_bounds_fail():
    """A chain that raises for one cell only: that cell fails alone (bisection), the others go on."""

    class Flaky(StepperChain):
        def next(self):
            if bool((self.box.lower[:, 0] == 0.6).any()):  # only from its start box
                raise IntegrationError("no a-priori enclosure (test)")
            return super().next()

        def select(self, rows):
            out = Flaky(self.stepper, self.n, self.enclosures)
            out.start(self.box.lower[rows], self.box.upper[rows])
            return out

    loop, _ = REACH_PROBLEMS["unicycle"].build(seed=1, dtype=DT)
    lo = torch.zeros(4, 3, dtype=DT)
    lo[:, 0] = torch.tensor([0.0, 0.6, 0.1, 0.2], dtype=DT)
    cells = ro.Box(lo, lo + 0.01)
    monitor = _DropSecond()
    monitor.observe = lambda k, rows, step: torch.ones(rows.numel(), dtype=torch.bool)
    chain = Flaky(get_verifier("ibp").stepper(loop, DT, "cpu"), 3, False)
    with torch.no_grad():
        run = drive(chain, cells, 2, monitor=monitor)
    assert [(rows, k) for rows, k, _ in monitor.failed] == [([1], 1)]
    assert bool(torch.isnan(run.boxes[1].lower[1]).all()) and bool(torch.isfinite(run.boxes[2].lower[0]).all())


def test_reach_command_unrolls_continuous_time_plants_and_runs_rigorous(capsys):
    """``reachopt reach --unroll K`` reaches a continuous-time preset; ``--rigorous`` runs the reference path."""
    from reachopt.cli.main import main

    assert main(["reach", "--system", "unicycle-ct", "--horizon", "2", "--unroll", "2", "--float64"]) == 0
    assert "unicycle-ct: crown, horizon 2" in capsys.readouterr().out
    assert main(["reach", "--horizon", "2", "--rigorous", "--float64"]) == 0

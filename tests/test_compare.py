"""Cross-check of verifiers: rows, soundness/ordering checks, skipped verifiers, failure cases and replay."""

from __future__ import annotations

import json

import pytest
import torch

import reachopt as ro
from reachopt.cli.main import main
from reachopt.errors import ReachoptError
from reachopt.plotting.widths import plot_widths
from reachopt.reach.interface import AbstractVerifier, Capabilities
from reachopt.verifiers.core import CROWN
from reachopt.workflows.compare import SoundnessWarning, compare, load_case, replay


class ShrunkCROWN(AbstractVerifier):
    """A deliberately unsound verifier (CROWN boxes shrunk by 20 %): the checks must catch it."""

    name = "shrunk-crown"
    capabilities = Capabilities(sound=True)

    def _bounds(self, loop, box):
        b = CROWN().bounds(loop, box).box
        c, r = b.center, b.radius * 0.8
        return ro.Box(c - r, c + r, validate=False)


class Rejecting(AbstractVerifier):
    """Accepts nothing."""

    name = "rejecting"

    def accepts(self, loop, box):
        return "only for testing rejection"


def _problem():
    system = ro.systems.DoubleIntegrator(control_limits=(-1.0, 1.0))
    policy = ro.policies.MLP(2, [6, 4], 1, init="glorot", generator=torch.Generator().manual_seed(4))
    return ro.ClosedLoop(system, policy).double(), ro.Box([2.5, -0.25], [3.0, 0.25], dtype=torch.float64)


def test_compare_rows_and_checks_pass(tmp_path):
    loop, x0 = _problem()
    res = compare((loop, x0, 3), ["ibp", "crown", "alpha-crown", "sampling", "nlp", "nope", Rejecting()],
                  options={"nlp": {"starts": 1}, "sampling": {"samples": 10_000}}, case_dir=tmp_path)
    assert res.ok and res.case_file is None and not list(tmp_path.iterdir())
    assert res.verifiers() == ["ibp", "crown", "alpha-crown", "sampling", "nlp"]
    assert len(res.rows) == 5 * 4
    assert "nope" in res.skipped and "unknown method" in res.skipped["nope"]
    assert res.skipped["rejecting"] == "only for testing rejection"
    kinds = {c.kind for c in res.checks}
    assert {"inner-in-sound", "order-one-step", "order-tube"} <= kinds
    inner_checks = [c for c in res.checks if c.kind == "inner-in-sound"]
    assert len(inner_checks) == 3 * 2 * 3 and all(c.ok for c in inner_checks)
    w = res.widths("ibp")
    assert w.shape == (4, 2) and bool((res.widths("crown") <= w + 1e-9).all())
    d = json.loads(json.dumps(res.to_dict()))
    assert d["failures"] == 0 and len(d["rows"]) == 20
    assert "SOUNDNESS FAILURE" not in res.report() and "atol" in res.report()
    plot_widths(res, tmp_path / "w.png")
    assert (tmp_path / "w.png").stat().st_size > 0


def test_soundness_failure_is_loud_saved_and_replays(tmp_path, capsys):
    loop, x0 = _problem()
    with pytest.warns(SoundnessWarning, match="SOUNDNESS FAILURE") as record:
        res = compare((loop, x0, 2), ["crown", "sampling", ShrunkCROWN()], options={"sampling": {"samples": 2000}},
                      case_dir=tmp_path)
    assert not res.ok
    bad = {(c.inner, c.outer) for c in res.failures}
    assert ("sampling", "shrunk-crown") in bad
    assert "reachopt replay" in str(record[0].message)
    assert capsys.readouterr().out == ""  # a library call prints nothing; the warning carries the report
    case = load_case(res.case_file)
    assert case["horizon"] == 2 and case["x0"] == x0.tolist() and "policy_state_dict" in case
    again = replay(res.case_file, verbose=False)
    assert not again.ok
    assert main(["replay", res.case_file]) == 1
    with pytest.raises(ReachoptError, match="does not exist"):
        load_case(tmp_path / "missing.pt")


def test_targets_by_name_and_cli(tmp_path):
    res = compare("pendulum", ["ibp", "crown"], horizon=2)  # a reach preset
    assert res.ok and res.problem["horizon"] == 2
    res = compare("double_integrator", ["crown", "sampling"], horizon=2,  # an experiment, either spelling
                  options={"sampling": {"samples": 500}})
    assert res.ok and res.problem["name"] == "double-integrator"
    with pytest.raises(ReachoptError, match=r"unknown target .no-such-target.*run directory"):
        compare("no-such-target", ["crown"])
    js, png = tmp_path / "c.json", tmp_path / "c.png"
    code = main(["compare", "van_der_pol", "--verifiers", "ibp,crown,sampling", "--horizon", "2",
                 "--json", str(js), "--plot", str(png), "--case-dir", str(tmp_path)])
    assert code == 0
    data = json.loads(js.read_text())
    assert data["failures"] == 0 and png.exists()
    assert compare("pendulum", ["crown", "bogus"], horizon=1).skipped["bogus"].startswith("unknown method")


def test_compare_keeps_caller_loop_dtype():
    system = ro.systems.DoubleIntegrator()
    loop = ro.ClosedLoop(system, ro.policies.MLP(2, [4], 1, generator=torch.Generator().manual_seed(0)))
    res = compare((loop, ro.Box([0.0, 0.0], [0.1, 0.1]), 1), ["crown", "sampling"],
                  options={"sampling": {"samples": 100}})
    assert res.ok
    assert next(loop.parameters()).dtype == torch.float32

"""Certification: a short CLI training run certifies; certificates re-check; tampering is caught; invariance."""

import json
import shutil

import pytest
import torch

import reachopt as ro
from reachopt.certify.loop import certify
from reachopt.cli.main import main
from reachopt.specs import Invariance
from reachopt.training.runs import CERTIFICATE, LOSS_PLOT, METRICS, REACH_PLOT, load_run
from reachopt.workflows.certify_run import check_certificate


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """The small double-integrator experiment trained by ``reachopt train`` until its boxes pass the spec."""
    out = tmp_path_factory.mktemp("runs") / "di"
    assert main(["train", "double-integrator", "--out", str(out), "--no-progress"]) == 0
    return out


def test_short_run_improves_and_certifies(run_dir):
    rows = [json.loads(line) for line in (run_dir / METRICS).read_text().splitlines()]
    assert rows[-1]["loss"] < 0.1 * rows[0]["loss"]
    cert = json.loads((run_dir / CERTIFICATE).read_text())
    assert cert["verified"] is True and cert["verifier"] == "crown" and cert["dtype"] == "float64"
    assert cert["goal_step"] is not None and cert["tolerance"] > 0
    assert len(cert["boxes"]) == cert["horizon"] + 1 and len(cert["statuses"]) == cert["horizon"]
    assert all(m > 0 for m in cert["obstacle_margin_per_step"])
    assert cert["sampled"]["n"] >= 10_000 and cert["sampled"]["outside_boxes"] == 0 and cert["sampled"]["satisfied"]
    assert {"reachopt", "torch", "python"} <= set(cert["versions"]) and len(cert["policy_sha256"]) == 64
    assert (run_dir / REACH_PLOT).stat().st_size > 0 and (run_dir / LOSS_PLOT).stat().st_size > 0


def test_load_run_rechecks_by_sampling(run_dir):
    run = ro.load_run(run_dir)
    assert run.horizon == run.spec.horizon and run.initial_set.dtype == torch.float64
    tube = ro.reach(run.loop, run.initial_set, run.horizon, method="crown")
    states = ro.simulate(run.loop, run.initial_set, run.horizon, 10_000, generator=torch.Generator().manual_seed(5),
                         include_corners=True)
    for t, box in enumerate(tube):
        assert bool(box.contains(states[t], tol=1e-9).all())
    assert run.spec.evaluate(list(tube)).satisfied


def test_check_accepts_an_untouched_certificate(run_dir):
    assert check_certificate(run_dir / CERTIFICATE) == []
    assert main(["check", str(run_dir / CERTIFICATE)]) == 0


@pytest.mark.parametrize("tamper", ["verdict", "box", "hash", "spec", "verifier", "goal_step"])
def test_check_rejects_tampered_certificates(run_dir, tmp_path, tamper):
    cert = json.loads((run_dir / CERTIFICATE).read_text())
    if tamper == "verdict":
        cert["verified"] = not cert["verified"]
    elif tamper == "box":
        cert["boxes"][3][1][0] -= 0.01
    elif tamper == "hash":
        cert["policy_sha256"] = "0" * 64
    elif tamper == "spec":
        cert["spec"]["obstacles"] = []
    elif tamper == "verifier":
        cert["verifier"] = "ibp"
    else:
        cert["goal_step"] = cert["goal_step"] + 1
    bad = tmp_path / "tampered.json"
    bad.write_text(json.dumps(cert))
    assert check_certificate(bad, run_dir)
    assert main(["check", str(bad), "--run", str(run_dir)]) == 1


def test_check_catches_a_changed_policy(run_dir, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(run_dir, copy)
    state = torch.load(copy / "checkpoint.pt", weights_only=True)
    first = next(iter(state["policy"]))
    state["policy"][first] = state["policy"][first] + 0.1
    torch.save(state, copy / "checkpoint.pt")
    problems = check_certificate(copy / CERTIFICATE)
    assert any("policy_sha256" in p for p in problems)


def test_certify_command_and_spec_override(run_dir, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(run_dir, copy)
    assert main(["certify", str(copy)]) == 0
    code = main(["certify", str(copy), "--spec", "invariance"])
    cert = json.loads((copy / CERTIFICATE).read_text())
    assert cert["spec_kind"] == "invariance" and code == (0 if cert["verified"] else 1)
    assert check_certificate(copy / CERTIFICATE) == []
    assert main(["certify", str(copy), "--verifier", "nope"]) == 2


def test_partitioned_certificate_is_tighter_and_rechecks(run_dir, tmp_path):
    copy = tmp_path / "part"
    shutil.copytree(run_dir, copy)
    plain = json.loads((copy / CERTIFICATE).read_text())
    assert main(["certify", str(copy), "--partition", "3", "2"]) == 0
    cert = json.loads((copy / CERTIFICATE).read_text())
    assert cert["partition"] == [3, 2] and cert["verified"]
    assert max(cert["goal_margin_per_step"]) >= max(plain["goal_margin_per_step"]) - 1e-9
    assert check_certificate(copy / CERTIFICATE) == []
    assert len(cert["cells"]) == 6  # the grid's cells are listed; without a grid they are what check recomputes
    cells = cert.pop("cells")
    cert["partition"] = None  # a certificate claiming other cells than it was computed with
    (copy / CERTIFICATE).write_text(json.dumps(cert))
    assert any(p.startswith("verified") or p.startswith("boxes") for p in check_certificate(copy / CERTIFICATE))
    cert["cells"] = cells  # the same cells, listed without their grid: only a refinement lists cells so
    (copy / CERTIFICATE).write_text(json.dumps(cert))
    assert any("refine record" in p and p.startswith("cells, partition, refine:")
               for p in check_certificate(copy / CERTIFICATE))


def _contracting_loop():
    system = ro.System.from_function(lambda x, u: 0.5 * x + u, state_dim=2, control_dim=2)
    policy = ro.policies.MLP(2, [8], 2, init="paper", generator=torch.Generator().manual_seed(0))
    return ro.ClosedLoop(system, policy).double()


def test_invariance_certificate_on_a_contraction():
    loop = _contracting_loop()
    x0 = ro.Box([2.0, -3.0], [3.0, -2.0], dtype=torch.float64)
    cert = certify(loop, x0, Invariance(4, 10), samples=2000)
    inv = cert["invariant_set"]
    assert cert["verified"] and inv is not None and 4 <= inv["t"] <= 10
    s = ro.Box(inv["lower"], inv["upper"], dtype=torch.float64)
    img = ro.reach(loop, s, 1, method="crown")[1]
    assert s.contains(img)
    pts = s.sample(10_000, generator=torch.Generator().manual_seed(2))
    pts = torch.cat([pts, s.corners()])
    assert bool(s.contains(loop(pts)).all())
    assert cert["sampled"]["satisfied"] and cert["sampled"]["outside_boxes"] == 0


def test_no_invariant_set_for_an_expanding_loop():
    system = ro.System.from_function(lambda x, u: 1.5 * x + 0 * u, state_dim=2, control_dim=1)
    loop = ro.ClosedLoop(system, ro.policies.MLP(2, [4], 1)).double()
    cert = certify(loop, ro.Box([1.0, 1.0], [2.0, 2.0], dtype=torch.float64), Invariance(2, 5), samples=100)
    assert cert["verified"] is False and cert["invariant_set"] is None


def test_list_command(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    for name in ("unicycle-reach-avoid", "unicycle-notebook", "quadrotor-obstacles", "double-integrator"):
        assert name in out
    assert main(["plot", "/nonexistent/run"]) == 2


def test_load_run_missing_dir(tmp_path):
    with pytest.raises(ro.ReachoptError, match="no checkpoint"):
        load_run(tmp_path)

"""Refinement of X_0 (``certify --refine``): exact cover check, bisection, proof, counterexample, budget, recheck."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

import reachopt as ro
from reachopt.certify.refine import HEURISTICS, RefineOptions, refine
from reachopt.cli.main import main
from reachopt.errors import ConfigError, InvalidSetError
from reachopt.reach.cells import bisect, covers
from reachopt.specs import Goal, Invariance, Obstacle, ReachAvoid
from reachopt.training.runs import load_run
from reachopt.workflows.certify_run import certify_run, check_certificate
from reachopt.workflows.reach_problems import REACH_PROBLEMS

DT = torch.float64
URA = Path(__file__).resolve().parents[1] / "notebooks" / "checkpoints" / "unicycle-reach-avoid"
QUIET = {"progress": False}


def _box(lo, up):
    return ro.Box(lo, up, dtype=DT)


# ----------------------------------------------------------------------------- covers / bisect
def test_covers_grids_trees_gaps_and_overlaps():
    x0 = _box([0.0, -1.0, 2.0], [1.0, 1.0, 3.0])
    assert covers(x0, x0.split((3, 2, 5)))
    cells = x0.split(2)
    assert not covers(x0, ro.Box(cells.lower[1:], cells.upper[1:]))  # one cell missing
    over = ro.Box(torch.cat([cells.lower, x0.lower[None] - 1]), torch.cat([cells.upper, x0.upper[None] + 1]))
    assert covers(x0, over)  # overlapping and larger cells are fine
    tree = ro.Box(x0.lower[None], x0.upper[None])
    g = torch.Generator().manual_seed(0)
    for _ in range(6):
        which = torch.rand(tree.lower.shape[0], generator=g) < 0.6
        if not bool(which.any()):
            continue
        dims = torch.randint(0, 3, (int(which.sum()),), generator=g)
        children, keep = bisect(tree, which, dims)
        tree = ro.Box(torch.cat([tree.lower[keep], children.lower]), torch.cat([tree.upper[keep], children.upper]))
    assert covers(x0, tree)
    shrunk = ro.Box(tree.lower.clone(), tree.upper.clone())
    shrunk.upper[0, 0] -= 1e-12  # a sliver of a gap
    assert not covers(x0, shrunk)


def test_covers_degenerate_dimension():
    x0 = _box([0.0, 0.5], [1.0, 0.5])  # zero width in dimension 1
    assert covers(x0, x0.split((4, 1)))
    off = _box([[0.0, 0.6], [0.5, 0.0]], [[0.5, 0.7], [1.0, 1.0]])
    assert not covers(x0, off)


def test_reach_checks_given_cells_cover():
    loop, x0 = REACH_PROBLEMS["double-integrator"].build(dtype=DT)
    cells = x0.split(2)
    tube = ro.reach(loop, x0, 2, partition=cells)
    assert tube.cells[0].lower.shape == (4, 2)
    with pytest.raises(InvalidSetError, match="cover"):
        ro.reach(loop, x0, 2, partition=ro.Box(cells.lower[:3], cells.upper[:3]))


# ----------------------------------------------------------------------------- refine on the shipped policy
def test_refine_proves_the_unicycle_checkpoint_and_its_cells_cover_x0():
    run = load_run(URA)
    for heuristic in HEURISTICS:
        res = refine(run.loop, run.initial_set, run.spec, options=RefineOptions(heuristic=heuristic, **QUIET))
        assert res.status == "verified", heuristic
        assert covers(run.initial_set.to(DT), res.cells)
        assert bool((res.margins >= 0).all()) and res.cells.lower.shape[0] > 1  # plain CROWN alone fails
        assert res.history[-1]["proven_share"] == 1.0


def test_refine_with_unroll_needs_fewer_cells():
    run = load_run(URA)
    plain = refine(run.loop, run.initial_set, run.spec, options=RefineOptions(**QUIET))
    unrolled = refine(run.loop, run.initial_set, run.spec, verifier_options={"unroll": 4},
                      options=RefineOptions(**QUIET))
    assert unrolled.status == "verified" and unrolled.cells.lower.shape[0] <= plain.cells.lower.shape[0]


def test_refine_falsifies_with_a_real_trajectory():
    run = load_run(URA)
    sim = ro.simulate(run.loop.to(DT), run.initial_set.to(DT), 24, 1, generator=torch.Generator().manual_seed(0))
    at = sim[10, 0, :2].tolist()  # an obstacle placed on a true trajectory
    spec = ReachAvoid(run.spec.goal, [Obstacle.box(at, 0.05, [0, 1])], 24)
    res = refine(run.loop, run.initial_set, spec, options=RefineOptions(**QUIET))
    assert res.status == "falsified"
    cex = res.counterexample
    x = torch.tensor(cex["initial_states"][0], dtype=DT)
    assert bool(run.initial_set.to(DT).contains(x[None]).all())
    states = ro.simulate(run.loop.to(DT), ro.Box(x, x), 24, 1)[:, 0]
    assert torch.allclose(states, torch.tensor(cex["trajectories"][0], dtype=DT))
    assert bool(spec.obstacles[0].contains_points(states).any())  # it really collides


def test_refine_stops_on_budget():
    run = load_run(URA)
    unreachable = ReachAvoid(Goal.box([7.0, 7.0], 0.03, [0, 1]), run.spec.obstacles, 24)
    res = refine(run.loop, run.initial_set, unreachable, options=RefineOptions(time_limit=1e-9, **QUIET))
    assert res.status in ("unknown", "falsified")
    assert covers(run.initial_set.to(DT), res.cells)
    tiny = refine(run.loop, run.initial_set, run.spec, options=RefineOptions(max_cells=1, **QUIET))
    assert tiny.status == "unknown" and tiny.cells.lower.shape[0] == 1


def test_refine_errors():
    run = load_run(URA)
    with pytest.raises(ConfigError, match="reach-avoid"):
        refine(run.loop, run.initial_set, Invariance(10, 20, run.spec.goal), options=RefineOptions(**QUIET))
    with pytest.raises(ConfigError, match="heuristic"):
        refine(run.loop, run.initial_set, run.spec, options=RefineOptions(heuristic="random", **QUIET))


# ----------------------------------------------------------------------------- CLI and recheck
def test_cli_refine_writes_cells_and_check_recomputes(tmp_path, capsys):
    run_dir = tmp_path / "ura"
    shutil.copytree(URA, run_dir)
    assert main(["certify", str(run_dir), "--refine", "--time-limit", "60", "--unroll", "2"]) == 0
    assert "refinement: verified" in capsys.readouterr().out
    cert_path = run_dir / "certificate.json"
    cert = json.loads(cert_path.read_text())
    assert cert["verified"] and cert["partition"] is None and cert["verifier_options"] == {"unroll": 2}
    cells = torch.tensor(cert["cells"], dtype=DT)
    assert cells.shape[1:] == (2, 3) and covers(load_run(run_dir).initial_set.to(DT), ro.Box(cells[:, 0], cells[:, 1]))
    assert check_certificate(cert_path) == []
    cert["cells"] = cert["cells"][1:]  # drop a cell: the cover check fails
    cert_path.write_text(json.dumps(cert))
    assert any("cover" in p for p in check_certificate(cert_path))
    cert["cells"] = [[[-0.1, 0.9, -0.1], [0.1, 1.1, 0.1]]]  # X_0 whole: recomputes, but the verdict differs
    cert["verifier_options"] = {}
    cert_path.write_text(json.dumps(cert))
    assert any("verified" in p for p in check_certificate(cert_path))


def test_cli_refine_rejects_partition(tmp_path, capsys):
    run_dir = tmp_path / "ura"
    shutil.copytree(URA, run_dir)
    assert main(["certify", str(run_dir), "--refine", "--partition", "2"]) != 0
    assert "--refine" in capsys.readouterr().err


def test_cli_refine_falsifies_the_quadrotor_and_check_resimulates(tmp_path, capsys):
    """The shipped quadrotor policy's spread exceeds the goal box: refinement stops on a real counterexample."""
    run_dir = tmp_path / "quad"
    shutil.copytree(URA.parent / "quadrotor-obstacles", run_dir)
    assert main(["certify", str(run_dir), "--refine", "--time-limit", "30"]) == 1
    assert "counterexample" in capsys.readouterr().out
    cert_path = run_dir / "certificate.json"
    cert = json.loads(cert_path.read_text())
    assert not cert["verified"] and cert["refine"]["status"] == "falsified"
    assert check_certificate(cert_path) == []
    cert["counterexample"]["initial_states"][0][0] += 1e-3  # no longer the start of the recorded trajectory
    cert_path.write_text(json.dumps(cert))
    assert any("counterexample" in p for p in check_certificate(cert_path))


# ----------------------------------------------------------------------------- refine="auto" (reachopt train)
def test_auto_refines_only_where_the_bounds_failed_and_check_recomputes(tmp_path):
    """The shipped unicycle policy: CROWN over X_0 whole misses the goal, every sample reaches it, so ``auto``
    refines and verifies. The shipped quadrotor policy's samples miss the goal: no refinement, not verified."""
    run_dir = tmp_path / "ura"
    shutil.copytree(URA, run_dir)
    cert = certify_run(run_dir, refine="auto", time_limit=60)
    assert cert["verified"] and cert["refine"]["status"] == "verified" and cert["partition"] is None
    first = cert["refine"]["first"]
    assert first["partition"] is None and not first["verified"] and first["goal_margin"] < 0 < first["obstacle_margin"]
    assert len(cert["cells"]) == cert["refine"]["cells"] > 1
    assert check_certificate(run_dir / "certificate.json") == []
    quad = certify_run(URA.parent / "quadrotor-obstacles", refine="auto", write=False)
    assert not quad["verified"] and not quad["sampled"]["satisfied"] and "refine" not in quad
    with pytest.raises(ConfigError, match="refine must be one of"):
        certify_run(run_dir, refine="sometimes", write=False)


def test_cli_train_refines_by_default_and_not_when_off(tmp_path, capsys):
    """``reachopt train``: one fine-tuning epoch from the shipped unicycle policy; the default certificate
    refines X_0 (verified), ``--refine off`` keeps the certificate over X_0 whole (not verified)."""
    base = ["train", "unicycle-reach-avoid", "--init-from", str(URA), "--epochs", "1", "--no-progress",
            "--compile", "off"]
    assert main([*base, "--out", str(tmp_path / "auto")]) == 0
    out = capsys.readouterr().out
    assert "VERIFIED" in out and "refinement: verified" in out and "whole X_0 was not verified" in out
    assert json.loads((tmp_path / "auto" / "certificate.json").read_text())["refine"]["first"]["partition"] is None
    assert main([*base, "--out", str(tmp_path / "off"), "--refine", "off"]) == 0
    out = capsys.readouterr().out
    assert "NOT verified" in out and "refinement" not in out
    assert "refine" not in json.loads((tmp_path / "off" / "certificate.json").read_text())

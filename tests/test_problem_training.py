"""Training and repairing controllers for problem files until they verify, and exporting them (issue 26).

The small problem (``examples/double-integrator.toml``) trains to verified in about a second; the continuous-time
checks use TORA, whose first check already verifies (the new network imitates the benchmark controller first).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from torch import nn

from reachopt.cli import main
from reachopt.errors import ConfigError, RunExistsError
from reachopt.sets import Box
from reachopt.specs.temporal import TemporalProperty
from reachopt.training.property_loss import PropertyLoss, SetsForLoss, trajectory_loss
from reachopt.workflows.arch_comp import INSTANCES, load_problem, run_instance
from reachopt.workflows.problem_training import TrainTable, train_problem
from reachopt.workflows.problem_training.checks import simulation_starts
from reachopt.workflows.problem_training.policy import aggregate, reference

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "double-integrator.toml"


@pytest.fixture(autouse=True)
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("runs") / "di"
    result = train_problem(EXAMPLE, out, progress=False)
    assert result.stopped == "verified", result.verification
    return out


# ------------------------------------------------------------------ losses from the property
def _prop(items, n=2, horizon=4.0):
    return TemporalProperty.from_config(items, n, horizon)


def _sets(lo, hi):
    return SetsForLoss(torch.tensor(lo, dtype=torch.float64), torch.tensor(hi, dtype=torch.float64))


def test_inside_loss_is_zero_exactly_when_each_box_is_inside_with_the_margin() -> None:
    loss = PropertyLoss(_prop([{"kind": "inside", "box": {"x1": [-1, 1]}, "at": "all"}]), 1.0, 2, False, margin=0.1)
    inside = _sets([[[0, 0]], [[-0.8, 5]], [[0.7, 0]]], [[[0, 0]], [[0.8, 6]], [[0.8, 0]]])
    value, terms, worst = loss(inside)
    assert float(value) == 0.0 and terms == {"inside": 0.0} and worst == pytest.approx(0.2)
    near = _sets([[[0, 0]], [[-0.85, 0]], [[0, 0]]], [[[0, 0]], [[0.8, 0]], [[0, 0]]])
    assert float(loss(near)[0]) == pytest.approx(0.05 / 2 / 2)  # 0.05 short of -0.8, width 2, mean of 2 boxes


def test_avoid_loss_needs_separation_along_one_coordinate_and_is_differentiable() -> None:
    loss = PropertyLoss(_prop([{"kind": "avoid", "box": {"x1": [1, 2], "x2": [1, 2]}, "at": "all"}]), 1.0, 1, False,
                        margin=0.0)
    lo = torch.tensor([[[0.0, 0.0]], [[0.5, 1.5]]], dtype=torch.float64, requires_grad=True)
    hi = torch.tensor([[[0.0, 0.0]], [[1.5, 1.8]]], dtype=torch.float64, requires_grad=True)
    value, _, worst = loss(SetsForLoss(lo, hi))
    assert worst < 0 and float(value.detach()) > 0
    value.backward()
    assert float(hi.grad.abs().sum()) > 0
    apart = _sets([[[0, 0]], [[0.5, 1.5]]], [[[0, 0]], [[0.9, 1.8]]])
    assert float(loss(apart)[0]) == 0.0 and loss(apart)[2] == pytest.approx(0.1)


def test_constraint_loss_scores_the_corners_and_a_short_tube_scores_what_it_reaches() -> None:
    prop = _prop([{"kind": "constraint", "constraints": ["x1 + x2 <= 1"], "at": "all"},
                  {"kind": "inside", "box": {"x1": [-1, 1]}, "at": "final"}])
    loss = PropertyLoss(prop, 1.0, 4, False, margin=0.0)
    short = _sets([[[0, 0]], [[0, 0]]], [[[0, 0]], [[0.75, 0.75]]])  # 1 of 4 steps: the final clause is not due
    value, terms, _ = loss(short)
    assert set(terms) == {"constraint"} and float(value) == pytest.approx(0.5)


def test_a_property_that_no_controller_can_change_is_refused() -> None:
    prop = _prop([{"kind": "inside", "box": {"x1": [-1, 1]}, "at": [0, 0]}])
    with pytest.raises(ConfigError, match="concerns no time after the start"):
        PropertyLoss(prop, 1.0, 4, True)


def test_trajectory_loss_is_zero_for_trajectories_that_satisfy_with_the_margin() -> None:
    prop = _prop([{"kind": "inside", "box": {"x1": [-1, 1]}, "at": "all"}])
    good = torch.zeros(3, 5, 2, dtype=torch.float64)
    assert float(trajectory_loss(prop, 1.0, good, None, None, margin=0.1)[0]) == 0.0
    bad = good.clone()
    bad[2, 0, 0] = 1.5
    value, worst = trajectory_loss(prop, 1.0, bad, None, None, margin=0.0)
    assert worst == pytest.approx(-0.5) and float(value) > 0


# ------------------------------------------------------------------ the [train] table
def test_train_table_defaults_and_errors() -> None:
    assert TrainTable.from_table(None) == TrainTable()
    with pytest.raises(ConfigError, match="did you mean 'epochs'"):
        TrainTable.from_table({"epoch": 3})
    with pytest.raises(ConfigError, match="activation must be one of"):
        TrainTable.from_table({"activation": "gelu"})
    with pytest.raises(ConfigError, match="output_limits"):
        TrainTable.from_table({"output_limits": [[1], [0]]})


def test_a_bad_train_key_fails_when_the_problem_is_loaded(tmp_path: Path) -> None:
    path = tmp_path / "p.toml"
    path.write_text(EXAMPLE.read_text().replace("verify_every = 20", "verify_evry = 20"))
    with pytest.raises(ConfigError, match="unknown key \\[train\\] 'verify_evry'; did you mean 'verify_every'"):
        load_problem(path, need_controller=False)


# ------------------------------------------------------------------ training, resume, run directories
def test_the_small_problem_trains_to_verified_with_a_proof(trained: Path) -> None:
    files = {p.name for p in trained.iterdir()}
    assert {"checkpoint.pt", "config.json", "metrics.jsonl", "verification.json"} <= files
    record = json.loads((trained / "verification.json").read_text())
    assert record["verdict"] == "verified" and record["cell_sets"]
    config = json.loads((trained / "config.json").read_text())["experiment"]
    assert config["name"] == "double-integrator" and len(config["sha256"]) == 64 and config["mode"] == "train"
    lines = (trained / "metrics.jsonl").read_text().splitlines()
    assert json.loads(lines[-1])["check"]["verified"] is True


def test_an_interrupted_run_resumes_where_it_stopped(tmp_path: Path) -> None:
    out = tmp_path / "run"
    first = train_problem(EXAMPLE, out, progress=False, epochs=4)
    assert first.stopped == "epochs" and first.epochs == 4
    again = train_problem(EXAMPLE, out, progress=False, resume=True, epochs=300)
    assert again.stopped == "verified" and again.epochs > 4
    assert again.history[0]["epoch"] == 4
    epochs = [json.loads(line)["epoch"] for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert epochs == list(range(again.epochs))


def test_polish_goes_on_after_the_first_verified_controller_and_keeps_the_fastest(tmp_path: Path) -> None:
    result = train_problem(EXAMPLE, tmp_path / "run", progress=False, polish=30, verify_every=10)
    checks = [h for h in result.history if "check" in h]
    verified = [h for h in checks if h["check"]["verified"]]
    assert result.stopped == "verified" and len(verified) >= 2
    assert result.epochs >= verified[0]["epoch"] + 30
    fastest = min(verified, key=lambda h: h["check"]["seconds"])
    assert result.verification == fastest["check"]
    assert run_instance(result.instance, 20).verdict == "verified"


def test_a_run_directory_of_another_problem_is_refused_and_left_alone(trained: Path, tmp_path: Path) -> None:
    before = {p.name: p.read_bytes() for p in trained.iterdir()}
    other = tmp_path / "other.toml"
    other.write_text(EXAMPLE.read_text().replace("x2 = [-0.25, 0.25]", "x2 = [-0.2, 0.2]"))
    with pytest.raises(ConfigError, match="holds another version of the problem file"):
        train_problem(other, trained, progress=False, resume=True)
    with pytest.raises(RunExistsError):
        train_problem(EXAMPLE, trained, progress=False)
    assert {p.name: p.read_bytes() for p in trained.iterdir()} == before


def test_a_vcas_problem_cannot_be_trained(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot be trained"):
        train_problem(INSTANCES["vcas-middle-19.5"], tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()


def test_repair_changes_a_falsified_controller_little_until_verified(tmp_path: Path) -> None:
    path = ROOT / "examples" / "double-integrator-weak.toml"
    assert run_instance(load_problem(path), 20).verdict == "falsified"
    result = train_problem(path, tmp_path / "run", repair=True, progress=False)
    assert result.stopped == "verified" and result.start == "repair"
    assert 0 < result.closeness["mean"] <= result.closeness["max"] < 0.5
    assert run_instance(result.instance, 20).verdict == "verified"
    weights = [m.weight.shape for m in result.policy.modules() if isinstance(m, nn.Linear)]
    assert weights == [torch.Size([4, 2]), torch.Size([1, 4])]  # the same network, other weights


def test_a_continuous_time_problem_trains_to_verified(tmp_path: Path) -> None:
    result = train_problem("tora-remain", tmp_path / "tora", progress=False, epochs=30, verify_time=60)
    assert result.stopped == "verified"
    assert result.instance.continuous and result.verification["cells"] >= 1
    assert result.start == "imitation" and 0 <= result.imitation_error < 1


def test_an_imitation_that_fails_in_simulation_aggregates_the_states_it_visits(tmp_path: Path) -> None:
    """DAgger rounds: the weak example's controller is falsified, so its imitation's trajectories violate the
    property too; each round adds the states the imitation visits, labelled by the problem's controller."""
    path = ROOT / "examples" / "double-integrator-weak.toml"
    inst = load_problem(path)
    policy = nn.Sequential(nn.Linear(2, 1)).double()
    ref = reference(inst, 16)
    more = aggregate(ref, inst, policy, simulation_starts(inst, 16))
    added = more.states[ref.states.shape[0]:]
    assert added.shape[0] > 0 and torch.equal(more.states[: ref.states.shape[0]], ref.states)
    assert torch.allclose(more.controls[ref.states.shape[0]:], inst.controller(added))
    result = train_problem(path, tmp_path / "run", progress=False, init="imitate", imitation_steps=20,
                           imitation_rounds=2, epochs=1, hidden=[8])
    assert result.start == "imitation" and result.imitation_rounds == 2 and result.seconds > 0
    with pytest.raises(ConfigError, match="imitation_rounds must be an integer >= 0"):
        TrainTable.from_table({"imitation_rounds": -1})


# ------------------------------------------------------------------ the command line
def test_train_export_verify_from_the_command_line(trained: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "cli"
    assert main(["train", "--problem", str(EXAMPLE), "--out", str(out), "--no-progress"]) == 0
    assert "double-integrator: VERIFIED after" in capsys.readouterr().out
    onnx, problem = tmp_path / "di.onnx", tmp_path / "di.toml"
    assert main(["export", str(out), "--onnx", str(onnx), "--problem", str(problem)]) == 0
    text = capsys.readouterr().out
    assert f"wrote {onnx}" in text and f"wrote {problem}" in text
    assert main(["verify", str(problem), "--time-limit", "30"]) == 0
    assert "verified" in capsys.readouterr().out
    inst = load_problem(problem)
    x = Box([2.5, -0.25], [3.0, 0.25], dtype=torch.float64).sample(100)
    from reachopt.io.controller import load_controller

    with torch.no_grad():
        assert torch.allclose(inst.controller(x), load_controller(out, dtype=torch.float64)(x), atol=1e-5)


def test_a_controller_trained_on_cells_is_verified_and_exported_with_their_grid(tmp_path: Path, capsys) -> None:
    """Training on a grid of X_0 (here asked for: [train] partition) verifies from that grid, and the exported
    problem file names it as its [verify] split, so that `reachopt verify` proves it the same way."""
    out = tmp_path / "cells"
    result = train_problem(EXAMPLE, out, progress=False, partition=[2, 1])
    assert result.stopped == "verified" and result.verification["split"] == [2, 1]
    assert result.instance.settings["verify"]["split"] == [2, 1] and result.verification["cells"] >= 2
    onnx, problem = tmp_path / "di.onnx", tmp_path / "di.toml"
    assert main(["export", str(out), "--onnx", str(onnx), "--problem", str(problem)]) == 0
    assert load_problem(problem).settings["verify"]["split"] == [2, 1]
    capsys.readouterr()
    assert main(["verify", str(problem), "--time-limit", "30"]) == 0 and "verified" in capsys.readouterr().out


@pytest.mark.parametrize("argv, says", [
    (["train", "--out", "x"], "needs an experiment NAME or --problem FILE"),
    (["train", "double-integrator", "--problem", "p.toml", "--out", "x"], "needs an experiment NAME or --problem"),
    (["train", "--problem", "p.toml", "--unroll", "2", "--out", "x"], "--unroll applies to experiments"),
    (["train", "double-integrator", "--verify-time", "3", "--out", "x"], "apply to --problem runs"),
    (["export", "x"], "needs --onnx FILE or --nnet FILE"),
])
def test_command_line_errors_are_one_line(argv, says, capsys, tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and says in err
    assert not (tmp_path / "x").exists()


def test_export_of_an_experiment_run_has_no_problem_file(tmp_path: Path, capsys) -> None:
    from reachopt.training.experiments import get_experiment
    from reachopt.training.train import train

    train(get_experiment("double-integrator"), tmp_path / "exp", epochs=2, progress=False)
    assert main(["export", str(tmp_path / "exp"), "--onnx", str(tmp_path / "c.onnx"), "--problem",
                 str(tmp_path / "p.toml")]) == 2
    assert "is not a run of a problem file" in capsys.readouterr().err
    assert not (tmp_path / "c.onnx").exists() and not (tmp_path / "p.toml").exists()
    assert main(["export", str(tmp_path / "exp"), "--onnx", str(tmp_path / "c.onnx")]) == 0

"""Trainer: gradients, repeatability, resume, corrupt checkpoints, early stopping, Ctrl-C, partition."""

import json
import signal

import pytest
import torch

import reachopt.training.train as train_mod
from reachopt.engine import reach
from reachopt.specs import stack_boxes
from reachopt.training.checkpoint import CheckpointError, load_checkpoint
from reachopt.training.experiments import EXPERIMENTS, get_experiment
from reachopt.training.runs import CHECKPOINT, METRICS, load_run
from reachopt.training.train import train


def _quick(**overrides):
    exp = get_experiment("double-integrator").with_overrides(stop_when_certified=False, check_every=2,
                                                            checkpoint_every=3, **overrides)
    return exp


@pytest.mark.parametrize("name", ["double-integrator", "unicycle-reach-avoid", "quadrotor-obstacles",
                                  "unicycle-invariance", "unicycle-invariance-rest", "van-der-pol",
                                  "cruise-control"])
def test_gradients_reach_every_parameter(name):
    exp = EXPERIMENTS[name]
    loop, obj = exp.build_loop(seed=1), exp.build_objective()
    tube = reach(loop, exp.build_initial_set(), min(exp.horizon, 6), method="crown")
    lower, upper = stack_boxes(list(tube))
    if name.startswith("unicycle-invariance"):
        obj.t_inv = 2
    loss, _terms = obj(lower, upper, loop=loop)
    loss.backward()
    for pname, p in loop.controller.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), pname
        assert p.grad.abs().sum() > 0, f"{name}: no gradient reaches {pname}"


def test_same_seed_same_result_and_metrics(tmp_path):
    a = train(_quick(), tmp_path / "a", seed=4, progress=False, epochs=5)
    b = train(_quick(), None, seed=4, progress=False, epochs=5)
    assert [h["loss"] for h in a.history] == [h["loss"] for h in b.history]
    rows = [json.loads(line) for line in (tmp_path / "a" / METRICS).read_text().splitlines()]
    assert [r["epoch"] for r in rows] == list(range(5))
    assert set(rows[0]["terms"]) == {"goal", "goal_overlap", "obstacle_overlap", "vol"}
    assert "satisfied" in rows[1] and "satisfied" not in rows[0]


def test_resume_equals_uninterrupted(tmp_path):
    full = train(_quick(), tmp_path / "full", seed=2, progress=False, epochs=10)
    train(_quick(), tmp_path / "part", seed=2, progress=False, epochs=4)
    resumed = train(_quick(), tmp_path / "part", seed=99, resume=True, progress=False, epochs=10)
    assert resumed.epochs == 10
    for (k, p), q in zip(full.loop.controller.state_dict().items(), resumed.loop.controller.state_dict().values(),
                         strict=True):
        assert torch.equal(p, q), k
    full_rows = (tmp_path / "full" / METRICS).read_text().splitlines()
    part_rows = (tmp_path / "part" / METRICS).read_text().splitlines()
    strip = [{k: v for k, v in json.loads(r).items() if k != "seconds"} for r in full_rows]
    assert strip == [{k: v for k, v in json.loads(r).items() if k != "seconds"} for r in part_rows]
    a, b = load_checkpoint(tmp_path / "full" / CHECKPOINT), load_checkpoint(tmp_path / "part" / CHECKPOINT)
    assert a["epoch"] == b["epoch"] == 10 and a["seed"] == b["seed"] == 2


def test_refuses_to_replace_an_existing_run(tmp_path):
    from reachopt.errors import RunExistsError

    train(_quick(), tmp_path / "r", progress=False, epochs=2)
    before = (tmp_path / "r" / "checkpoint.pt").read_bytes()
    with pytest.raises(RunExistsError, match="resume"):
        train(_quick(), tmp_path / "r", progress=False, epochs=2)
    assert (tmp_path / "r" / "checkpoint.pt").read_bytes() == before
    train(_quick(), tmp_path / "r", progress=False, epochs=2, overwrite=True)


def test_corrupt_or_missing_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint"):
        train(_quick(), tmp_path / "none", resume=True, progress=False)
    run = tmp_path / "run"
    train(_quick(), run, progress=False, epochs=2)
    data = (run / CHECKPOINT).read_bytes()
    (run / CHECKPOINT).write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        train(_quick(), run, resume=True, progress=False)
    (run / CHECKPOINT).write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="corrupt"):
        load_run(run)


def test_early_stopping_with_patience(tmp_path):
    result = train(_quick(patience=3, min_delta=1e12), None, progress=False, epochs=50)
    assert result.stopped == "early-stopped" and result.epochs == 4


def test_step_schedule_and_clipping():
    exp = _quick(lr_milestones=(2, 4), lr_factors=(0.5, 0.1), grad_clip=0.5)
    result = train(exp, None, progress=False, epochs=5)
    lr = exp.train.lr
    assert [h["lr"] for h in result.history] == pytest.approx([lr, lr, lr / 2, lr / 2, lr / 10])


def test_ctrl_c_saves_and_resumes(tmp_path, monkeypatch):
    calls = {"n": 0}

    def interrupting_reach(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            signal.raise_signal(signal.SIGINT)
        return reach(*args, **kwargs)

    monkeypatch.setattr(train_mod, "reach", interrupting_reach)
    result = train(_quick(), tmp_path / "run", progress=False, epochs=8)
    assert result.stopped == "interrupted" and result.epochs == 3
    assert load_checkpoint(tmp_path / "run" / CHECKPOINT)["epoch"] == 3
    monkeypatch.setattr(train_mod, "reach", reach)
    resumed = train(_quick(), tmp_path / "run", resume=True, progress=False, epochs=8)
    assert resumed.epochs == 8 and resumed.stopped == "completed"


def test_partition_trains_cells_together():
    result = train(_quick(partition=2), None, progress=False, epochs=3)
    assert all(torch.isfinite(torch.tensor(h["loss"])) for h in result.history)
    assert result.history[-1]["loss"] < result.history[0]["loss"]


def test_fine_tuning_starts_from_another_run(tmp_path):
    import dataclasses

    from reachopt.training.checkpoint import policy_hash

    train(_quick(), tmp_path / "plain", seed=1, progress=False, epochs=3)
    src = load_checkpoint(tmp_path / "plain" / CHECKPOINT)
    base = _quick()
    tuned = dataclasses.replace(base, name="di-rest", init_from=base.name,
                                policy={**base.policy, "output_deadzone": 0.05})
    with pytest.raises(ValueError, match="init-from"):
        train(tuned, None, progress=False, epochs=1)
    res = train(tuned, tmp_path / "tuned", progress=False, epochs=1, init_from=tmp_path / "plain")
    config = json.loads((tmp_path / "tuned" / "config.json").read_text())
    assert config["init_from"]["policy_sha256"] == policy_hash(src["policy"]) and config["init_from"]["epoch"] == 3
    first = res.history[0]["loss"]
    # epoch 0 of the fine-tuning evaluates the source policy with the dead zone appended
    from reachopt.policies.layers import Deadzone

    loop = tuned.build_loop()
    state = loop.controller.state_dict()
    state.update(src["policy"])
    loop.controller.load_state_dict(state)
    assert isinstance(loop.controller[-1], Deadzone)
    tube = reach(loop, tuned.build_initial_set(), tuned.horizon, method="crown")
    lo, up = stack_boxes(list(tube))
    assert first == pytest.approx(float(tuned.build_objective()(lo, up)[0].detach()), rel=1e-5)
    wrong = dataclasses.replace(tuned, policy={**base.policy, "hidden": [3]})
    with pytest.raises(ValueError, match="does not fit"):
        train(wrong, None, progress=False, epochs=1, init_from=tmp_path / "plain")
    other = dataclasses.replace(tuned, init_from="unicycle-reach-avoid")
    with pytest.raises(ValueError, match="holds a 'double-integrator' run"):
        train(other, None, progress=False, epochs=1, init_from=tmp_path / "plain")

"""Training through unrolled bounds: the ``unroll`` setting reaches the trainer's tube and round-trips."""

from __future__ import annotations

import pytest
import torch

import reachopt.training.train as train_mod
from reachopt.training.experiments import Experiment, get_experiment
from reachopt.training.train import train


def test_unroll_setting_reaches_the_tube_and_round_trips(monkeypatch, tmp_path):
    seen = []
    original = train_mod.reach

    def spy(*args, **kwargs):
        seen.append((kwargs.get("unroll"), kwargs.get("compile")))
        return original(*args, **kwargs)

    monkeypatch.setattr(train_mod, "reach", spy)
    exp = get_experiment("double-integrator").with_overrides(unroll=3, epochs=3, check_every=0,
                                                            stop_when_certified=False)
    assert exp.train.use_compile() is False
    res = train(exp, tmp_path / "run", progress=False)
    assert res.epochs == 3 and seen == [(3, False)] * 3
    assert all(torch.isfinite(torch.tensor(h["loss"])) for h in res.history)
    back = Experiment.from_dict(exp.to_dict())
    assert back.train.unroll == 3


def test_unrolled_training_differs_from_one_step_training():
    exp = get_experiment("double-integrator").with_overrides(epochs=2, check_every=0, stop_when_certified=False)
    a = train(exp, None, progress=False)
    b = train(exp.with_overrides(unroll=4), None, progress=False)
    assert a.history[0]["loss"] != pytest.approx(b.history[0]["loss"], rel=1e-9)  # tighter boxes, other loss


def test_cli_unroll_flag_reaches_the_run(tmp_path):
    """``reachopt train --unroll K`` trains through K-step unrolled bounds and records the setting."""
    import json

    from reachopt.cli import main

    out = tmp_path / "run"
    assert main(["train", "double-integrator", "--out", str(out), "--epochs", "2", "--unroll", "2",
                 "--no-progress"]) == 0
    assert json.loads((out / "config.json").read_text())["experiment"]["train"]["unroll"] == 2

"""The loss-term contract: every registered term is accepted by the settings, computed by the objective, logged in
the metrics and listed in the docs; and a new term is one declaration plus one registration call."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from reachopt.engine import reach
from reachopt.specs import Goal, Invariance, Obstacle, stack_boxes
from reachopt.training import losses
from reachopt.training.experiments import Experiment, TrainSettings, get_experiment
from reachopt.training.runs import METRICS
from reachopt.training.train import train

METHOD_PAGE = Path(__file__).resolve().parent.parent / "docs" / "concepts" / "method.md"


def _every_term_experiment() -> Experiment:
    """A tiny unicycle run where every registered term can be computed: an invariance spec with a goal and a ball
    obstacle, a policy with a dead zone (rest, cert), velocity coordinates (vel)."""
    xy = [0, 1]
    spec = Invariance(2, 4, Goal.box([1.0, 0.0], 0.5, xy), [Obstacle.ball([0.5, 1.5], 0.3, xy)])
    return Experiment(
        name="every-loss-term", description="test", system="unicycle",
        system_kwargs={"dt": 0.1, "v_limits": [-7.0, 7.0], "w_limits": [-math.pi, math.pi]},
        policy={"kind": "mlp", "hidden": [8], "activation": "relu", "init": "glorot", "output_deadzone": [1.0, 0.05]},
        initial_set=([0.0, 0.0, 0.0], [0.2, 0.2, 0.1]), spec=spec.to_dict(),
        loss={"weights": {name: 1.0 for name in losses.TERMS}, "vel_dims": [2], "cert_partition": [2, 2, 1]},
        train=TrainSettings(epochs=1, check_every=0, compile=False))


def test_every_registered_term_is_accepted_computed_logged_and_listed(tmp_path):
    exp = _every_term_experiment()  # the settings accept every term (Experiment checks its loss config)
    assert Experiment.from_dict(json.loads(json.dumps(exp.to_dict()))).loss == exp.loss
    result = train(exp, tmp_path, progress=False)
    logged = json.loads((tmp_path / METRICS).read_text().splitlines()[0])["terms"]
    assert list(logged) == list(losses.TERMS), "the metrics log every weighted term, in registry order"
    assert all(math.isfinite(v) for v in logged.values()), logged
    assert result.history[0]["loss"] == pytest.approx(sum(logged.values()), rel=1e-6)  # all weights 1
    page = METHOD_PAGE.read_text()
    table = page.split("<!-- loss-terms", 1)[1].split("-->", 1)[1].split("<!-- /loss-terms -->", 1)[0]
    assert table.strip() == losses.terms_table().strip(), (
        "docs/concepts/method.md's loss-term table is out of date: paste reachopt.training.losses.terms_table()")
    for name in losses.TERMS:
        assert f"\n| {name} |" in table


def test_every_option_key_is_accepted_and_typos_name_the_closest_key():
    spec = Invariance(1, 2, Goal.box([0.0, 0.0], 1.0, [0, 1]))
    options = {k: v for t in losses.TERMS.values() for k, v in t.options.items()}
    obj = losses.Objective.from_config({"weights": {"goal": 1.0}, **options}, spec)
    assert obj.options == options and obj.t_inv is None
    with pytest.raises(losses.UnknownLossTermError, match="unknown loss term 'obs_proxx'; did you mean 'obs_prox'"):
        losses.check_loss_config({"weights": {"obs_proxx": 1.0}})
    with pytest.raises(losses.UnknownLossTermError, match="unknown loss option 'prox_margn'; did you mean "
                                                          "'prox_margin'"):
        Experiment(**{**get_experiment("quadrotor-obstacles").__dict__, "loss": {"weights": {}, "prox_margn": 1.0}})
    with pytest.raises(ValueError, match="'prox_margin' must be a number"):
        losses.check_loss_config({"prox_margin": "wide"})
    with pytest.raises(ValueError, match="weight of loss term 'vol' must be a number"):
        losses.check_loss_config({"weights": {"vol": None}})


def _spread(tube: losses.TermInput) -> torch.Tensor:
    lower, upper = tube.steps
    return tube.option("spread_scale") * (upper - lower).sum()


@pytest.fixture
def spread_term():
    """A new term (the sum of all box widths), registered for one test and removed afterwards."""
    term = losses.register_term(losses.LossTerm(
        "spread", _spread, "`s sum_i (ub_i - lb_i)`, `s` = `spread_scale`", "a test term", {"spread_scale": 1.0}))
    yield term
    losses.unregister_term("spread")
    assert "spread" not in losses.TERMS


def test_a_new_term_is_one_declaration(spread_term, tmp_path):
    base = get_experiment("double-integrator")
    exp = Experiment(**{**base.__dict__, "loss": {**base.loss, "weights": {**base.loss["weights"], "spread": 0.5},
                                                  "spread_scale": 2.0}})
    res = train(exp.with_overrides(check_every=0, stop_when_certified=False), tmp_path, seed=3, progress=False,
                epochs=2)
    rows = [json.loads(line) for line in (tmp_path / METRICS).read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [0, 1] and all("spread" in r["terms"] for r in rows)
    loop = exp.build_loop(seed=3)  # epoch 0 scores the initial policy: recompute its term by hand
    lower, upper = stack_boxes(list(reach(loop, exp.build_initial_set(), exp.horizon, method="crown")))
    assert rows[0]["terms"]["spread"] == pytest.approx(2.0 * float((upper[1:] - lower[1:]).sum().detach()), rel=1e-5)
    weights = exp.loss["weights"]
    assert res.history[0]["loss"] == pytest.approx(sum(weights[k] * v for k, v in rows[0]["terms"].items()), rel=1e-6)
    assert "| spread | `s sum_i (ub_i - lb_i)`" in losses.terms_table()
    with pytest.raises(ValueError, match="taken"):
        losses.register_term(spread_term)
    with pytest.raises(ValueError, match="defaults to 3"):
        losses.register_term(losses.LossTerm("spread2", _spread, "", "", {"spread_scale": 3.0}))


def test_a_default_weight_applies_unless_the_config_sets_one():
    spec = Invariance(1, 2, Goal.box([0.0, 0.0], 1.0, [0, 1]))
    losses.register_term(losses.LossTerm("wide", _spread, "", "", {"spread_scale": 1.0}, weight=0.25))
    try:
        lower, upper = torch.zeros(3, 2), torch.ones(3, 2)
        loss, terms = losses.Objective.from_config({"weights": {"goal": 1.0}}, spec)(lower, upper)
        assert list(terms) == ["goal", "wide"] and terms["wide"] == 4.0
        assert float(loss) == pytest.approx(terms["goal"] + 0.25 * 4.0)
        assert "wide" not in losses.Objective.from_config({"weights": {"wide": 0.0}}, spec)(lower, upper)[1]
    finally:
        losses.unregister_term("wide")

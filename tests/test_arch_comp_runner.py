"""The ARCH-COMP runner, quick subset: a few shipped instances, user problem files, the JSON contract.

The whole suite runs in ``tests/test_arch_comp_suite.py`` (``pytest -m slow``) and ``benchmarks/arch_comp.py``.
"""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import numpy as np
import torch
from arch_comp_helpers import assert_contained, assert_counterexample

from reachopt.cli.main import main
from reachopt.sets import Box
from reachopt.workflows.arch_comp import INSTANCES, instance, load_problem, run_instance
from reachopt.workflows.arch_comp.vcas import ADVISORIES

CONTRACT = {"instance", "verdict", "seconds", "period", "boxes", "enclosures", "cells", "settings", "versions"}


def test_every_contract_name_is_shipped_and_loads() -> None:
    names = {"acc", "airplane", "attitude-control", "cartpole", "docking", "double-pendulum-less-robust",
             "double-pendulum-more-robust", "nav-standard", "nav-robust", "quad", "single-pendulum", "tora-remain",
             "tora-reach-tanh", "tora-reach-sigmoid", "unicycle"}
    names |= {f"vcas-{m}-{v}" for m in ("middle", "worst") for v in ("19.5", "22.5", "25.5", "28.5")}
    assert set(INSTANCES) == names
    assert INSTANCES["vcas_middle_19.5"] == INSTANCES["vcas-middle-19.5"]
    for name in ("acc", "unicycle", "vcas-worst-28.5"):
        inst = instance(name)
        assert inst.initial.dim == {"acc": 6, "unicycle": 5}.get(name, 3)


def test_vcas_middle_19_5_is_verified_and_its_boxes_contain_the_trajectories() -> None:
    out = run_instance(instance("vcas-middle-19.5"), time_limit=60)
    assert out.verdict == "verified"
    assert assert_contained(out, starts=300) > 0
    tube = out.verification.cells[0][1]
    assert tube.info["advisories"][1] == ["CL1500"]
    assert {a for step in tube.info["advisories"] for a in step} <= set(ADVISORIES)
    # every state of every step is above the NMAC zone, below |h| = 100
    assert all(float(hi[:, 0].max()) < -100 for _, hi in tube.boxes)


def test_vcas_worst_22_5_is_falsified_by_a_confirmed_trajectory() -> None:
    out = run_instance(instance("vcas-worst-22.5"), time_limit=60)
    assert out.verdict == "falsified"
    h = out.counterexample.samples[:, 0]
    assert bool((h.abs() <= 100).any())
    assert assert_counterexample(out) < 0


def test_double_pendulum_more_robust_is_falsified_and_scipy_agrees() -> None:
    out = run_instance(instance("double-pendulum-more-robust"), time_limit=60)
    assert out.verdict == "falsified"
    cex = out.counterexample
    assert len(cex.margins) == 2 and all(m < -1e-6 for m in cex.margins)
    assert assert_counterexample(out) < -1e-3


def test_continuous_time_instances_are_verified_and_contain_scipy_trajectories() -> None:
    # published V; validated integration (single pendulum: iterated bounds and splitting; TORA with the tanh
    # controller: bounds unrolled over 5 periods, one Taylor substep of 0.5 s)
    for name in ("single-pendulum", "tora-reach-tanh"):
        out = run_instance(instance(name), time_limit=60)
        assert out.verdict == "verified", (name, out.reason)
        assert out.verification.complete and assert_contained(out, starts=40) > 0


# ----------------------------------------------------------------------- user problem files
NNET_LINEAR = """\
// a 2-2-1 ReLU net computing u = k1 x1 + k2 x2 exactly: relu(k.x) - relu(-k.x)
2,2,1,2,
2,2,1,
0,
-1e9,-1e9,
1e9,1e9,
0,0,0,
1,1,1,
{k1},{k2},
{mk1},{mk2},
0,
0,
1,-1,
0,
"""


def _problem(tmp_path: Path, prop: str, extra: str = "", k=(-0.5, -1.0)) -> Path:
    (tmp_path / "lin.nnet").write_text(NNET_LINEAR.format(k1=k[0], k2=k[1], mk1=-k[0], mk2=-k[1]))
    body = """\
        name = "di"
        [plant]
        preset = "double-integrator"
        [controller]
        file = "lin.nnet"
        [initial]
        x1 = [0.5, 1.0]
        x2 = [-0.2, 0.2]
        [time]
        period = 1
        steps = 8
    """
    path = tmp_path / "di.toml"
    path.write_text(textwrap.dedent(body) + textwrap.dedent(prop) + textwrap.dedent(extra))
    return path


def test_a_users_discrete_problem_is_verified_by_splitting_and_sound(tmp_path: Path) -> None:
    """One box over X_0 cannot show the property (re-boxing a rotating map inflates the sets); cells can."""
    path = _problem(tmp_path, """
        [[property]]
        kind = "inside"
        box = { x1 = [-1.2, 1.2], x2 = [-1.2, 1.2] }
        at = "all"
    """)
    inst = load_problem(path)
    assert not inst.prop.check(inst.reach_cell(inst.initial).boxes, None, inst.period, False).satisfied
    out = run_instance(inst, time_limit=60)
    assert out.verdict == "verified" and len(out.verification.cells) > 1
    assert all(chk.satisfied for _, _, chk in out.verification.cells)
    assert assert_contained(out) > 0


def test_a_users_failing_problem_is_falsified_with_a_counterexample(tmp_path: Path) -> None:
    path = _problem(tmp_path, """
        [[property]]
        kind = "inside"
        box = { x1 = [0.6, 1.5] }
        at = "final"
    """)
    out = run_instance(load_problem(path), time_limit=60)
    assert out.verdict == "falsified"
    assert assert_counterexample(out) < 0
    starts = load_problem(path).candidate_starts(float("inf"))  # the CasADi/IPOPT worst-case search
    assert starts is not None and bool(Box([0.5, -0.2], [1.0, 0.2], dtype=torch.float64).contains(starts).all())


def test_split_grid_from_the_problem_file_and_the_json_contract(tmp_path: Path) -> None:
    path = _problem(tmp_path, """
        [[property]]
        kind = "avoid"
        box = { x1 = [2, 3] }
        at = "all"
    """, extra="""
        [verify]
        split = [2, 3]
    """)
    out_json = tmp_path / "out.json"
    assert main(["verify", str(path), "--json", str(out_json), "--plot", str(tmp_path / "out.png")]) == 0
    data = json.loads(out_json.read_text())
    assert CONTRACT <= set(data) and data["verdict"] == "verified" and len(data["cells"]) == 6
    assert len(data["boxes"]) == 9 and data["enclosures"] == []  # discrete time: no between-sample sets
    lo, hi = np.array(data["boxes"][0])
    np.testing.assert_allclose([lo, hi], [[0.5, -0.2], [1.0, 0.2]])
    # the proof: one entry per cell, its box, 9 sample-time boxes, no enclosures (tests/test_cell_sets_proof.py)
    assert [e["x0"] for e in data["cell_sets"]] == data["cells"] and data["partial_sets"] == []
    assert all(set(e) == {"x0", "boxes", "enclosures"} and len(e["boxes"]) == 9 and e["enclosures"] == []
               for e in data["cell_sets"])
    assert all(b[1][0] < 2 for e in data["cell_sets"] for b in e["boxes"])  # avoid x1 in [2, 3], cell by cell
    assert (tmp_path / "out.png").stat().st_size > 1000


# ------------------------------------------------------------ the continuous-time contract, validated integration
RHS = """\
import torch

def rhs(x, u):
    return torch.stack([x[:, 1], -x[:, 0] + 0.01 * u[:, 0]], dim=1)  # a harmonic oscillator, nudged by u
"""


def _continuous_problem(tmp_path: Path, bound: float, verify: str = "") -> Path:
    """The oscillator from a box around (1, 0) for 3 s (half a turn): it must stay in [-bound, bound]^2. Boxes of
    iterated one-step bounds grow by |cos h| + |sin h| per period (the wrapping effect), so one cell fails where
    smaller cells, or bounds unrolled over the horizon, succeed."""
    (tmp_path / "oscillator_mod.py").write_text(RHS)
    net = nn_constant(tmp_path / "one.nnet")
    (tmp_path / "ct.toml").write_text(textwrap.dedent(f"""\
        name = "ct"
        [plant]
        rhs = "oscillator_mod:rhs"
        state_dim = 2
        control_dim = 1
        [controller]
        file = "{net.name}"
        input = ["x1"]
        [initial]
        x1 = [0.9, 1.1]
        x2 = [-0.1, 0.1]
        [time]
        period = 0.5
        steps = 6
        [[property]]
        kind = "inside"
        box = {{ x1 = [-{bound}, {bound}], x2 = [-{bound}, {bound}] }}
        at = "all"
    """) + textwrap.dedent(verify))
    return tmp_path / "ct.toml"


def nn_constant(path: Path) -> Path:
    """A 1-1-1 .nnet whose output is 1 for every input (zero weights, bias 1)."""
    path.write_text("1,1,1,1,\n1,1,\n0,\n0,\n0,\n0,0,\n1,1,\n0,\n1,\n")
    return path


def test_continuous_time_contract_enclosures_and_splitting(tmp_path: Path) -> None:
    out = run_instance(load_problem(_continuous_problem(tmp_path, 1.5)), time_limit=60)
    assert out.verdict == "verified" and len(out.verification.cells) > 1  # one cell's boxes grow past 1.5: split
    assert assert_contained(out) > 0
    data = out.to_json()
    assert len(data["boxes"]) == 7 and len(data["enclosures"]) == 6
    assert max(abs(v) for side in data["enclosures"][-1] for v in side) <= 1.5
    assert len(data["cell_sets"]) == len(out.verification.cells) > 1
    assert all(len(e["boxes"]) == 7 and len(e["enclosures"]) == 6 for e in data["cell_sets"])
    assert max(abs(v) for e in data["cell_sets"] for b in e["enclosures"] for side in b for v in side) <= 1.5
    # unrolled over the horizon, the bounds keep the rotation: one cell is enough
    one = run_instance(load_problem(_continuous_problem(tmp_path, 1.5, "[verify]\nunroll = 6\n")), time_limit=60)
    assert one.verdict == "verified" and len(one.verification.cells) == 1
    assert assert_contained(one) > 0
    # the top of X_0 reaches |x| = 1.105: a bound of 1.05 is violated, and scipy confirms it
    bad = run_instance(load_problem(_continuous_problem(tmp_path, 1.05)), time_limit=60)
    assert bad.verdict == "falsified" and bad.counterexample.margins[0] < -0.04
    assert assert_counterexample(bad) < 0


def test_cli_list_and_an_unknown_verdict_exit_0(tmp_path: Path, capsys) -> None:
    assert main(["arch-comp", "list"]) == 0
    listed = [line.split()[0] for line in capsys.readouterr().out.splitlines()]
    assert listed == list(INSTANCES)
    out_json = tmp_path / "sp.json"
    assert main(["arch-comp", "run", "single_pendulum", "--time-limit", "2", "--json", str(out_json)]) == 0
    data = json.loads(out_json.read_text())
    assert data["instance"] == "single-pendulum" and data["verdict"] in ("unknown", "verified")
    assert CONTRACT <= set(data) and data["cells"] and (data["verdict"] == "verified" or data["reason"])
    assert capsys.readouterr().out.startswith("single-pendulum: ")


def test_a_cell_counts_if_every_piece_of_its_sets_satisfies_the_property() -> None:
    """Two pieces on either side of an avoided box pass piece by piece although the box around them does not: the
    cell passes, and ``cell_sets`` writes the pieces that prove it; a piece inside the avoided box fails."""
    from reachopt.specs.temporal import PropertyCheck, TemporalProperty
    from reachopt.workflows.arch_comp.batch import StepChecks
    from reachopt.workflows.arch_comp.instance import CellTube
    from reachopt.workflows.arch_comp.verify import _on_written_sets

    prop = TemporalProperty.from_config([{"kind": "avoid", "box": {"x1": [1.5, 1.6]}, "at": "all",
                                          "continuous": False}], 1, 1.0)
    start = (torch.tensor([[0.0]], dtype=torch.float64), torch.tensor([[1.0]], dtype=torch.float64))
    pieces = (torch.tensor([[0.0], [2.0]], dtype=torch.float64), torch.tensor([[1.0], [3.0]], dtype=torch.float64))
    bad = (torch.tensor([[0.0], [1.55]], dtype=torch.float64), torch.tensor([[1.0], [3.0]], dtype=torch.float64))
    split, crossing = CellTube([start, pieces], None), CellTube([start, bad], None)
    assert prop.check(split.boxes, None, 1.0, False).satisfied  # piece by piece
    checks = StepChecks(prop, 1.0, 1, False)
    failures = checks.piece_failures([split, crossing])
    assert failures[0] is None and failures[1]["k"] == 1 and failures[1]["margin"] < 0
    ok = PropertyCheck(True, 0.5, [])
    kept, (tube, chk) = _on_written_sets(checks, [(split, ok), (crossing, ok)])
    assert kept == (split, ok) and tube is None and not chk.satisfied

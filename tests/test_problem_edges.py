"""Problem-file edges of ``reachopt verify``: each bad file is one line naming the file, the key and the fix (exit 2)
before any analysis runs, and a falsified verdict's JSON says which reachable sets were computed."""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import pytest

from reachopt.cli.main import main
from reachopt.errors import ConfigError
from reachopt.workflows.arch_comp import load_problem

PLANTS = """\
import torch

def rhs(x, u):
    return torch.stack([x[:, 1], -x[:, 0] + 0.01 * u[:, 0]], dim=1)

def rhs_erf(x, u):
    return torch.stack([x[:, 1], -torch.erf(x[:, 0]) + 0.01 * u[:, 0]], dim=1)

def rhs_kink(x, u):
    return torch.stack([x[:, 1], -torch.abs(x[:, 0]) + 0.01 * u[:, 0]], dim=1)

def rhs_reads_x3(x, u):
    return torch.stack([x[:, 1], -x[:, 2]], dim=1)

def step(x, u):
    return x + 0.0 * u

def step_erf(x, u):
    return x - 0.1 * torch.erf(x) + 0.0 * u
"""


def _write(tmp_path: Path, plant: str, tables: str = "", time: str = "period = 0.5\nsteps = 4",
           initial: str = "x1 = [0.9, 1.1]\nx2 = [-0.1, 0.1]",
           prop: str = 'kind = "inside"\nbox = { x1 = [-1.5, 1.5] }\nat = "all"') -> Path:
    """``my.toml``: an oscillator (or the map of ``plant``) under a constant controller (a 1-1-1 ``.nnet``)."""
    (tmp_path / "edge_plants.py").write_text(PLANTS)
    (tmp_path / "one.nnet").write_text("1,1,1,1,\n1,1,\n0,\n0,\n0,\n0,0,\n1,1,\n0,\n1,\n")
    body = (f'name = "edge"\n[plant]\n{plant}\n[controller]\nfile = "one.nnet"\ninput = ["x1"]\n'
            f"[initial]\n{initial}\n[time]\n{time}\n[[property]]\n{prop}\n{tables}")
    path = tmp_path / "my.toml"
    path.write_text(textwrap.dedent(body))
    return path


OSCILLATOR = 'rhs = "edge_plants:rhs"\nstate_dim = 2\ncontrol_dim = 1'


def _error(capsys: pytest.CaptureFixture[str], path: Path, *extra: str) -> str:
    """Run ``reachopt verify path``: exit 2 and one line ``reachopt: error: my.toml: ...``; the line."""
    assert main(["verify", str(path), "--time-limit", "30", *extra]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.count("\n") == 1, captured.err
    assert captured.err.startswith(f"reachopt: error: {path.name}: ")
    return captured.err.strip()


# ------------------------------------------------------------------ 1. state_dim that does not match the equations
@pytest.mark.parametrize("plant, initial, says", [
    ('rhs = "edge_plants:rhs"\nstate_dim = 3\ncontrol_dim = 1', "x1 = 1\nx2 = 0\nx3 = 0",
     "[plant] rhs(x, u) returns [1, 2] for x of shape [1, 3] (state_dim = 3, control_dim = 1), not [1, 3]: make "
     "state_dim the number of state equations the plant returns"),
    ('rhs = "edge_plants:rhs_reads_x3"\nstate_dim = 2\ncontrol_dim = 1', "x1 = 1\nx2 = 0",
     "[plant] rhs(x, u) failed on x of shape [1, 2] and u of shape [1, 1] (state_dim = 2, control_dim = 1): "
     "IndexError: index 2 is out of bounds for dimension 1 with size 2; make state_dim and control_dim match the "
     "plant's equations"),
])
def test_a_state_dim_that_does_not_match_the_plant_is_one_line(tmp_path: Path, capsys, plant: str, initial: str,
                                                                 says: str) -> None:
    path = _write(tmp_path, plant, initial=initial, prop='kind = "inside"\nbox = { x1 = [-2, 2] }')
    assert _error(capsys, path, "--json", str(tmp_path / "never.json")) == f"reachopt: error: my.toml: {says}"
    assert not (tmp_path / "never.json").exists()


def test_a_control_dim_that_does_not_match_the_map_is_one_line(tmp_path: Path, capsys) -> None:
    """A 1-input, 2-output network drives ``x + 0 u``: with ``u`` of width 2 the map returns two coordinates."""
    (tmp_path / "wide.nnet").write_text("1,1,2,2,\n1,2,\n0,\n0,\n0,\n0,0,\n1,1,\n0,\n0,\n1,\n1,\n")
    path = _write(tmp_path, 'step = "edge_plants:step"\nstate_dim = 1\ncontrol_dim = 2', initial="x1 = 1",
                  prop='kind = "inside"\nbox = { x1 = [-2, 2] }')
    path.write_text(path.read_text().replace('file = "one.nnet"', 'file = "wide.nnet"'))
    assert "[plant] step(x, u) returns [1, 2] for x of shape [1, 1] (state_dim = 1, control_dim = 2)" in _error(
        capsys, path)


# ------------------------------------------------------------------ 2. unknown keys, in every table
@pytest.mark.parametrize("edit, says", [
    (("steps = 4", "steps = 4\nstpes = 5"), "unknown key [time] 'stpes'; did you mean 'steps'"),
    (('name = "edge"', 'nmae = "edge"'), "unknown key (top level) 'nmae'; did you mean 'name'"),
    (("state_dim = 2", "state_dims = 2\nstate_dim = 2"), "unknown key [plant] 'state_dims'; did you mean 'state_dim'"),
    (('input = ["x1"]', 'inputs = ["x1"]'), "unknown key [controller] 'inputs'; did you mean 'input'"),
    (('at = "all"', 'at = "all"\ncontinous = true'),
     "unknown key [[property]] 1 'continous'; did you mean 'continuous'"),
    (("", "[verify]\nmax_cell = 8"), "unknown key [verify] 'max_cell'; did you mean 'max_cells'"),
    (("", "[verify]\nintegration = { ordr = 4 }"), "unknown key [verify.integration] 'ordr'; did you mean 'order'"),
    (("", "[verify]\noptions = { compile = false, fsat = true }"), "unknown key [verify.options] 'fsat'"),
    (("", "[falsify]\nsample = 10"), "unknown key [falsify] 'sample'; did you mean 'samples'"),
    (("", '[plot]\nprojection = [["x1", "x2"]]'), "unknown key [plot] 'projection'; did you mean 'projections'"),
])
def test_an_unknown_key_in_any_table_names_the_closest_key(tmp_path: Path, capsys, edit: tuple[str, str],
                                                           says: str) -> None:
    path = _write(tmp_path, OSCILLATOR)
    text = path.read_text()
    old, new = edit
    path.write_text(text + new + "\n" if not old else text.replace(old, new, 1))
    assert _error(capsys, path).startswith(f"reachopt: error: my.toml: {says}")


def test_an_unknown_vcas_key_names_the_closest_key(tmp_path: Path, capsys) -> None:
    path = tmp_path / "my.toml"
    path.write_text('type = "vcas"\n[vcas]\nnetworks = []\nacceleraton = "worst"\n[time]\nperiod = 1\nsteps = 3\n')
    assert _error(capsys, path).startswith("reachopt: error: my.toml: unknown key [vcas] 'acceleraton'; did you "
                                           "mean 'acceleration'?")


# ------------------------------------------------------------------ 3. operations sound reachability cannot bound
def test_an_operation_without_a_taylor_rule_is_refused_before_falsification(tmp_path: Path, capsys,
                                                                            monkeypatch) -> None:
    from reachopt.workflows.arch_comp import falsify

    def never(*_a, **_k):
        raise AssertionError("falsification ran")

    monkeypatch.setattr(falsify, "screen_starts", never)
    line = _error(capsys, _write(tmp_path, OSCILLATOR.replace("edge_plants:rhs", "edge_plants:rhs_erf")))
    assert "torch.erf" in line and "no Taylor-series rule" in line and "rhs_erf" in line
    assert "it has rules for affine maps, " in line and "sin" in line and "of the held control only" in line


def test_a_kink_of_the_state_and_a_discrete_map_without_a_primitive_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="abs acts on a quantity that changes within a control period"):
        load_problem(_write(tmp_path, OSCILLATOR.replace("edge_plants:rhs", "edge_plants:rhs_kink")))
    with pytest.raises(ConfigError, match=r"cannot capture the closed loop.*torch\.erf"):
        load_problem(_write(tmp_path, 'step = "edge_plants:step_erf"\nstate_dim = 1\ncontrol_dim = 1',
                            initial="x1 = [0, 1]", prop='kind = "inside"\nbox = { x1 = [-2, 2] }'))


def test_a_supported_problem_loads_with_its_loop_captured_once(tmp_path: Path) -> None:
    inst = load_problem(_write(tmp_path, 'step = "edge_plants:step"\nstate_dim = 1\ncontrol_dim = 1',
                               initial="x1 = [0, 1]", prop='kind = "inside"\nbox = { x1 = [-2, 2] }'))
    assert inst.loop._graph is not None  # captured at load time; the reach computations reuse it
    assert inst.loop.graph is inst.loop._graph


# ------------------------------------------------------------------ 4. the sets of a falsified verdict
HOLE = ('kind = "avoid"\nbox = { x1 = [0.3, 0.35] }\nat = "final"')
"""Start states in ``[0.3, 0.35]`` violate the property (the map holds the state); corners and centre do not."""


def _falsified(tmp_path: Path, tables: str) -> dict:
    path = _write(tmp_path, 'step = "edge_plants:step"\nstate_dim = 1\ncontrol_dim = 1', tables,
                  time="period = 1\nsteps = 2", initial="x1 = [0, 1]", prop=HOLE)
    out = tmp_path / "out.json"
    assert main(["verify", str(path), "--json", str(out), "--time-limit", "60"]) == 0
    data = json.loads(out.read_text())
    assert data["verdict"] == "falsified" and 0.3 <= data["counterexample"]["x0"][0] <= 0.35
    return data


def test_falsified_by_the_quick_search_says_no_set_was_computed(tmp_path: Path) -> None:
    data = _falsified(tmp_path, "")
    assert data["boxes"] == [] and data["enclosures"] == [] and data["partial_sets"] == [] and data["cells"] == []
    assert data["sets_reason"].startswith("no reachable set was computed: the quick falsification")


def test_falsified_after_verification_keeps_the_sets_of_the_cells_it_bounded(tmp_path: Path) -> None:
    """No sample but corners and centre: the quick search misses the hole, splitting bounds the cells away from it,
    and the intensive search finds it."""
    data = _falsified(tmp_path, "[verify]\nmax_cells = 8\n[falsify]\nsamples = 0\n")
    assert data["boxes"] == [] and data["partial_sets"], data["sets_reason"]
    assert "partial_sets holds the sound sets of" in data["sets_reason"]
    x0 = data["counterexample"]["x0"][0]
    for entry in data["partial_sets"]:
        (lo,), (hi,) = entry["cell"]
        assert entry["cell"] in data["cells"] and not lo <= x0 <= hi  # a bounded cell passed: no violation in it
        assert len(entry["boxes"]) == 3 and entry["enclosures"] == []
        for (b_lo,), (b_hi,) in entry["boxes"]:  # the map holds the state: every box contains the cell
            assert b_lo <= lo and hi <= b_hi and (b_hi < 0.3 or b_lo > 0.35)

"""Exporting controllers (ONNX, ``.nnet``) and problem files: the exported network alone is the controller.

Each exported file is read back by onnxruntime and by reachopt's own readers and compared with the torch module,
on states where the output clamp and dead zone are active too; unfoldable modules fail in one line and write
nothing; the TOML writer round-trips every problem file; a written problem file loads and agrees with its source.
"""

from __future__ import annotations

import math
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from reachopt.errors import ConfigError, ReachoptError, UnsupportedOperationError
from reachopt.io.layers import sequential_from_layers
from reachopt.io.nnet import load_nnet
from reachopt.io.onnx import load_onnx
from reachopt.io.onnx_export import export_nnet, export_onnx, fold_controller
from reachopt.io.toml_text import dumps
from reachopt.policies import MLP, Clamp
from reachopt.workflows.arch_comp import DATA
from reachopt.workflows.arch_comp.problem import load_problem, read_problem
from reachopt.workflows.arch_comp.problem_export import write_problem

ort = pytest.importorskip("onnxruntime")

INSTANCES = DATA / "instances"
TOL = {torch.float32: 1e-5, torch.float64: 1e-12}
NP = {torch.float32: np.float32, torch.float64: np.float64}


def _run_onnx(path: Path, x: torch.Tensor, dtype: torch.dtype) -> np.ndarray:
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return session.run(None, {"x": x.numpy().astype(NP[dtype])})[0]


def _wrapped(activation: str, deadzone, seed: int = 0) -> nn.Sequential:
    """A problem-file controller: input map, MLP with clamp (and dead zone), output map, all float64."""
    gen = torch.Generator().manual_seed(seed)
    mlp = MLP(3, [8, 8], 2, activation=activation, init="glorot", output_limits=([-1, -2], [1, 2]),
              output_deadzone=deadzone, generator=gen).double()
    with torch.no_grad():
        [m for m in mlp if isinstance(m, nn.Linear)][-1].weight.mul_(4.0)  # outputs reach past the limits
    pre, post = nn.Linear(3, 3, dtype=torch.float64), nn.Linear(2, 2, dtype=torch.float64)
    with torch.no_grad():
        for p in (*pre.parameters(), *post.parameters()):
            p.copy_(torch.randn(p.shape, generator=gen, dtype=torch.float64))
    return nn.Sequential(pre, mlp, post)


def _states(n: int, dim: int, seed: int = 1) -> torch.Tensor:
    """``n`` states, half of them scaled large (the clamp active)."""
    x = torch.randn(n, dim, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    x[n // 2:] *= 50.0
    return x


# ------------------------------------------------------------------------------------------- fold + ONNX
@pytest.mark.parametrize("activation", ["relu", "tanh"])
@pytest.mark.parametrize("deadzone", [None, [0.2, 0.5]])
def test_onnx_export_matches_the_torch_controller(tmp_path: Path, activation: str, deadzone) -> None:
    """Folded layers, onnxruntime and reachopt's ONNX reader all compute the controller, clamp active or not."""
    ctl = _wrapped(activation, deadzone)
    x = _states(1000, 3)
    with torch.no_grad():
        ref = ctl(x)
        inner = nn.Sequential(*list(ctl[1])[: -1 if deadzone is None else -2])(ctl[0](x))  # before the clamp
    limit = torch.tensor([1.0, 2.0], dtype=torch.float64)
    assert 0.1 < float((inner.abs() > limit).any(1).double().mean()) < 0.9  # the clamp is active on some states
    layers = fold_controller(ctl)
    assert {act for _, _, act in layers} <= {activation, "relu", "linear"}
    with torch.no_grad():
        torch.testing.assert_close(sequential_from_layers(layers, torch.float64)(x), ref, rtol=0, atol=1e-12)
    for dtype in (torch.float32, torch.float64):
        path = export_onnx(ctl, tmp_path / f"c{dtype}.onnx", 3, dtype=dtype)
        np.testing.assert_allclose(_run_onnx(path, x, dtype), ref.numpy(), rtol=TOL[dtype], atol=TOL[dtype])
        with torch.no_grad():
            back = load_onnx(path, dtype=torch.float64)(x)
        torch.testing.assert_close(back, ref, rtol=TOL[dtype], atol=TOL[dtype])


def test_onnx_graph_is_a_plain_chain_with_a_symbolic_batch(tmp_path: Path) -> None:
    """Only Gemm and activation nodes; input ``[batch, n]``, output ``[batch, m]``; any batch size runs."""
    import onnx

    path = export_onnx(_wrapped("tanh", [0.1, 0.1]), tmp_path / "c.onnx", 3, input_name="state",
                       output_name="control")
    model = onnx.load(str(path))
    assert {n.op_type for n in model.graph.node} <= {"Gemm", "Relu", "Tanh"}
    assert model.opset_import[0].version == 13 and "plant's state" in model.doc_string
    (inp,), (out,) = model.graph.input, model.graph.output
    assert (inp.name, out.name) == ("state", "control")
    for value, size in ((inp, 3), (out, 2)):
        batch, width = value.type.tensor_type.shape.dim
        assert batch.dim_param == "batch" and width.dim_value == size
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for batch in (1, 7):
        assert session.run(None, {"state": np.zeros((batch, 3), np.float32)})[0].shape == (batch, 2)


def test_infinite_clamp_limits_fold_exactly(tmp_path: Path) -> None:
    """One-sided and unbounded limits (per output and scalar) are folded exactly; an all-infinite clamp is none."""
    lin = nn.Linear(2, 3, dtype=torch.float64)
    ctl = nn.Sequential(lin, Clamp([-math.inf, -0.5, -math.inf], [0.3, math.inf, math.inf]).double(),
                        Clamp(-math.inf, math.inf).double(), nn.Flatten(), nn.Identity())
    x = _states(200, 2)
    with torch.no_grad():
        torch.testing.assert_close(sequential_from_layers(fold_controller(ctl), torch.float64)(x), ctl(x),
                                   rtol=0, atol=1e-12)
    assert len(fold_controller(nn.Sequential(lin, Clamp(-math.inf, math.inf)))) == 1


def test_tora_controller_of_a_problem_file_exports(tmp_path: Path) -> None:
    """The TORA controller (network, then the output map ``y1 - 10``) as one ONNX file."""
    ctl = load_problem(INSTANCES / "tora-remain.toml").controller
    x = (torch.rand(1000, 4, generator=torch.Generator().manual_seed(2), dtype=torch.float64) - 0.5) * 4
    with torch.no_grad():
        ref = ctl(x).numpy()
    for dtype in (torch.float32, torch.float64):
        path = export_onnx(ctl, tmp_path / "tora.onnx", 4, dtype=dtype)
        np.testing.assert_allclose(_run_onnx(path, x, dtype), ref, rtol=TOL[dtype], atol=TOL[dtype])
    with torch.no_grad():
        np.testing.assert_allclose(load_onnx(path, dtype=torch.float64)(x).numpy(), ref, rtol=0, atol=1e-12)


class Scale(nn.Module):
    """A custom layer: no folding rule."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Twice the input."""
        return 2 * x


class Doubling(nn.Sequential):
    """A Sequential whose ``forward`` is not a chain."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Twice the chain."""
        return 2 * super().forward(x)


@pytest.mark.parametrize("module, says", [
    (nn.Sequential(nn.Linear(3, 4), nn.Sequential(nn.ReLU(), Scale())), "Scale at '1.1'"),
    (nn.Sequential(nn.Conv1d(1, 1, 1)), "Conv1d at '0'"),
    (Doubling(nn.Linear(3, 2)), "Doubling at the top level"),
    (nn.Sequential(nn.Linear(3, 2), nn.Flatten(0)), "Flatten(start_dim=0, end_dim=-1) at '1'"),
])
def test_an_unfoldable_module_is_one_line_and_writes_nothing(tmp_path: Path, module: nn.Module, says: str) -> None:
    """The message names the module's type and its path in the module tree; no file is left."""
    for export in (export_onnx, export_nnet):
        path = tmp_path / "never.onnx"
        with pytest.raises(UnsupportedOperationError, match=r"cannot fold") as err:
            export(module, path, 3)
        assert says in str(err.value) and "\n" not in str(err.value)
        assert list(tmp_path.iterdir()) == []


def test_a_wrong_input_dim_is_one_line(tmp_path: Path) -> None:
    """``input_dim`` must match the first layer; nothing is written."""
    with pytest.raises(ConfigError, match=r"input_dim = 4 but the controller's first layer \('0'\) takes 3 inputs"):
        export_onnx(_wrapped("relu", None), tmp_path / "c.onnx", 4)
    assert not (tmp_path / "c.onnx").exists()


# --------------------------------------------------------------------------------------------------- .nnet
def test_nnet_export_round_trips(tmp_path: Path) -> None:
    """A ReLU MLP with clamp and dead zone through ``load_nnet`` (with and without its trivial normalisation)."""
    ctl = _wrapped("relu", [0.2, 0.5])
    x = _states(1000, 3)
    path = export_nnet(ctl, tmp_path / "c.nnet", 3)
    with torch.no_grad():
        ref = ctl(x)
        for normalize in (False, True):
            got = load_nnet(path, normalize=normalize, dtype=torch.float64)(x)
            torch.testing.assert_close(got, ref, rtol=0, atol=1e-12)
    relu_last = nn.Sequential(nn.Linear(3, 2), nn.ReLU()).double()  # gets an identity output layer
    with torch.no_grad():
        got = load_nnet(export_nnet(relu_last, tmp_path / "r.nnet", 3), dtype=torch.float64)(x)
        torch.testing.assert_close(got, relu_last(x), rtol=0, atol=1e-12)


def test_nnet_export_refuses_tanh(tmp_path: Path) -> None:
    """``.nnet`` holds ReLU networks only."""
    with pytest.raises(UnsupportedOperationError, match=r"^nnet holds ReLU networks; this one has tanh$"):
        export_nnet(_wrapped("tanh", None), tmp_path / "c.nnet", 3)
    assert not (tmp_path / "c.nnet").exists()


# ------------------------------------------------------------------------------------------------ TOML text
@pytest.mark.parametrize("path", sorted(INSTANCES.glob("*.toml")), ids=lambda p: p.stem)
def test_every_problem_file_round_trips(path: Path) -> None:
    """``tomllib.loads(dumps(d)) == d`` for each shipped problem file."""
    data = tomllib.loads(path.read_text())
    assert tomllib.loads(dumps(data)) == data


_KEYS = st.text(min_size=0, max_size=6)
_SCALARS = (st.integers(-(2**63), 2**63 - 1) | st.floats(allow_nan=False) | st.booleans() | st.text(max_size=8))


def _values(children):
    return st.lists(children, max_size=4) | st.dictionaries(_KEYS, children, max_size=4)


_DOCS = st.dictionaries(_KEYS, st.recursive(_SCALARS, _values, max_leaves=12), max_size=5)


@settings(max_examples=150, deadline=None)
@given(_DOCS)
def test_toml_text_round_trips_nested_structures(data: dict) -> None:
    """Nested tables, arrays of tables, inline tables, odd keys and strings, exact floats, inf."""
    assert tomllib.loads(dumps(data)) == data


def test_toml_text_edge_cases_and_errors() -> None:
    """Hand-made edges: quoted keys, escapes, exact floats, arrays of tables with sub-tables; bad values."""
    data = {"a b": {"c": [{"x": 1, "d": {"deep": {"k": [1.0]}}}, {}]}, "s": 'q"\\\n\x00\x7fé\t', "e": {},
            "f": [0.1, 1e-300, 5e-324, -0.0, math.inf, -math.inf, 1e16], "l": [[1, 2.5], [], [{"k": True}]],
            "box": {"x1": [1, 2]}, "": 1}
    text = dumps(data)
    assert tomllib.loads(text) == data
    assert math.copysign(1.0, tomllib.loads(text)["f"][3]) == -1.0
    assert dumps({}) == ""
    for bad, says in (({"a": None}, "NoneType at a"), ({"a": [1, {2: 3}]}, "keys are strings"),
                      ({"a": 2**64}, "64 bits"), ({"t": {"u": "\ud800"}}, "surrogate")):
        with pytest.raises(ConfigError, match=says):
            dumps(bad)


# ------------------------------------------------------------------------------------------- problem files
@pytest.fixture
def tora_onnx(tmp_path: Path) -> Path:
    """TORA's controller exported (float32) to ``tmp_path / "c.onnx"``."""
    return export_onnx(load_problem(INSTANCES / "tora-remain.toml").controller, tmp_path / "c.onnx", 4)


def test_write_problem_for_tora_loads_and_agrees(tmp_path: Path, tora_onnx: Path) -> None:
    """The written file names only the exported network; its controller agrees with the instance's on X_0."""
    out = write_problem(INSTANCES / "tora-remain.toml", tmp_path / "p.toml", tora_onnx)
    data = read_problem(out)
    assert data["controller"] == {"file": "c.onnx"}
    source = read_problem(INSTANCES / "tora-remain.toml")
    assert {k: v for k, v in data.items() if k != "controller"} == {k: v for k, v in source.items()
                                                                      if k != "controller"}
    orig, new = load_problem(INSTANCES / "tora-remain.toml"), load_problem(out)
    box = orig.initial
    x = box.lower + (box.upper - box.lower) * torch.rand(100, 4, generator=torch.Generator().manual_seed(3),
                                                         dtype=torch.float64)
    with torch.no_grad():
        torch.testing.assert_close(new.controller(x), orig.controller(x), rtol=1e-5, atol=1e-5)


def test_write_problem_drops_train_and_renames(tmp_path: Path, tora_onnx: Path) -> None:
    """A ``[train]`` table is dropped, ``name`` / ``description`` are replaced, and a subfolder works."""
    src = tmp_path / "src" / "t.toml"
    src.parent.mkdir()
    src.write_text((INSTANCES / "tora-remain.toml").read_text() + "\n[train]\nepochs = 3\n")
    out = write_problem(src, tmp_path / "deep" / "p.toml", tora_onnx, name="mine", description="exported")
    data = read_problem(out)
    assert "train" not in data and (data["name"], data["description"]) == ("mine", "exported")
    assert data["controller"] == {"file": "../c.onnx"}


def test_write_problem_refuses_vcas_and_writes_nothing(tmp_path: Path, tora_onnx: Path) -> None:
    """VCAS has nine networks: no single controller to export."""
    with pytest.raises(ConfigError, match="VCAS"):
        write_problem(INSTANCES / "vcas-middle-19.5.toml", tmp_path / "p.toml", tora_onnx)
    assert not (tmp_path / "p.toml").exists()


def test_write_problem_removes_a_file_that_does_not_load(tmp_path: Path) -> None:
    """A network of the wrong size: the check fails, the new file is removed, an old one restored."""
    wrong = export_onnx(nn.Sequential(nn.Linear(3, 1)), tmp_path / "w.onnx", 3)
    with pytest.raises(ReachoptError, match="inputs"):
        write_problem(INSTANCES / "tora-remain.toml", tmp_path / "p.toml", wrong)
    assert not (tmp_path / "p.toml").exists()
    (tmp_path / "p.toml").write_text("old")
    with pytest.raises(ReachoptError):
        write_problem(INSTANCES / "tora-remain.toml", tmp_path / "p.toml", wrong)
    assert (tmp_path / "p.toml").read_text() == "old"


PLANT = "import torch\n\ndef rhs(x, u):\n    return torch.stack([x[:, 1], -x[:, 0] + 0.01 * u[:, 0]], dim=1)\n"
PROBLEM = """name = "osc"
[plant]
rhs = "{module}:rhs"
state_dim = 2
control_dim = 1
[controller]
file = "net.onnx"
[initial]
x1 = [0.9, 1.1]
x2 = [-0.1, 0.1]
[time]
period = 0.5
steps = 2
[[property]]
kind = "inside"
box = {{ x1 = [-2, 2] }}
"""


@pytest.fixture
def plant_module():
    """A module name for a user's plant, removed from ``sys.modules`` afterwards."""
    name = "reachopt_export_test_plant"
    sys.modules.pop(name, None)
    yield name
    sys.modules.pop(name, None)


def test_write_problem_carries_the_plant_module(tmp_path: Path, plant_module: str) -> None:
    """``rhs = "module:rhs"`` next to the source: the module is copied next to the new file, which loads there."""
    src, dst = tmp_path / "src", tmp_path / "dst"
    src.mkdir()
    (src / f"{plant_module}.py").write_text(PLANT)
    net = nn.Sequential(nn.Linear(2, 1, dtype=torch.float64))
    export_onnx(net, src / "net.onnx", 2)
    (src / "p.toml").write_text(PROBLEM.format(module=plant_module))
    out = write_problem(src / "p.toml", dst / "q.toml", export_onnx(net, dst / "c.onnx", 2))
    assert (dst / f"{plant_module}.py").read_text() == PLANT
    inst = load_problem(out)
    assert Path(sys.modules[plant_module].__file__).parent == dst
    x = torch.randn(10, 2, dtype=torch.float64)
    with torch.no_grad():
        torch.testing.assert_close(inst.controller(x), net(x), rtol=1e-5, atol=1e-5)


def test_write_problem_names_a_missing_plant_module(tmp_path: Path) -> None:
    """A module neither next to the source nor importable: one line, nothing written."""
    src, dst = tmp_path / "src", tmp_path / "dst"
    src.mkdir()
    (src / "p.toml").write_text(PROBLEM.format(module="no_such_module_for_export"))
    net = export_onnx(nn.Sequential(nn.Linear(2, 1)), tmp_path / "c.onnx", 2)
    with pytest.raises(ConfigError, match=r"no module no_such_module_for_export\.py next to p\.toml"):
        write_problem(src / "p.toml", dst / "q.toml", net)
    assert not dst.exists()

"""The one controller loader: every format through ``load_controller``, ``.pt`` round trips (controller files,
checkpoints, run directories), one-line errors, and no module outside ``reachopt.io`` reading a format directly."""

from __future__ import annotations

import ast
import copy
from pathlib import Path

import pytest
import torch
from torch import nn

import reachopt as ro
from reachopt.errors import ConfigError, ReachoptError, UnsupportedOperationError
from reachopt.io import FORMATS, describe_controller, format_options, load_controller, save_controller
from reachopt.io.mat import load_mat
from reachopt.io.nnet import load_nnet
from reachopt.io.onnx import load_onnx
from reachopt.training.checkpoint import load_checkpoint, save_checkpoint
from reachopt.workflows.arch_comp.controller import build_controller

PACKAGE = Path(ro.__file__).resolve().parent
NETWORKS = PACKAGE / "data" / "arch-comp" / "networks"
SHIPPED = {"controllerTora.onnx": load_onnx, "controller_5_20.mat": load_mat,
           "VertCAS_noResp_pra01_v9_20HU_200.nnet": load_nnet}
FORMAT_READERS = {"load_onnx", "load_nnet", "load_mat", "load_pt", "load_keras", "read_nnet", "read_mat_layers",
                  "_read_model"}
"""The format readers; only ``reachopt.io`` may name them (everything else calls ``load_controller``)."""


def _inputs(net: nn.Module, n: int = 64) -> torch.Tensor:
    first = next(m for m in net.modules() if isinstance(m, nn.Linear))
    return torch.randn(n, first.in_features, dtype=torch.float64, generator=torch.Generator().manual_seed(0))


def _same(a: nn.Module, b: nn.Module) -> None:
    x = _inputs(a)
    with torch.no_grad():
        assert torch.equal(a(x), b(x))
    assert a.state_dict().keys() == b.state_dict().keys()
    assert all(torch.equal(v, b.state_dict()[k]) and v.dtype == b.state_dict()[k].dtype
               for k, v in a.state_dict().items())


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_shipped_files_load_by_suffix_and_round_trip_through_pt(name: str, tmp_path: Path) -> None:
    """A shipped ONNX / .mat / .nnet file loads by its suffix as its format reader gives it, and a ``.pt`` copy of
    it reads back bit for bit (weights, dtype and outputs)."""
    path = NETWORKS / name
    net = load_controller(path, dtype=torch.float64)
    _same(net, SHIPPED[name](path, dtype=torch.float64))
    _same(net, load_controller(str(path), format=path.suffix.lstrip(".").upper(), dtype=torch.float64))
    again = load_controller(save_controller(net, tmp_path / "copy.pt"), dtype=torch.float64)
    _same(net, again)
    assert describe_controller(again) == describe_controller(net)


def test_policy_layers_round_trip_and_capture(tmp_path: Path) -> None:
    """An MLP with dead zone and clamp, nested in affine maps with a Hardtanh, survives ``.pt`` exactly (its float64
    limits too) and still captures and bounds."""
    gen = torch.Generator().manual_seed(1)
    mlp = ro.policies.MLP(2, [6, 4], 1, output_deadzone=0.05, output_limits=(-0.7, 0.7), generator=gen)
    net = nn.Sequential(nn.Linear(2, 2), mlp, nn.Hardtanh(-0.5, 0.6)).to(torch.float64)
    with torch.no_grad():
        mlp[-1].lower.fill_(-0.1)  # not a float32 number: a float32 detour would change it
    save_controller(net, tmp_path / "ctrl.pt")
    back = load_controller(tmp_path / "ctrl.pt", dtype=torch.float64)
    _same(net, back)
    assert back[1][-1].lower.item() == -0.1
    assert load_controller(tmp_path / "ctrl.pt").state_dict()["1.0.weight"].dtype == torch.float32  # the default
    loop = ro.ClosedLoop(ro.systems.DoubleIntegrator(), back).to(torch.float64)
    box = ro.Box([-1.0, -0.5], [1.0, 0.5], dtype=torch.float64)
    tube = ro.reach(loop, box, 2, method="crown")
    traj = ro.simulate(loop, box, 2, 500, generator=torch.Generator().manual_seed(0), include_corners=True)
    assert all(bool(b.contains(traj[t], tol=1e-9).all()) for t, b in enumerate(tube))


def _checkpoint_state(policy: nn.Module) -> dict:
    return {"epoch": 3, "policy": policy.state_dict(), "optimizer": {}, "experiment": {"name": "x"}, "seed": 0,
            "rng": torch.get_rng_state(), "trainer": {}}


def test_checkpoint_and_run_directory_load_when_the_checkpoint_describes_its_controller(tmp_path: Path) -> None:
    """A checkpoint saved with its controller is a controller file; its run directory stands for it. One saved
    without says how to load it instead."""
    policy = ro.policies.MLP(3, [5], 2, output_limits=(-1.0, 1.0), generator=torch.Generator().manual_seed(2))
    run = tmp_path / "run"
    run.mkdir()
    save_checkpoint(run / "checkpoint.pt", _checkpoint_state(policy), controller=policy)
    assert load_checkpoint(run / "checkpoint.pt")["epoch"] == 3  # still a valid checkpoint
    reference = copy.deepcopy(policy).double()
    _same(reference, load_controller(run / "checkpoint.pt", dtype=torch.float64))
    _same(reference, load_controller(run, dtype=torch.float64))
    save_checkpoint(tmp_path / "old.pt", _checkpoint_state(policy))
    with pytest.raises(ReachoptError, match=r"without a controller description.*load_run"):
        load_controller(tmp_path / "old.pt")


def test_errors_are_one_line_and_name_the_problem(tmp_path: Path) -> None:
    """Unknown suffix or format (lists the supported ones), a missing file, an option of another format, a file
    that is not a controller, weights that do not fit their description, a layer a file cannot describe."""
    with pytest.raises(ConfigError, match=r"unknown suffix '\.h5'; supported: \.onnx, \.nnet, \.mat, \.pt"):
        load_controller(tmp_path / "net.h5")
    with pytest.raises(ConfigError, match="unknown format 'keras'"):
        load_controller(NETWORKS / "controller_5_20.mat", format="keras")
    with pytest.raises(ReachoptError, match="controller file not found"):
        load_controller(tmp_path / "missing.onnx")
    with pytest.raises(ConfigError, match=r"\['normalize'\] do not apply to \.onnx files, which take "
                                          r"\['apply_input_offset'\]"):
        load_controller(NETWORKS / "controllerTora.onnx", normalize=True)
    assert format_options("nnet") == ("normalize", "clip_inputs") and format_options(".mat") == ()
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    torch.save({"something": 1}, tmp_path / "dict.pt")
    torch.save({"format": "reachopt-controller", "controller": {"type": "sequential", "layers": [
        {"type": "linear", "bias": True}, {"type": "relu"}]}, "policy": {"0.weight": torch.zeros(2, 3)}},
        tmp_path / "unfit.pt")
    (tmp_path / "bad.mat").write_text("not matlab")
    cases = {"junk.pt": "as a torch file", "dict.pt": "holds no controller", "unfit.pt": "do not fit",
             "bad.mat": "could not read"}
    for name, expected in cases.items():
        with pytest.raises(ReachoptError, match=expected) as info:
            load_controller(tmp_path / name)
        assert "\n" not in str(info.value), name
    with pytest.raises(UnsupportedOperationError, match="cannot describe layer GELU"):
        save_controller(nn.Sequential(nn.Linear(2, 2), nn.GELU()), tmp_path / "gelu.pt")


def test_problem_files_read_their_network_through_the_loader(tmp_path: Path) -> None:
    """A ``[controller]`` table may name a ``.pt`` file; a format option given for another format is an error."""
    net = nn.Sequential(nn.Linear(2, 4), nn.Tanh(), nn.Linear(4, 1)).double()
    save_controller(net, tmp_path / "net.pt")
    ctrl = build_controller({"file": "net.pt", "output": ["2 * y1"]}, tmp_path, 2, 1)
    x = _inputs(net)
    with torch.no_grad():
        assert torch.equal(ctrl(x), 2 * net(x))
    with pytest.raises(ConfigError, match=r"nnet_normalize applies only to \.nnet files"):
        build_controller({"file": "controller_5_20.mat", "nnet_normalize": True}, NETWORKS, 5, 1)


def _format_reader_uses(source: str, module: str) -> list[str]:
    """Names of format readers that ``source`` imports or calls (by name or attribute)."""
    hits = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom):
            hits += [f"{module}: imports {a.name}" for a in node.names if a.name in FORMAT_READERS]
        elif isinstance(node, ast.Call):
            f = node.func
            name = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else None
            if name in FORMAT_READERS:
                hits.append(f"{module}: calls {name}")
    return hits


def test_only_reachopt_io_reads_controller_formats() -> None:
    """No module outside ``reachopt/io`` imports or calls a format reader: all go through ``load_controller``.
    The format table holds every loader that ``reachopt.io`` defines."""
    bad = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if (PACKAGE / "io") not in path.parents:
            bad += _format_reader_uses(path.read_text(), str(path.relative_to(PACKAGE)))
    assert not bad, "read controller files with reachopt.io.load_controller:\n" + "\n".join(bad)
    assert {f.__name__ for f in FORMATS.values()} == {"load_onnx", "load_nnet", "load_mat", "load_pt", "load_keras"}
    planted = "from reachopt.io.onnx import load_onnx\nimport reachopt.io.nnet as n\nnet = n.load_nnet('a')\n"
    assert len(_format_reader_uses(planted, "planted")) == 2  # the walker is not vacuous


def test_published_double_integrator_controllers_load_through_the_one_loader() -> None:
    """nfl_veripy's Keras export (a folder) and Reach-SDP's ``.mat`` layout (``weights``, ``biases``) are formats of
    the same loader: ReLU layers with the files' weights, the Keras kernels transposed."""
    data = Path(__file__).parent / "data"
    keras = load_controller(data / "nfl_veripy" / "DoubleIntegrator", dtype=torch.float64)
    sdp = load_controller(data / "reach_sdp" / "nnmpc_nets_di_1.mat", dtype=torch.float64)
    for net, widths in ((keras, [2, 10, 5, 1]), (sdp, [2, 15, 10, 1])):
        linears = [m for m in net if isinstance(m, nn.Linear)]
        assert [linears[0].in_features] + [m.out_features for m in linears] == widths
        assert sum(isinstance(m, nn.ReLU) for m in net) == len(linears) - 1
    import json

    arch = json.loads((data / "nfl_veripy" / "DoubleIntegrator" / "model_architecture.json").read_text())
    first = arch["config"]["layers"][0]["config"]["name"]
    weights = json.loads((data / "nfl_veripy" / "DoubleIntegrator" / "weights.json").read_text())["weights"]
    kernel = next(v for k, v in weights.items() if k.startswith(first + "/") and k.endswith("kernel:0"))
    assert torch.equal(keras[0].weight, torch.tensor(kernel, dtype=torch.float64).T)
    with pytest.raises(ReachoptError, match="Keras JSON export"):
        load_controller(data / "nfl_veripy", format="json")

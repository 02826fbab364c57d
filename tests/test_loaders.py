"""Controller loaders (ONNX, .nnet, .mat) on ARCH-COMP controllers: numpy agreement, capture, sound bounds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import pytest
import scipy.io
import torch
from onnx import helper, numpy_helper

import reachopt as ro
from reachopt.errors import ReachoptError, UnsupportedOperationError
from reachopt.io import load_controller
from reachopt.io.nnet import read_nnet

DATA = Path(__file__).parent / "data" / "arch-comp"
ONNX_FILES = ["controller_5_20.onnx", "controller_single_pendulum.onnx", "controllerB.onnx",
              "cartpole_model.onnx", "nn-nav-point.onnx"]
PAIRS = [("controller_single_pendulum.onnx", "controller_single_pendulum.mat"),
         ("controllerB.onnx", "controllerB_nnv.mat"), ("nn-nav-point.onnx", "nn-nav-point.mat")]
_ACT = {"relu": lambda z: np.maximum(z, 0), "poslin": lambda z: np.maximum(z, 0), "tanh": np.tanh,
        "logsig": lambda z: 1 / (1 + np.exp(-z)), "linear": lambda z: z, "purelin": lambda z: z}


def numpy_onnx(path: Path, x: np.ndarray) -> np.ndarray:
    """Plain numpy execution of the ONNX nodes, on the file's own tensor shapes (an independent reference)."""
    m = onnx.load(str(path))
    env = {t.name: numpy_helper.to_array(t).astype(np.float64) for t in m.graph.initializer}
    data = next(i for i in m.graph.input if i.name not in env)
    dims = [d.dim_value if d.dim_value > 0 else 1 for d in data.type.tensor_type.shape.dim]
    env[data.name] = x.reshape(x.shape[0], *dims[1:])
    for n in m.graph.node:
        a = [env[i] for i in n.input]
        att = {k.name: helper.get_attribute_value(k) for k in n.attribute}
        op = n.op_type
        if op == "Gemm":
            w = a[1].T if att.get("transB", 0) else a[1]
            y = a[0].reshape(a[0].shape[0], -1) @ w + a[2]
        elif op == "MatMul":
            y = a[0] @ a[1]
        elif op in ("Add", "Sub"):
            y = a[0] + a[1] if op == "Add" else a[0] - a[1]
        elif op == "Conv":  # kernel covering the whole input: out[b, o, 0, 0] = sum W[o] * x[b]
            y = np.einsum("bchw,ochw->bo", a[0], a[1])[:, :, None, None] + a[2][None, :, None, None]
        elif op == "Flatten":
            y = a[0].reshape(a[0].shape[0], -1)
        else:
            y = {"Relu": lambda z: np.maximum(z, 0), "Tanh": np.tanh, "Sigmoid": lambda z: 1 / (1 + np.exp(-z)),
                 }[op](a[0])
        env[n.output[0]] = y
    return env[m.graph.output[0].name].reshape(x.shape[0], -1)


def numpy_mat(path: Path, x: np.ndarray) -> np.ndarray:
    """Plain numpy evaluation of the .mat layout ``act(W x + b)``."""
    d = scipy.io.loadmat(str(path))
    acts = d["act_fcns"] if "act_fcns" in d else d["act"]
    names = []
    for a in np.asarray(acts, dtype=object).ravel():
        while isinstance(a, np.ndarray):  # cell arrays nest the strings
            a = a.ravel()[0]
        names.append(str(a).strip())
    y = x
    for w, b, act in zip(np.asarray(d["W"], dtype=object).ravel(), np.asarray(d["b"], dtype=object).ravel(),
                         names, strict=True):
        y = _ACT[act](y @ np.asarray(w).T + np.asarray(b).reshape(-1))
    return y


def _inputs(n: int, k: int = 200) -> np.ndarray:
    return np.random.default_rng(7).normal(size=(k, n)) * 2.0


def _torch(net, x: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return net(torch.as_tensor(x, dtype=torch.float64)).numpy()


@pytest.mark.parametrize("name", ONNX_FILES)
def test_onnx_matches_numpy(name):
    net = load_controller(DATA / name, dtype=torch.float64)
    n = net[0].in_features
    x = _inputs(n)
    np.testing.assert_allclose(_torch(net, x), numpy_onnx(DATA / name, x), rtol=1e-5, atol=1e-5)
    assert all(type(m).__name__ in ("Linear", "ReLU", "Tanh", "Sigmoid") for m in net)


@pytest.mark.parametrize("name", ["controller_5_20.mat", "controller_single_pendulum.mat", "controllerB_nnv.mat",
                                  "nn-nav-point.mat"])
def test_mat_matches_numpy(name):
    net = load_controller(DATA / name, dtype=torch.float64)
    x = _inputs(net[0].in_features)
    np.testing.assert_allclose(_torch(net, x), numpy_mat(DATA / name, x), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("onnx_name,mat_name", PAIRS)
def test_onnx_and_mat_agree(onnx_name, mat_name):
    a, b = load_controller(DATA / onnx_name, dtype=torch.float64), load_controller(DATA / mat_name, dtype=torch.float64)
    x = _inputs(a[0].in_features)
    ya, yb = _torch(a, x), _torch(b, x)
    scale = 1 + np.abs(yb).max()
    assert np.abs(ya - yb).max() <= 1e-4 * scale  # the ONNX exports hold float32-rounded weights


def test_acc_input_offset_convention():
    """ACC's ONNX subtracts input_AvgImg = 1: onnx(x + 1) == mat(x); apply_input_offset=False matches mat."""
    onnx_net = load_controller(DATA / "controller_5_20.onnx", dtype=torch.float64)
    raw_net = load_controller(DATA / "controller_5_20.onnx", dtype=torch.float64, apply_input_offset=False)
    mat_net = load_controller(DATA / "controller_5_20.mat", dtype=torch.float64)
    x = _inputs(5)
    np.testing.assert_allclose(_torch(onnx_net, x + 1), _torch(mat_net, x), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(_torch(raw_net, x), _torch(mat_net, x), rtol=1e-9, atol=1e-9)
    assert np.abs(_torch(onnx_net, x) - _torch(mat_net, x)).max() > 1e-2


def test_nnet_plain_and_normalised():
    pend = load_controller(DATA / "controller_single_pendulum.nnet", dtype=torch.float64)
    x = _inputs(2)
    np.testing.assert_allclose(_torch(pend, x), numpy_mat(DATA / "controller_single_pendulum.mat", x),
                               rtol=1e-5, atol=1e-5)
    with pytest.raises(ReachoptError, match="zero range"):
        load_controller(DATA / "controller_single_pendulum.nnet", normalize=True)
    path = DATA / "VertCAS_noResp_pra01_v9_20HU_200.nnet"
    raw = read_nnet(path)
    np.testing.assert_allclose(raw.means[:3], [0.0, 0.0, 20.0])
    np.testing.assert_allclose(raw.ranges[:3], [16000.0, 200.0, 40.0])
    plain = load_controller(path, dtype=torch.float64)
    norm = load_controller(path, normalize=True, dtype=torch.float64)
    clipped = load_controller(path, normalize=True, clip_inputs=True, dtype=torch.float64)
    xs = np.array([[-130.0, -20.0, 25.0], [100.0, 5.0, 10.0], [-9000.0, 150.0, 39.0]])
    want = _torch(plain, (xs - raw.means[:3]) / raw.ranges[:3]) * raw.ranges[3] + raw.means[3]
    np.testing.assert_allclose(_torch(norm, xs), want, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(_torch(clipped, xs[:2]), want[:2], rtol=1e-9, atol=1e-9)  # inside min/max
    x_clip = np.clip(xs[2:], raw.input_min, raw.input_max)
    want_clip = _torch(plain, (x_clip - raw.means[:3]) / raw.ranges[:3]) * raw.ranges[3] + raw.means[3]
    np.testing.assert_allclose(_torch(clipped, xs[2:]), want_clip, rtol=1e-9, atol=1e-9)


def _nav_step(x, u):
    dt = 0.2
    return torch.stack([x[:, 0] + dt * x[:, 2] * torch.cos(x[:, 3]), x[:, 1] + dt * x[:, 2] * torch.sin(x[:, 3]),
                        x[:, 2] + dt * u[:, 0], x[:, 3] + dt * u[:, 1]], dim=1)


@pytest.mark.parametrize("case", ["pendulum", "nav"])
def test_loaded_controllers_capture_and_bound_soundly(case):
    if case == "pendulum":  # ARCH single pendulum: m = l = 0.5, g = 1, c = 0 (the preset's defaults), dt 0.05
        system = ro.systems.Pendulum(dt=0.05)
        ctrl = load_controller(DATA / "controller_single_pendulum.onnx", dtype=torch.float64)
        x0 = ro.Box([1.0, 0.0], [1.175, 0.2], dtype=torch.float64)
    else:  # NAV: Euler-discretised unicycle-like kinematics, dt 0.2, small X_0 around (3, 3, 0, 0)
        system = ro.System.from_function(_nav_step, state_dim=4, control_dim=2)
        ctrl = load_controller(DATA / "nn-nav-point.mat", dtype=torch.float64)
        x0 = ro.Box([2.9, 2.9, 0.0, 0.0], [3.1, 3.1, 0.01, 0.01], dtype=torch.float64)
    loop = ro.ClosedLoop(system, ctrl)
    assert loop.graph.op_counts()["relu"] >= 2
    tube = ro.reach(loop, x0, 3, method="crown")
    traj = ro.simulate(loop, x0, 3, 10_000, generator=torch.Generator().manual_seed(0), include_corners=True)
    for t, box in enumerate(tube):
        assert bool(box.contains(traj[t], tol=1e-9).all()), f"{case}: samples escape CROWN's R_{t}"


def test_loader_errors(tmp_path):
    bad = tmp_path / "bad.onnx"
    node = helper.make_node("Softmax", ["x"], ["y"])
    graph = helper.make_graph([node], "g", [helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1, 3])],
                              [helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [1, 3])])
    onnx.save(helper.make_model(graph), str(bad))
    with pytest.raises(UnsupportedOperationError, match="Softmax"):
        load_controller(bad)
    with pytest.raises(ReachoptError, match="could not read"):
        load_controller(tmp_path / "missing.onnx")
    (tmp_path / "short.nnet").write_text("2, 2, 1, 3\n2, 3, 1\n0\n0\n0\n0\n0\n1, 2\n")
    with pytest.raises(ReachoptError, match="ends before"):
        load_controller(tmp_path / "short.nnet")
    scipy.io.savemat(str(tmp_path / "nolayout.mat"), {"weights": np.eye(2)})
    with pytest.raises(ReachoptError, match="lacks the weight layout"):
        load_controller(tmp_path / "nolayout.mat")

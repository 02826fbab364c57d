"""Export a controller as a plain network file (ONNX, ``.nnet``) that other verification tools read.

**The contract.** The exported network alone maps the plant's state ``x`` (input ``[batch, n]``) to the plant's
control ``u`` (output ``[batch, m]``). Everything reachopt keeps around a network -- a problem file's
``[controller] input`` / ``output`` affine maps, output clamps ([Clamp][reachopt.policies.layers.Clamp], also
``Hardtanh``) and dead zones ([Deadzone][reachopt.policies.layers.Deadzone]) -- is folded into it, so a tool that
reads the file needs none of reachopt's problem-file conventions.

[fold_controller][reachopt.io.onnx_export.fold_controller] flattens a module into dense layers
``(W [out, in], b [out], activation)`` in float64. Consecutive affine maps are multiplied out. A clamp and a dead
zone become exact ReLU layers, so the result is a plain affine / ReLU / tanh / sigmoid chain:

* ``clamp(y, lo, hi) = lo + relu(y - lo) - relu(y - hi)`` (an infinite side is dropped: ``max(y, lo) =
  lo + relu(y - lo)``, ``min(y, hi) = hi - relu(hi - y)``; an unclamped output of a partly clamped vector passes
  as ``relu(y) - relu(-y)``);
* ``deadzone(z, w) = relu(z - w) - relu(-z - w)``.

The affine map in front is duplicated into the stacked rows of that ReLU layer, and the linear map that combines
the rows is folded into the next affine layer. [export_onnx][reachopt.io.onnx_export.export_onnx] writes the layers
as ``Gemm`` and ``Relu`` / ``Tanh`` / ``Sigmoid`` nodes; [export_nnet][reachopt.io.onnx_export.export_nnet] writes
ReLU networks in the ``.nnet`` format of [reachopt.io.nnet][] (no normalisation). Both write atomically: a failure
leaves no file, and an existing file is replaced only by a complete one.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .._version import __version__
from ..errors import ConfigError, ReachoptError, UnsupportedOperationError
from ..policies.layers import Clamp, Deadzone

__all__ = ["export_nnet", "export_onnx", "fold_controller"]

Layer = tuple[np.ndarray, np.ndarray, str]
"""A dense layer ``(W [out, in], b [out], activation)``, the activation applied after the affine map."""

_ACTS: dict[type[nn.Module], str] = {nn.ReLU: "relu", nn.Tanh: "tanh", nn.Sigmoid: "sigmoid"}
_ONNX_OPS = {"relu": "Relu", "tanh": "Tanh", "sigmoid": "Sigmoid"}
_SUPPORTED = "Sequential, Linear, ReLU, Tanh, Sigmoid, Identity, Flatten, Hardtanh, Clamp, Deadzone"
_NNET_BOUND = 1e30
"""The input minima / maxima written to a ``.nnet`` header: no clipping of any real state."""
_CONTRACT = ("Maps the plant's state x to the plant's control u; input/output maps and control limits are folded "
             "in (exported by reachopt).")


# --------------------------------------------------------------------------------------------------- folding
def _plain(module: nn.Module, cls: type[nn.Module]) -> bool:
    """``module`` is a ``cls`` that computes what ``cls`` computes (no overridden ``forward``)."""
    return isinstance(module, cls) and type(module).forward is cls.forward


def _array(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().to(torch.float64).numpy().copy()


def _where(path: str) -> str:
    return f"'{path}'" if path else "the top level"


def _ops(module: nn.Module, path: str) -> list[tuple]:
    """The module as a flat list of ``(kind, path, *data)``: affine, act, clamp and deadzone operations."""
    if _plain(module, nn.Sequential):
        out: list[tuple] = []
        for name, child in module.named_children():
            out += _ops(child, f"{path}.{name}" if path else name)
        return out
    if _plain(module, nn.Linear):
        W = _array(module.weight)
        b = _array(module.bias) if module.bias is not None else np.zeros(W.shape[0])
        return [("affine", path, W, b)]
    for cls, name in _ACTS.items():
        if _plain(module, cls):
            return [("act", path, name)]
    if _plain(module, nn.Identity):
        return []
    if _plain(module, nn.Flatten):
        if (module.start_dim, module.end_dim) != (1, -1):
            raise UnsupportedOperationError(f"cannot fold Flatten(start_dim={module.start_dim}, end_dim="
                                            f"{module.end_dim}) at {_where(path)} into the exported network; only "
                                            "Flatten() of flat per-sample vectors is folded")
        return []
    if _plain(module, Clamp):
        return [("clamp", path, _array(module.lower), _array(module.upper))]
    if _plain(module, nn.Hardtanh):
        return [("clamp", path, np.array([float(module.min_val)]), np.array([float(module.max_val)]))]
    if _plain(module, Deadzone):
        return [("deadzone", path, _array(module.width))]
    raise UnsupportedOperationError(f"cannot fold {type(module).__name__} at {_where(path)} into the exported "
                                    f"network; supported layers: {_SUPPORTED}")


def _per_output(v: np.ndarray, m: int, what: str, path: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(-1)
    if v.size not in (1, m):
        raise UnsupportedOperationError(f"{what} at {_where(path)} has {v.size} values for {m} outputs")
    return np.broadcast_to(v, (m,)).copy()


def _clamp_relu(lo: np.ndarray, hi: np.ndarray, m: int, path: str):
    """``(R, r, C, c)`` with ``clamp(y) = C relu(R y + r) + c``, or ``None`` when nothing is clamped."""
    lo, hi = _per_output(lo, m, "Clamp lower", path), _per_output(hi, m, "Clamp upper", path)
    if np.isnan(lo).any() or np.isnan(hi).any() or (lo == np.inf).any() or (hi == -np.inf).any():
        raise UnsupportedOperationError(f"Clamp at {_where(path)} has limits {lo.tolist()}, {hi.tolist()}; only "
                                        "numbers, -inf (lower) and inf (upper) fold into a network")
    if not (np.isfinite(lo) | np.isfinite(hi)).any():
        return None
    rows: list[tuple[int, float, float, float]] = []  # (output, sign of y, offset, coefficient in the sum)
    c = np.zeros(m)
    for i in range(m):
        if np.isfinite(lo[i]):
            rows.append((i, 1.0, -lo[i], 1.0))
            c[i] = lo[i]
            if np.isfinite(hi[i]):
                rows.append((i, 1.0, -hi[i], -1.0))
        elif np.isfinite(hi[i]):
            rows.append((i, -1.0, hi[i], -1.0))
            c[i] = hi[i]
        else:
            rows += [(i, 1.0, 0.0, 1.0), (i, -1.0, 0.0, -1.0)]
    R, r, C = np.zeros((len(rows), m)), np.zeros(len(rows)), np.zeros((m, len(rows)))
    for k, (i, sign, offset, coef) in enumerate(rows):
        R[k, i], r[k], C[i, k] = sign, offset, coef
    return R, r, C, c


def _deadzone_relu(width: np.ndarray, m: int, path: str):
    """``(R, r, C, c)`` with ``deadzone(z) = C relu(R z + r) + c``."""
    w = _per_output(width, m, "Deadzone width", path)
    eye = np.eye(m)
    return np.vstack([eye, -eye]), np.concatenate([-w, -w]), np.hstack([eye, -eye]), np.zeros(m)


def _input_size(ops: list[tuple]) -> tuple[int, str] | None:
    """The input size fixed by the first dense layer (or a per-output clamp / dead zone in front of it)."""
    for op in ops:
        if op[0] == "affine":
            return op[2].shape[1], op[1]
        if op[0] in ("clamp", "deadzone") and max(v.size for v in op[2:]) > 1:
            return max(v.size for v in op[2:]), op[1]
    return None


def _assemble(ops: list[tuple], n: int) -> list[Layer]:
    layers: list[Layer] = []
    A, a, touched = np.eye(n), np.zeros(n), False
    for op in ops:
        kind, path = op[0], op[1]
        if kind == "affine":
            W, b = op[2], op[3]
            if W.shape[1] != A.shape[0]:
                raise UnsupportedOperationError(f"Linear at {_where(path)} takes {W.shape[1]} inputs but the layers "
                                                f"before it give {A.shape[0]}")
            A, a, touched = W @ A, W @ a + b, True
            continue
        if kind == "act":
            layers.append((A, a, op[2]))
            A, a, touched = np.eye(A.shape[0]), np.zeros(A.shape[0]), False
            continue
        m = A.shape[0]
        form = _clamp_relu(op[2], op[3], m, path) if kind == "clamp" else _deadzone_relu(op[2], m, path)
        if form is not None:
            R, r, C, c = form
            layers.append((R @ A, R @ a + r, "relu"))
            A, a, touched = C, c, True
    if touched or not layers:
        layers.append((A, a, "linear"))
    return layers


def fold_controller(module: nn.Module, input_dim: int | None = None) -> list[Layer]:
    """The controller ``module`` as dense layers ``(W [out, in], b [out], activation)`` in float64, activation one
    of ``"relu"``, ``"tanh"``, ``"sigmoid"``, ``"linear"`` (see the module docstring for how clamps and dead zones
    become ReLU layers). ``input_dim`` is needed only when no layer fixes the input size.

    Raises:
        UnsupportedOperationError: a module that cannot be folded (the message names its type and its path in the
            module tree), or layers whose sizes do not fit.
        ConfigError: ``input_dim`` differs from what the first layer takes, or is needed and not given.
        ReachoptError: the folded weights are not finite.
    """
    ops = _ops(module, "")
    fixed = _input_size(ops)
    if fixed is not None and input_dim is not None and fixed[0] != int(input_dim):
        raise ConfigError(f"input_dim = {input_dim} but the controller's first layer ({_where(fixed[1])}) takes "
                          f"{fixed[0]} inputs")
    if fixed is None and input_dim is None:
        raise ConfigError("the controller has no layer that fixes its input size; give input_dim")
    n = int(input_dim) if input_dim is not None else fixed[0]
    if n < 1:
        raise ConfigError(f"input_dim must be a positive integer, got {input_dim!r}")
    layers = _assemble(ops, n)
    if not all(np.isfinite(W).all() and np.isfinite(b).all() for W, b, _ in layers):
        raise ReachoptError("the folded controller has non-finite weights or biases; it cannot be exported")
    return layers


# --------------------------------------------------------------------------------------------------- writing
def _write_atomically(path: Path, data: bytes) -> None:
    """Replace ``path`` by ``data`` through a temporary file next to it; a failure leaves ``path`` as it was."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise ReachoptError(f"cannot write {path}: {exc.strerror or exc}") from exc
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise ReachoptError(f"cannot write {path}: {exc.strerror or exc}") from exc
        raise


def _onnx_model(layers: list[Layer], dtype: torch.dtype, input_name: str, output_name: str):
    """The ONNX ``ModelProto`` of the layers (checked)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    kinds = {torch.float32: (np.float32, TensorProto.FLOAT), torch.float64: (np.float64, TensorProto.DOUBLE)}
    if dtype not in kinds:
        raise ConfigError(f"ONNX export writes float32 or float64 networks, not {dtype}")
    np_dtype, elem = kinds[dtype]
    nodes, weights, current = [], [], input_name
    for k, (W, b, act) in enumerate(layers):
        last = k == len(layers) - 1
        names = {"W": f"layer{k}.weight", "b": f"layer{k}.bias", "gemm": f"layer{k}.affine", "act": f"layer{k}.{act}"}
        if {input_name, output_name} & set(names.values()):
            raise ConfigError(f"input_name / output_name must differ from the graph's own names {sorted(names)}")
        weights += [numpy_helper.from_array(W.astype(np_dtype), names["W"]),
                    numpy_helper.from_array(b.astype(np_dtype), names["b"])]
        out = output_name if last and act == "linear" else names["gemm"]
        nodes.append(helper.make_node("Gemm", [current, names["W"], names["b"]], [out], name=names["gemm"],
                                      transB=1))
        current = out
        if act != "linear":
            out = output_name if last else names["act"]
            nodes.append(helper.make_node(_ONNX_OPS[act], [current], [out], name=names["act"]))
            current = out
    n, m = layers[0][0].shape[1], layers[-1][0].shape[0]
    graph = helper.make_graph(nodes, "controller", [helper.make_tensor_value_info(input_name, elem, ["batch", n])],
                              [helper.make_tensor_value_info(output_name, elem, ["batch", m])],
                              initializer=weights, doc_string=_CONTRACT)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)], ir_version=8,
                              producer_name="reachopt", producer_version=__version__, doc_string=_CONTRACT)
    onnx.checker.check_model(model)
    return model


def export_onnx(module: nn.Module, path: str | Path, input_dim: int, dtype: torch.dtype = torch.float32,
                input_name: str = "x", output_name: str = "u") -> Path:
    """Write the controller ``module`` to ``path`` as an ONNX model that maps the plant's state to its control.

    The network alone is the controller: input / output maps, clamps and dead zones are folded in (module
    docstring), so any tool that reads ONNX gets the same function without reachopt's problem-file conventions.
    The graph (opset 13, IR version 8) is a chain of ``Gemm`` and ``Relu`` / ``Tanh`` / ``Sigmoid`` nodes from the
    input ``input_name`` of shape ``[batch, input_dim]`` (symbolic batch) to the output ``output_name`` of shape
    ``[batch, m]``, with weights of ``dtype`` (float32 or float64). The file is written atomically.

    Raises:
        UnsupportedOperationError: a module that cannot be folded (named with its path in the module tree).
        ConfigError: ``input_dim`` differs from what the first layer takes, or an unsupported ``dtype``.
        ReachoptError: the file cannot be written.
    """
    path = Path(path)
    layers = fold_controller(module, input_dim)
    model = _onnx_model(layers, dtype, str(input_name), str(output_name))
    _write_atomically(path, model.SerializeToString())
    return path


def _nnet_line(values) -> str:
    return ",".join(repr(float(v)) for v in np.asarray(values, dtype=np.float64).reshape(-1)) + ","


def export_nnet(module: nn.Module, path: str | Path, input_dim: int) -> Path:
    """Write the controller ``module`` to ``path`` in the ``.nnet`` format ([reachopt.io.nnet][]): ReLU hidden
    layers and a linear output layer, maps and clamps folded in (module docstring), with a trivial normalisation
    header (input bounds of +-1e30, means 0, ranges 1). A network whose last layer is a ReLU gets an identity
    output layer. Numbers are written exactly (``repr``); the file is written atomically.

    Raises:
        UnsupportedOperationError: a module that cannot be folded, or a tanh / sigmoid layer.
        ConfigError: ``input_dim`` differs from what the first layer takes.
        ReachoptError: the file cannot be written.
    """
    path = Path(path)
    layers = fold_controller(module, input_dim)
    other = next((act for _, _, act in layers if act not in ("relu", "linear")), None)
    if other is not None:
        raise UnsupportedOperationError(f"nnet holds ReLU networks; this one has {other}")
    if layers[-1][2] == "relu":
        m = layers[-1][0].shape[0]
        layers.append((np.eye(m), np.zeros(m), "linear"))
    n, m = layers[0][0].shape[1], layers[-1][0].shape[0]
    sizes = [n] + [W.shape[0] for W, _, _ in layers]
    lines = [f"// ReLU network exported by reachopt. {_CONTRACT}",
             "// No normalisation: inputs unbounded (+-1e30), means 0, ranges 1.",
             f"{len(layers)},{n},{m},{max(sizes)},", ",".join(str(s) for s in sizes) + ",", "0,",
             _nnet_line(np.full(n, -_NNET_BOUND)), _nnet_line(np.full(n, _NNET_BOUND)),
             _nnet_line(np.zeros(n + 1)), _nnet_line(np.ones(n + 1))]
    for W, b, _ in layers:
        lines += [_nnet_line(row) for row in W]
        lines += [_nnet_line([v]) for v in b]
    _write_atomically(path, ("\n".join(lines) + "\n").encode("utf-8"))
    return path

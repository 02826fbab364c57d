"""ONNX controllers (feed-forward chains) -> ``torch.nn.Sequential``, read with the ``onnx`` package.

The graph must be a chain from its one data input: affine operations (``Gemm``, ``MatMul``, ``Add`` / ``Sub``
/ ``Mul`` / ``Div`` by constants, ``Conv`` whose kernel covers the whole spatial extent -- the 1x1 convolutions
of the NNV exports, equivalent to ``Gemm``), shape operations on one sample (``Flatten``, ``Reshape``,
``Squeeze``, ``Unsqueeze``, ``Identity``) and the activations ``Relu``, ``Tanh``, ``Sigmoid``. Consecutive
affine operations are folded into one ``Linear`` layer (in float64, then cast).

**Input offsets.** Some exports start with ``Sub(input, c)``. The ACC controller's ONNX file subtracts
``input_AvgImg = 1`` from every input, while its ``.mat`` twin (used by NNV and JuliaReach) takes raw inputs,
so ``onnx(x + 1) == mat(x)``. By default this loader computes exactly what the file says (as onnx2pytorch and
CROWN-Reach do); ``apply_input_offset=False`` drops a leading ``Sub`` / ``Add`` of a constant from the graph
input, reproducing the ``.mat`` / JuliaReach convention.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ..errors import ReachoptError, UnsupportedOperationError
from .layers import activation, sequential_from_layers

__all__ = ["load_onnx"]

_ACTS = {"Relu": "relu", "Tanh": "tanh", "Sigmoid": "sigmoid"}
_SHAPE_OPS = {"Flatten", "Reshape", "Squeeze", "Unsqueeze", "Identity", "Dropout"}


class _Affine:
    """The pending affine map ``y = A x + a`` on flat per-sample vectors since the last activation."""

    def __init__(self, size: int) -> None:
        self.A = np.eye(size)
        self.a = np.zeros(size)
        self.touched = False

    @property
    def size(self) -> int:
        return self.A.shape[0]

    def then(self, W: np.ndarray, w: np.ndarray | None = None) -> None:
        self.A = W @ self.A
        self.a = W @ self.a + (0 if w is None else w)
        self.touched = True

    def shift(self, c: np.ndarray) -> None:
        self.a = self.a + np.broadcast_to(c, self.a.shape)
        self.touched = True

    def scale(self, s: np.ndarray) -> None:
        s = np.broadcast_to(s, self.a.shape)
        self.then(np.diag(s))


def _attrs(node) -> dict[str, Any]:
    import onnx

    return {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}


def _const_operand(node, consts: dict[str, np.ndarray], data: str) -> np.ndarray:
    others = [i for i in node.input if i != data]
    if len(others) != 1 or others[0] not in consts:
        raise UnsupportedOperationError(f"ONNX node {node.op_type} {node.name!r}: needs one constant operand "
                                        "besides the data path")
    return consts[others[0]]


def _per_sample(c: np.ndarray, size: int, what: str) -> np.ndarray:
    flat = np.asarray(c, dtype=np.float64).reshape(-1)
    if flat.size not in (1, size):
        raise UnsupportedOperationError(f"{what}: constant of {flat.size} values for a vector of {size}")
    return np.broadcast_to(flat, (size,)).copy()


def _conv_as_matrix(node, W: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    att = _attrs(node)
    if att.get("group", 1) != 1 or any(att.get("pads", [0]) ) or any(s != 1 for s in att.get("strides", [1])):
        raise UnsupportedOperationError(f"ONNX Conv {node.name!r}: only ungrouped, unpadded, stride-1 convolutions "
                                        "that cover the whole input are supported")
    if tuple(W.shape[1:]) != tuple(shape):
        raise UnsupportedOperationError(f"ONNX Conv {node.name!r}: kernel {W.shape[1:]} does not cover the input "
                                        f"{shape}; only Gemm-equivalent (1x1 / full-extent) convolutions work")
    return W.reshape(W.shape[0], -1)


def load_onnx(path: str | Path, dtype: torch.dtype = torch.float32, apply_input_offset: bool = True) -> nn.Sequential:
    """The controller of an ONNX file as ``nn.Sequential`` of ``Linear`` and activations.

    Raises:
        UnsupportedOperationError: an operation outside the supported chain (the message names it).
        ReachoptError: the file cannot be read.
    """
    path = Path(path)
    graph, consts = _read_model(path)
    inputs = [i for i in graph.input if i.name not in consts]
    if len(inputs) != 1:
        raise UnsupportedOperationError(f"{path}: expected one data input, found {[i.name for i in inputs]}")
    dims = [d.dim_value for d in inputs[0].type.tensor_type.shape.dim]
    shape = tuple(d if d > 0 else 1 for d in dims[1:])  # per-sample shape (batch dim first)
    chain = _Chain(path, consts, inputs[0].name, shape, dtype, apply_input_offset)
    for node in graph.node:
        if node.op_type != "Constant":
            chain.add(node)
    return chain.finish()


def _read_model(path: Path):
    """``(graph, constants)`` of an ONNX file: initializers and ``Constant`` nodes as float64 arrays."""
    import onnx
    from onnx import numpy_helper

    try:
        model = onnx.load(str(path))
    except Exception as exc:  # onnx raises DecodeError, OSError, ...
        raise ReachoptError(f"could not read ONNX file {path}: {exc}") from exc
    graph = model.graph
    consts = {t.name: numpy_helper.to_array(t).astype(np.float64) for t in graph.initializer}
    for node in graph.node:
        if node.op_type == "Constant":
            consts[node.output[0]] = numpy_helper.to_array(_attrs(node)["value"]).astype(np.float64)
    return graph, consts


class _Chain:
    """Walks the input chain of an ONNX graph, folding affine operations and emitting layers."""

    def __init__(self, path: Path, consts: dict, data: str, shape: tuple[int, ...], dtype: torch.dtype,
                 apply_input_offset: bool) -> None:
        self.path, self.consts, self.data, self.shape, self.dtype = path, consts, data, shape, dtype
        self.apply_input_offset = apply_input_offset
        self.mods: list[nn.Module] = []
        self.pend = _Affine(int(np.prod(shape)) if shape else 1)
        self.first = True

    def add(self, node) -> None:
        """Fold or emit one node (it must consume the current data value)."""
        op = node.op_type
        if self.data not in node.input:
            raise UnsupportedOperationError(f"{self.path}: node {op} {node.name!r} is not on the input chain")
        handler = _HANDLERS.get(op) or ("activation" if op in _ACTS else "shape" if op in _SHAPE_OPS else None)
        if handler is None:
            raise UnsupportedOperationError(f"{self.path}: ONNX operation {op} ({node.name!r}) is not supported; "
                                            f"supported: Gemm, MatMul, Conv (1x1), Add/Sub/Mul/Div by constants, "
                                            f"{sorted(_SHAPE_OPS)}, {sorted(_ACTS)}")
        getattr(self, "_" + handler)(node)
        self.first = False
        self.data = node.output[0]

    def finish(self) -> nn.Sequential:
        """The layers, with any pending affine map flushed."""
        _flush(self.pend, self.mods, self.dtype)
        return nn.Sequential(*(self.mods or [nn.Identity()]))

    def _activation(self, node) -> None:
        _flush(self.pend, self.mods, self.dtype)
        self.mods.append(activation(_ACTS[node.op_type]))
        self.pend = _Affine(self.pend.size)

    def _shape(self, node) -> None:
        self.shape = (self.pend.size,)

    def _gemm(self, node) -> None:
        att = _attrs(node)
        if att.get("transA", 0):
            raise UnsupportedOperationError(f"ONNX Gemm {node.name!r} with transA=1 is not supported")
        B = self.consts[node.input[1]]
        W = (B if att.get("transB", 0) else B.T) * att.get("alpha", 1.0)
        c = self.consts[node.input[2]] * att.get("beta", 1.0) if len(node.input) > 2 else None
        self.pend.then(W, None if c is None else _per_sample(c, W.shape[0], "Gemm bias"))
        self.shape = (W.shape[0],)

    def _matmul(self, node) -> None:
        M = self.consts[node.input[1]] if node.input[0] == self.data else None
        if M is None or M.ndim != 2:
            raise UnsupportedOperationError(f"ONNX MatMul {node.name!r}: needs data @ constant matrix")
        self.pend.then(M.T)
        self.shape = (M.shape[1],)

    def _conv(self, node) -> None:
        W = _conv_as_matrix(node, self.consts[node.input[1]], self.shape)
        b = self.consts[node.input[2]] if len(node.input) > 2 else None
        self.pend.then(W, b)
        self.shape = (W.shape[0], *([1] * (len(self.shape) - 1)))

    def _add_sub(self, node) -> None:
        op = node.op_type
        c = _per_sample(_const_operand(node, self.consts, self.data), self.pend.size, f"ONNX {op}")
        if op == "Sub" and node.input[1] != self.data:
            c = -c
        elif op == "Sub":  # c - x
            self.pend.scale(-np.ones(self.pend.size))
        if not (self.first and not self.apply_input_offset and not self.pend.touched):
            self.pend.shift(c)  # else the .mat / JuliaReach convention: ignore an offset applied to the raw input

    def _mul_div(self, node) -> None:
        op = node.op_type
        c = _per_sample(_const_operand(node, self.consts, self.data), self.pend.size, f"ONNX {op}")
        if op == "Div" and node.input[0] != self.data:
            raise UnsupportedOperationError(f"ONNX Div {node.name!r}: constant / data is not affine")
        self.pend.scale(c if op == "Mul" else 1.0 / c)


_HANDLERS = {"Gemm": "gemm", "MatMul": "matmul", "Conv": "conv", "Add": "add_sub", "Sub": "add_sub",
             "Mul": "mul_div", "Div": "mul_div"}


def _flush(pend: _Affine, mods: list[nn.Module], dtype: torch.dtype) -> None:
    if pend.touched:
        mods.extend(sequential_from_layers([(pend.A, pend.a, "linear")], dtype))

"""Conversion rules of graph capture: one per traced ``torch`` function, tensor method and leaf module type.

A rule receives the capture builder, the converted arguments (``Var`` for state-dependent values) and emits
graph nodes through the builder's ``emit`` / ``elementwise`` / ``affine_probe``. The rules written here are the
structural ones: affine and shape operations (read off by probing), linear layers, and the *lowerings* of torch
arithmetic that compose several primitives (``x * y`` into ``mul``, ``square`` or ``mul_abs``; ``x / y`` into a
``reciprocal`` and a ``mul``; ``x ** n`` into ``square`` / ``mul`` chains; ``nn.LeakyReLU`` into a ``relu`` and an
affine node). The rules of each primitive (``torch.tanh``, ``nn.Tanh``, ``torch.clamp``, ...) are declared by its
record ([reachopt.primitives][]: ``captures`` and ``capture_rules``) and joined to these by
[`capture_tables`][reachopt.graph.capture_rules.capture_tables].
"""

from __future__ import annotations

import builtins
import operator
from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from ..primitives import PRIMITIVES
from .expr import Const, Expr, Param, Transpose
from .values import ConstVal, LiveParam, Var, is_sym

__all__ = ["FUNCTION_RULES", "LIVE_OK", "MODULE_RULES", "capture_tables"]

Builder = Any  # the capture builder (reachopt.graph.capture), passed to every rule


def _rule_affine(fn: Callable[..., Any]) -> Callable[..., Any]:
    return lambda b, args, kwargs: b.affine_probe(fn, args, kwargs)


def _rule_unary(op: str) -> Callable[..., Any]:
    return lambda b, args, kwargs: b.elementwise(op, args[0])


def _rule_mul(b: Builder, args, kwargs):
    x, y = args[0], args[1]
    if isinstance(x, Var) and isinstance(y, Var):
        shape = b.out_shape()
        x, y = b.broadcast(x, shape), b.broadcast(y, shape)
        if x.node == y.node:
            return b.elementwise("square", x)
        drag = _mul_abs(b, x, y)
        if drag is not None:
            return drag
        var = b.emit("mul", (x.node, y.node), shape)
        b.check(var, b.value(x) * b.value(y))
        return var
    return b.affine_probe(operator.mul, (x, y), {})


def _mul_abs(b: Builder, x: Var, y: Var) -> Var | None:
    """``(c * v) * |v|`` or ``|v| * (c * v)`` (``c`` a constant diagonal scale) as one ``mul_abs`` node on ``v``."""
    for first, (a, s) in ((True, (x, y)), (False, (y, x))):
        node_a = b.nodes[a.node]
        if node_a.op != "abs" or a.shape != s.shape:
            continue
        src = node_a.inputs[0]
        scale = _diagonal_scale(b.nodes[s.node], src) if s.node != src else torch.ones(a.size, dtype=torch.float64)
        if scale is None:
            continue
        order = torch.full((a.size,), 1.0 if first else 0.0, dtype=torch.float64)
        return b.elementwise("mul_abs", Var(src, a.shape), {"scale": scale.reshape(a.shape),
                                                            "abs_first": order.reshape(a.shape)})
    return None


def _diagonal_scale(node: Any, src: int) -> torch.Tensor | None:
    """The diagonal of ``node``'s weight if it is ``diag(c) @ src`` with a constant ``c`` and no bias."""
    if node.op != "affine" or node.inputs != (src,) or node.bias is not None or not isinstance(node.weights[0], Const):
        return None
    w = node.weights[0].evaluate(torch.float64, torch.device("cpu"), {})
    if w.dim() != 2 or w.shape[0] != w.shape[1] or not torch.equal(w, torch.diag(torch.diagonal(w))):
        return None
    return torch.diagonal(w).clone()


def _rule_div(b: Builder, args, kwargs):
    """``x / y``: affine for a constant divisor; ``x * reciprocal(y)`` for a state-dependent one."""
    x = args[0]
    y = args[1] if len(args) > 1 else kwargs.get("other")
    if kwargs.get("rounding_mode") is not None:
        raise b.error("division with a rounding_mode is not supported")
    if not isinstance(y, Var):
        if isinstance(y, LiveParam):
            raise b.error("division by a trainable parameter is not supported")
        return b.affine_probe(operator.truediv, (x, y), {})
    shape = b.out_shape()
    r = _intermediate(b, lambda: b.elementwise("reciprocal", b.broadcast(y, shape)))
    if not isinstance(x, Var):
        return b.affine_probe(operator.mul, (x, r), {})
    x = b.broadcast(x, shape)
    var = b.emit("mul", (x.node, r.node), shape)
    b.check(var, b.value(x) * b.value(r))
    return var


def _intermediate(b: Builder, make: Callable[[], Var]) -> Var:
    """Emit nodes that have no traced value of their own (parts of one traced operation)."""
    saved = b.current
    b.current = None
    try:
        return make()
    finally:
        b.current = saved


def _int_power(b: Builder, x: Var, e: int) -> Var:
    """``x ** e`` for an integer ``e >= 1`` by repeated squaring (square and mul nodes)."""
    result, base = None, x
    while True:
        if e & 1:
            if result is None:
                result = base
            else:
                product = b.emit("mul", (result.node, base.node), x.shape)
                b.check(product, b.value(result) * b.value(base))
                result = product
        e >>= 1
        if not e:
            return result
        base = b.elementwise("square", base)


def _rule_pow(b: Builder, args, kwargs):
    """``x ** e`` for integer exponents: square / mul chains, and a reciprocal for negative ones."""
    x, e = args[0], args[1] if len(args) > 1 else kwargs.get("exponent")
    if not isinstance(x, Var):
        raise b.error("a constant raised to a state-dependent power is not supported")
    e = e.value if isinstance(e, ConstVal) else e
    if isinstance(e, torch.Tensor) and e.numel() == 1:
        e = e.item()
    if is_sym(e) or isinstance(e, bool) or not isinstance(e, int | float) or float(e) != int(e):
        raise b.error(f"power with exponent {e!r} is not supported (integer exponents only)")
    e = int(e)
    if e == 0:
        return _rule_const_like(b, args, kwargs)
    if e == 1:
        return x
    if e == 2:
        return b.elementwise("square", x)
    var = _intermediate(b, lambda: _int_power(b, x, abs(e)))
    if e < 0:
        base = var
        var = _intermediate(b, lambda: b.elementwise("reciprocal", base))
    b.check(var, b.value(var))  # against the traced value of the whole power
    return var


def _rule_linear_fn(b: Builder, args, kwargs):
    x = args[0]
    w = args[1] if len(args) > 1 else kwargs.get("weight")
    bias = args[2] if len(args) > 2 else kwargs.get("bias")
    return _emit_linear(b, x, _expr_of(b, w), _expr_of(b, bias) if bias is not None else None)


def _rule_matmul(b: Builder, args, kwargs):
    x, w = args[0], args[1]
    if isinstance(w, Var):
        raise b.error("matmul of two state-dependent tensors is not supported")
    if isinstance(w, LiveParam):
        return _emit_linear(b, x, Transpose(w.expr), None)
    return b.affine_probe(torch.matmul, (x, w), {})


def _expr_of(b: Builder, v: Any) -> Expr:
    if isinstance(v, LiveParam):
        return v.expr
    if isinstance(v, ConstVal) and isinstance(v.value, torch.Tensor):
        return Const(v.value)
    raise b.error("linear layer weights must be tensors")


def _emit_linear(b: Builder, x: Any, w: Expr, bias: Expr | None) -> Var:
    if not isinstance(x, Var) or len(x.shape) != 1:
        raise b.error("linear layers need a state-dependent input of shape [batch, features]")
    wv = w.evaluate(torch.float64, torch.device("cpu"), {})
    bv = bias.evaluate(torch.float64, torch.device("cpu"), {}) if bias is not None else None
    var = b.emit("affine", (x.node,), (wv.shape[0],), weights=(w,), bias=bias)
    val = b.value(x) @ wv.T + (bv if bv is not None else 0)
    b.check(var, val)
    return var


def _rule_const_like(b: Builder, args, kwargs):
    ref = b.expected()
    return ConstVal(ref[:1].detach().clone(), batched=True)


def _rule_identity(b: Builder, args, kwargs):
    return args[0]


def _rule_shape(b: Builder, args, kwargs):
    raise b.error("reading a tensor's shape inside the step function is not supported; use "
                  "reshape(-1, n), zeros_like, or indexing instead")


def _rule_getattr(b: Builder, args, kwargs):
    if args[1] in ("shape",):
        return _rule_shape(b, args, kwargs)
    if args[1] == "T" and isinstance(args[0], LiveParam):
        return LiveParam(Transpose(args[0].expr), args[0].value.T)
    raise b.error(f"attribute {args[1]!r} of a state-dependent tensor is not supported")


# ----------------------------------------------------------------------------- module rules
def _mod_linear(b: Builder, mod: nn.Linear, args, kwargs):
    return _emit_linear(b, args[0], Param(mod, "weight"), Param(mod, "bias") if mod.bias is not None else None)


def _mod_unary(op: str):
    return lambda b, mod, args, kwargs: b.elementwise(op, args[0])


def _mod_leaky(b: Builder, mod: nn.LeakyReLU, args, kwargs):
    x = args[0]
    saved = b.current
    b.current = None  # the relu is an intermediate node with no traced value of its own
    r = b.emit("relu", (x.node,), x.shape)
    b.check(r, torch.relu(b.value(x)))
    b.current = saved
    a = float(mod.negative_slope)
    eye = torch.eye(x.size, dtype=torch.float64)
    var = b.emit("affine", (x.node, r.node), x.shape, weights=(Const(a * eye), Const((1 - a) * eye)))
    b.check(var, a * b.value(x) + (1 - a) * b.value(r))
    return var


MODULE_RULES: dict[type, Callable[..., Any]] = {
    nn.Linear: _mod_linear,
    nn.LeakyReLU: _mod_leaky,
    nn.Identity: lambda b, mod, args, kwargs: args[0],
    nn.Flatten: lambda b, mod, args, kwargs: b.affine_probe(mod, args, {}),
    nn.Unflatten: lambda b, mod, args, kwargs: b.affine_probe(mod, args, {}),
}
"""Structural rules for leaf ``torch.nn`` modules, by type (the primitives' own come from their records)."""

_AFFINE_FUNCTIONS: list[Any] = [
    operator.getitem, operator.add, operator.sub, operator.neg, operator.pos, operator.iadd, operator.isub,
    torch.add, torch.sub, torch.subtract, torch.neg, torch.negative, torch.stack, torch.cat, torch.concat,
    torch.hstack, torch.vstack, torch.reshape, torch.flatten, torch.unsqueeze, torch.squeeze, torch.transpose,
    torch.permute, torch.sum, torch.mean, torch.narrow, torch.select, torch.index_select, torch.flip,
    torch.roll, torch.broadcast_to, torch.diff, torch.cumsum, torch.movedim, torch.tile, F.pad,
]
_AFFINE_METHODS = [
    "add", "sub", "neg", "reshape", "view", "flatten", "unsqueeze", "squeeze", "permute", "transpose",
    "expand", "expand_as", "sum", "mean", "narrow", "select", "index_select", "flip", "roll", "repeat",
    "tile", "movedim", "cumsum", "diff", "__getitem__", "view_as", "reshape_as",
]
FUNCTION_RULES: dict[Any, Callable[..., Any]] = {}
"""Structural rules for functions (keyed by the function) and tensor methods (keyed by ``.name``); the primitives'
own come from their records."""

for _f in _AFFINE_FUNCTIONS:
    FUNCTION_RULES[_f] = _rule_affine(_f)
for _m in _AFFINE_METHODS:
    FUNCTION_RULES["." + _m] = _rule_affine(lambda t, *a, _m=_m, **k: getattr(t, _m)(*a, **k))
for _f in (operator.mul, torch.mul, torch.multiply, ".mul", operator.imul):
    FUNCTION_RULES[_f] = _rule_mul
for _f in (operator.truediv, torch.div, torch.true_divide, ".div", ".true_divide", operator.itruediv):
    FUNCTION_RULES[_f] = _rule_div
for _f in (operator.pow, torch.pow, ".pow"):
    FUNCTION_RULES[_f] = _rule_pow
FUNCTION_RULES[F.linear] = _rule_linear_fn
for _f in (torch.matmul, operator.matmul, torch.mm, ".matmul", ".mm"):
    FUNCTION_RULES[_f] = _rule_matmul
for _f in (torch.zeros_like, torch.ones_like, torch.full_like, ".new_zeros", ".new_ones", ".new_full"):
    FUNCTION_RULES[_f] = _rule_const_like
for _f in (".to", ".float", ".double", ".contiguous", ".clone", ".type_as"):
    FUNCTION_RULES[_f] = _rule_identity
for _f in (".size", ".dim"):
    FUNCTION_RULES[_f] = _rule_shape
FUNCTION_RULES[builtins.getattr] = _rule_getattr

LIVE_OK = {_rule_linear_fn, _rule_matmul, _rule_getattr}


def capture_tables() -> tuple[dict[Any, Callable[..., Any]], dict[type, Callable[..., Any]]]:
    """``(function rules, module rules)``: the structural rules above joined with those every record of
    [`PRIMITIVES`][reachopt.primitives.PRIMITIVES] declares (read at each capture, so a primitive registered later is
    captured too).

    Raises:
        ValueError: a record claims an operation that a structural rule converts.
    """
    functions, modules = dict(FUNCTION_RULES), dict(MODULE_RULES)
    for rec in PRIMITIVES.values():
        for key, rule in ({key: None for key in rec.captures} | rec.capture_rules()).items():
            table = modules if isinstance(key, type) else functions
            if key in table:
                raise ValueError(f"primitive {rec.name!r} captures {key!r}, which another rule converts already")
            table[key] = rule or (_mod_unary(rec.name) if table is modules else _rule_unary(rec.name))
    return functions, modules

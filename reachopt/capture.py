"""Capture a torch module ``R^n -> R^m`` into a :class:`~reachopt.graph.Graph` of primitives.

The module is traced once with ``torch.fx``. Each traced operation is converted by a rule from the
tables below. Affine and structural operations (indexing, stack/cat, reshape, sums, constant
scaling, ...) are converted generically: the operation is applied to basis vectors to read off its
exact affine map, which is then checked against a concrete evaluation. Nonlinear operations become
primitive nodes. Anything else raises :class:`~reachopt.errors.UnsupportedOperationError` naming the
operation and the line of user code it came from.
"""

from __future__ import annotations

import builtins
import math
import operator
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import fx, nn

from .errors import UnsupportedOperationError
from .expr import Const, Expr, Param, Transpose
from .graph import Graph, Node

__all__ = ["capture"]

_SAMPLE_BATCH = 7  # an unusual batch size, so that batch mixing is detected


@dataclass(frozen=True)
class Var:
    """A value that depends on the input: a node of the graph under construction."""

    node: int
    shape: tuple[int, ...]

    @property
    def size(self) -> int:
        return math.prod(self.shape)


@dataclass(frozen=True)
class ConstVal:
    """A value fixed at capture time. ``batched`` ones were made from an input's shape."""

    value: Any
    batched: bool = False


@dataclass(frozen=True)
class LiveParam:
    """A trainable parameter read from the module (kept live, never copied)."""

    expr: Expr
    value: torch.Tensor


def capture(module: nn.Module, input_size: int) -> Graph:
    """Trace ``module`` (mapping ``[B, input_size]`` to ``[B, ...]``) into a simplified graph.

    Raises:
        UnsupportedOperationError: an operation has no primitive record (the message names the
            operation and where it came from), or the module cannot be traced.
    """
    tracer = fx.Tracer()
    tracer.record_stack_traces = True
    try:
        fx_graph = tracer.trace(module)
    except Exception as exc:  # torch.fx raises many types (TraceError, TypeError, ...)
        raise UnsupportedOperationError(
            f"could not trace {type(module).__name__} with torch.fx: {exc}. Step functions must be "
            "plain tensor code without data-dependent Python control flow."
        ) from exc
    gm = fx.GraphModule(module, fx_graph)
    builder = _Builder(module, input_size, _concrete_values(gm, module, input_size))
    graph = builder.run(fx_graph)
    return graph.simplified()


def _module_dtype(module: nn.Module) -> torch.dtype:
    for t in list(module.parameters()) + list(module.buffers()):
        if t.is_floating_point():
            return t.dtype
    return torch.get_default_dtype()


def _concrete_values(gm: fx.GraphModule, module: nn.Module, input_size: int) -> dict[str, Any]:
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(_SAMPLE_BATCH, input_size, generator=gen).to(_module_dtype(module))
    values: dict[str, Any] = {}

    class Recorder(fx.Interpreter):
        def run_node(self, n):
            out = super().run_node(n)
            values[n.name] = out
            return out

    with torch.no_grad():
        try:
            Recorder(gm).run(x)
        except Exception as exc:
            raise UnsupportedOperationError(
                f"evaluating {type(module).__name__} on a batch of shape {tuple(x.shape)} failed: {exc}"
            ) from exc
    return values


def _origin(n: fx.Node) -> str:
    trace = n.stack_trace or ""
    lines = [ln.strip() for ln in trace.strip().splitlines() if ln.strip().startswith("File")]
    torch_dir = os.path.dirname(torch.__file__)
    user = [ln for ln in lines if torch_dir not in ln]  # skip torch.fx's own frames
    where = (user or lines)[-1] if lines else "(no stack trace)"
    return f"fx node '{n.name}' ({n.op} {_target_name(n)}) at {where}"


def _target_name(n: fx.Node) -> str:
    t = n.target
    if isinstance(t, str):
        return t
    mod = getattr(t, "__module__", None) or ""
    return f"{mod}.{getattr(t, '__name__', repr(t))}".lstrip(".")


def _is_sym(v: Any) -> bool:
    return isinstance(v, Var | LiveParam)


def _flatten(tree: Any) -> list[Any]:
    out: list[Any] = []
    fx.node.map_aggregate(tree, lambda v: out.append(v) or v)
    return out


class _Builder:
    """Walks an fx graph and emits reachopt nodes."""

    def __init__(self, module: nn.Module, input_size: int, concrete: dict[str, Any]) -> None:
        self.module = module
        self.input_size = input_size
        self.concrete = concrete
        self.nodes: list[Node] = [Node(0, "input", (), input_size, origin="state input")]
        self.values: list[torch.Tensor] = []  # concrete flat value per node (float64)
        self.current: fx.Node | None = None

    # ----------------------------------------------------------------- emission helpers
    def error(self, msg: str) -> UnsupportedOperationError:
        where = _origin(self.current) if self.current is not None else "capture"
        return UnsupportedOperationError(f"{msg} -- {where}")

    def emit(self, op: str, inputs: tuple[int, ...], shape: tuple[int, ...], **kw) -> Var:
        idx = len(self.nodes)
        origin = _origin(self.current) if self.current is not None else ""
        self.nodes.append(Node(idx, op, inputs, math.prod(shape), origin=origin, **kw))
        return Var(idx, tuple(shape))

    def expected(self) -> torch.Tensor | None:
        v = self.concrete.get(self.current.name) if self.current is not None else None
        return v if isinstance(v, torch.Tensor) else None

    def check(self, var: Var, value: torch.Tensor) -> None:
        """Compare a new node's value on the sample batch with the traced module's value."""
        while len(self.values) < len(self.nodes):
            self.values.append(torch.empty(0))
        self.values[var.node] = value.reshape(_SAMPLE_BATCH, -1).to(torch.float64)
        ref = self.expected()
        if ref is None:
            return
        if tuple(ref.shape) != (_SAMPLE_BATCH, *var.shape):
            raise self.error(
                f"operation produced shape {tuple(ref.shape)}; expected a batch-first value of per-sample "
                f"shape {var.shape} (operations must act on each sample separately)"
            )
        ref64 = ref.to(torch.float64).reshape(_SAMPLE_BATCH, -1)
        tol = 1e-4 if ref.dtype != torch.float64 else 1e-9
        if not torch.allclose(self.values[var.node], ref64, rtol=tol, atol=tol):
            raise self.error("operation is not affine per sample (or mixes samples of the batch)")

    def value(self, var: Var) -> torch.Tensor:
        return self.values[var.node]

    # ----------------------------------------------------------------- main loop
    def run(self, fx_graph: fx.Graph) -> Graph:
        env: dict[str, Any] = {}
        self.values = [torch.empty(0)]
        x = self.concrete
        out_var = None
        for n in fx_graph.nodes:
            self.current = n
            args = fx.node.map_arg(n.args, lambda a: env[a.name])
            kwargs = fx.node.map_arg(n.kwargs, lambda a: env[a.name])
            if n.op == "placeholder":
                if env:
                    raise self.error("the module takes more than one tensor input")
                env[n.name] = Var(0, (self.input_size,))
                self.values[0] = x[n.name].to(torch.float64)
            elif n.op == "get_attr":
                env[n.name] = self.get_attr(n.target)
            elif n.op == "output":
                out_var = args[0]
            else:
                env[n.name] = self.convert(n, args, kwargs)
        self.current = None
        if not isinstance(out_var, Var):
            raise UnsupportedOperationError("the module's output does not depend on its input (or is not one tensor)")
        return Graph(self.nodes, out_var.node, self.input_size, out_var.shape)

    def get_attr(self, target: str) -> Any:
        owner_path, _, name = target.rpartition(".")
        owner = self.module.get_submodule(owner_path) if owner_path else self.module
        value = getattr(owner, name)
        if isinstance(value, nn.Parameter) and value.requires_grad:
            return LiveParam(Param(owner, name), value.detach())
        return ConstVal(value.detach() if isinstance(value, torch.Tensor) else value)

    def convert(self, n: fx.Node, args: tuple, kwargs: dict) -> Any:
        if n.op == "call_module":
            mod = self.module.get_submodule(n.target)
            rule = MODULE_RULES.get(type(mod))
            if rule is None:
                raise self.error(f"unsupported module {type(mod).__name__}")
            return rule(self, mod, args, kwargs)
        key = n.target if n.op == "call_function" else f".{n.target}"
        syms = [v for v in _flatten((args, kwargs)) if _is_sym(v)]
        if not syms:  # constant folding
            ref = self.concrete.get(n.name)
            batched = any(isinstance(v, ConstVal) and v.batched for v in _flatten((args, kwargs)))
            if batched and isinstance(ref, torch.Tensor) and ref.dim() > 0 and ref.shape[0] == _SAMPLE_BATCH:
                return ConstVal(ref[:1].detach().clone(), batched=True)  # stays one row per sample
            return ConstVal(ref.detach() if isinstance(ref, torch.Tensor) else ref)
        rule = FUNCTION_RULES.get(key)
        if rule is None:
            raise self.error(f"unsupported operation {_target_name(n)}")
        if any(isinstance(v, LiveParam) for v in syms) and rule not in _LIVE_OK:
            raise self.error(f"trainable parameter used in {_target_name(n)}; only linear layers, matmul "
                             "and F.linear may read trainable parameters")
        return rule(self, args, kwargs)

    # ----------------------------------------------------------------- generic affine probing
    def affine_probe(self, fn: Callable[..., Any], args: tuple, kwargs: dict) -> Any:
        """Read off the exact affine map of a linear/structural operation by evaluating it."""
        vars_ = []
        for v in _flatten((args, kwargs)):
            if isinstance(v, Var) and all(v.node != u.node for u in vars_):
                vars_.append(v)

        def call(batch: int, assign: dict[int, torch.Tensor]):
            def sub(v):
                if isinstance(v, Var):
                    return assign[v.node]
                if isinstance(v, ConstVal):
                    val = v.value
                    if isinstance(val, torch.Tensor) and val.is_floating_point():
                        val = val.to(torch.float64)
                    if v.batched:
                        val = val.expand(batch, *val.shape[1:])
                    return val
                return v

            a = fx.node.map_aggregate(args, sub)
            k = fx.node.map_aggregate(kwargs, sub)
            try:
                out = fn(*a, **k)
            except Exception as exc:
                raise self.error(f"probing the affine map failed: {exc}") from exc
            if not isinstance(out, torch.Tensor) or out.dim() == 0 or out.shape[0] != batch:
                raise self.error("operation does not keep the batch dimension first")
            return out

        zeros = {v.node: torch.zeros(1, *v.shape, dtype=torch.float64) for v in vars_}
        out0 = call(1, zeros)
        out_shape = tuple(out0.shape[1:])
        weights = []
        for v in vars_:
            d = v.size
            assign = {u.node: torch.zeros(d, *u.shape, dtype=torch.float64) for u in vars_}
            assign[v.node] = torch.eye(d, dtype=torch.float64).reshape(d, *v.shape)
            out = call(d, assign) - out0
            weights.append(out.reshape(d, -1).T.contiguous())
        bias = out0.reshape(-1)
        if len(vars_) == 1 and math.prod(out_shape) == vars_[0].size and not bool(bias.any()):
            eye = torch.eye(vars_[0].size, dtype=torch.float64)
            if torch.equal(weights[0], eye):  # pure reshape / identity: no new node
                var = Var(vars_[0].node, out_shape)
                self.check_shape(var)
                return var
        var = self.emit("affine", tuple(v.node for v in vars_), out_shape,
                        weights=tuple(Const(w) for w in weights),
                        bias=Const(bias) if bool(bias.any()) else None)
        val = sum(self.value(v) @ w.T for v, w in zip(vars_, weights, strict=True)) + bias
        self.check(var, val)
        return var

    def check_shape(self, var: Var) -> None:
        ref = self.expected()
        if ref is not None and tuple(ref.shape) != (_SAMPLE_BATCH, *var.shape):
            raise self.error(f"unexpected shape {tuple(ref.shape)} for per-sample shape {var.shape}")

    def broadcast(self, v: Any, shape: tuple[int, ...]) -> Any:
        """Broadcast a Var to a per-sample ``shape`` (an affine gather when needed)."""
        if not isinstance(v, Var) or v.shape == shape:
            return v
        saved = self.current
        self.current = None  # intermediate node: no reference value of its own
        out = self.affine_probe(lambda t: torch.broadcast_to(t, (t.shape[0], *shape)), (v,), {})
        self.current = saved
        return out

    def elementwise(self, op: str, x: Any, params: dict[str, torch.Tensor] | None = None) -> Var:
        """Emit a unary primitive node on a Var."""
        if not isinstance(x, Var):
            raise self.error(f"{op} expects a tensor that depends on the state")
        p = {k: Const(torch.broadcast_to(v.to(torch.float64), x.shape).reshape(-1)) for k, v in
             (params or {}).items()}
        var = self.emit(op, (x.node,), x.shape, params=p)
        from .bounds.primitives import PRIMITIVES

        pv = {k: e.value for k, e in p.items()}
        self.check(var, PRIMITIVES[op].forward(self.value(x), pv))
        return var


# ============================================================================ rules
def _out_shape(b: _Builder) -> tuple[int, ...]:
    ref = b.expected()
    if ref is None:
        raise b.error("cannot determine the output shape")
    return tuple(ref.shape[1:])


def _rule_affine(fn: Callable[..., Any]) -> Callable[..., Any]:
    return lambda b, args, kwargs: b.affine_probe(fn, args, kwargs)


def _rule_unary(op: str) -> Callable[..., Any]:
    return lambda b, args, kwargs: b.elementwise(op, args[0])


def _rule_mul(b: _Builder, args, kwargs):
    x, y = args[0], args[1]
    if isinstance(x, Var) and isinstance(y, Var):
        shape = _out_shape(b)
        x, y = b.broadcast(x, shape), b.broadcast(y, shape)
        if x.node == y.node:
            return b.elementwise("square", x)
        var = b.emit("mul", (x.node, y.node), shape)
        b.check(var, b.value(x) * b.value(y))
        return var
    return b.affine_probe(operator.mul, (x, y), {})


def _rule_div(b: _Builder, args, kwargs):
    if isinstance(args[1], Var):
        raise b.error("division by a state-dependent quantity is not supported")
    return b.affine_probe(operator.truediv, args, kwargs)


def _rule_pow(b: _Builder, args, kwargs):
    x, e = args[0], args[1] if len(args) > 1 else kwargs.get("exponent")
    e = e.value if isinstance(e, ConstVal) else e
    if isinstance(e, torch.Tensor) and e.numel() == 1:
        e = e.item()
    if e == 2:
        return b.elementwise("square", x)
    if e == 1:
        return x
    raise b.error(f"power with exponent {e!r} is not supported (only 1 and 2)")


def _limit(b: _Builder, v: Any, default: float) -> torch.Tensor:
    if v is None:
        return torch.tensor(default, dtype=torch.float64)
    if isinstance(v, ConstVal):
        v = v.value
    if _is_sym(v):
        raise b.error("clamp limits must be constants")
    return torch.as_tensor(v, dtype=torch.float64)


def _rule_clamp(b: _Builder, args, kwargs):
    x = args[0]
    lo = args[1] if len(args) > 1 else kwargs.get("min")
    hi = args[2] if len(args) > 2 else kwargs.get("max")
    shape = _out_shape(b)
    x = b.broadcast(x, shape)
    return b.elementwise("clamp", x, {"lo": _limit(b, lo, -math.inf), "hi": _limit(b, hi, math.inf)})


def _rule_hardtanh(b: _Builder, args, kwargs):
    lo = args[1] if len(args) > 1 else kwargs.get("min_val", -1.0)
    hi = args[2] if len(args) > 2 else kwargs.get("max_val", 1.0)
    return b.elementwise("clamp", args[0], {"lo": _limit(b, lo, -1.0), "hi": _limit(b, hi, 1.0)})


def _rule_minmax(which: str) -> Callable[..., Any]:
    def rule(b: _Builder, args, kwargs):
        x, c = args[0], args[1] if len(args) > 1 else kwargs.get("other")
        if isinstance(x, ConstVal):
            x, c = c, x
        if isinstance(c, Var):
            raise b.error(f"torch.{which} of two state-dependent tensors is not supported")
        x = b.broadcast(x, _out_shape(b))
        lim = _limit(b, c, 0.0)
        params = {"lo": lim, "hi": torch.tensor(math.inf)} if which == "maximum" else \
            {"lo": torch.tensor(-math.inf), "hi": lim}
        return b.elementwise("clamp", x, params)

    return rule


def _rule_linear_fn(b: _Builder, args, kwargs):
    x = args[0]
    w = args[1] if len(args) > 1 else kwargs.get("weight")
    bias = args[2] if len(args) > 2 else kwargs.get("bias")
    return _emit_linear(b, x, _expr_of(b, w), _expr_of(b, bias) if bias is not None else None)


def _rule_matmul(b: _Builder, args, kwargs):
    x, w = args[0], args[1]
    if isinstance(w, Var):
        raise b.error("matmul of two state-dependent tensors is not supported")
    if isinstance(w, LiveParam):
        return _emit_linear(b, x, Transpose(w.expr), None)
    return b.affine_probe(torch.matmul, (x, w), {})


def _expr_of(b: _Builder, v: Any) -> Expr:
    if isinstance(v, LiveParam):
        return v.expr
    if isinstance(v, ConstVal) and isinstance(v.value, torch.Tensor):
        return Const(v.value)
    raise b.error("linear layer weights must be tensors")


def _emit_linear(b: _Builder, x: Any, w: Expr, bias: Expr | None) -> Var:
    if not isinstance(x, Var) or len(x.shape) != 1:
        raise b.error("linear layers need a state-dependent input of shape [batch, features]")
    wv = w.evaluate(torch.float64, torch.device("cpu"), {})
    bv = bias.evaluate(torch.float64, torch.device("cpu"), {}) if bias is not None else None
    var = b.emit("affine", (x.node,), (wv.shape[0],), weights=(w,), bias=bias)
    val = b.value(x) @ wv.T + (bv if bv is not None else 0)
    b.check(var, val)
    return var


def _rule_const_like(b: _Builder, args, kwargs):
    ref = b.expected()
    return ConstVal(ref[:1].detach().clone(), batched=True)


def _rule_identity(b: _Builder, args, kwargs):
    return args[0]


def _rule_shape(b: _Builder, args, kwargs):
    raise b.error("reading a tensor's shape inside the step function is not supported; use "
                  "reshape(-1, n), zeros_like, or indexing instead")


def _rule_getattr(b: _Builder, args, kwargs):
    if args[1] in ("shape",):
        return _rule_shape(b, args, kwargs)
    if args[1] == "T" and isinstance(args[0], LiveParam):
        return LiveParam(Transpose(args[0].expr), args[0].value.T)
    raise b.error(f"attribute {args[1]!r} of a state-dependent tensor is not supported")


# ----------------------------------------------------------------------------- module rules
def _mod_linear(b: _Builder, mod: nn.Linear, args, kwargs):
    return _emit_linear(b, args[0], Param(mod, "weight"), Param(mod, "bias") if mod.bias is not None else None)


def _mod_unary(op: str):
    return lambda b, mod, args, kwargs: b.elementwise(op, args[0])


def _mod_hardtanh(b: _Builder, mod: nn.Hardtanh, args, kwargs):
    return b.elementwise("clamp", args[0], {"lo": torch.tensor(float(mod.min_val)),
                                            "hi": torch.tensor(float(mod.max_val))})


def _mod_leaky(b: _Builder, mod: nn.LeakyReLU, args, kwargs):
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
    nn.ReLU: _mod_unary("relu"),
    nn.Tanh: _mod_unary("tanh"),
    nn.Sigmoid: _mod_unary("sigmoid"),
    nn.Hardtanh: _mod_hardtanh,
    nn.ReLU6: lambda b, mod, args, kwargs: b.elementwise("clamp", args[0], {"lo": torch.tensor(0.0),
                                                                            "hi": torch.tensor(6.0)}),
    nn.LeakyReLU: _mod_leaky,
    nn.Identity: lambda b, mod, args, kwargs: args[0],
    nn.Flatten: lambda b, mod, args, kwargs: b.affine_probe(mod, args, {}),
    nn.Unflatten: lambda b, mod, args, kwargs: b.affine_probe(mod, args, {}),
}
"""Rules for leaf ``torch.nn`` modules, by type."""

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
"""Rules for functions (keyed by the function) and tensor methods (keyed by ``.name``)."""

for _f in _AFFINE_FUNCTIONS:
    FUNCTION_RULES[_f] = _rule_affine(_f)
for _m in _AFFINE_METHODS:
    FUNCTION_RULES["." + _m] = _rule_affine(lambda t, *a, _m=_m, **k: getattr(t, _m)(*a, **k))
for _op, _fs in {
    "relu": [torch.relu, F.relu, ".relu"],
    "tanh": [torch.tanh, F.tanh, ".tanh"],
    "sigmoid": [torch.sigmoid, F.sigmoid, ".sigmoid"],
    "sin": [torch.sin, ".sin"],
    "cos": [torch.cos, ".cos"],
    "abs": [torch.abs, operator.abs, ".abs", torch.absolute],
    "square": [torch.square, ".square"],
}.items():
    for _f in _fs:
        FUNCTION_RULES[_f] = _rule_unary(_op)
for _f in (operator.mul, torch.mul, torch.multiply, ".mul", operator.imul):
    FUNCTION_RULES[_f] = _rule_mul
for _f in (operator.truediv, torch.div, torch.true_divide, ".div", ".true_divide", operator.itruediv):
    FUNCTION_RULES[_f] = _rule_div
for _f in (operator.pow, torch.pow, ".pow"):
    FUNCTION_RULES[_f] = _rule_pow
for _f in (torch.clamp, torch.clip, ".clamp", ".clip"):
    FUNCTION_RULES[_f] = _rule_clamp
for _f in (F.hardtanh,):
    FUNCTION_RULES[_f] = _rule_hardtanh
FUNCTION_RULES[torch.maximum] = _rule_minmax("maximum")
FUNCTION_RULES[torch.minimum] = _rule_minmax("minimum")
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

_LIVE_OK = {_rule_linear_fn, _rule_matmul, _rule_getattr}

"""Capture a torch module ``R^n -> R^m`` into a [`Graph`][reachopt.graph.graph.Graph] of primitives.

The module is traced once with ``torch.fx``. Each traced operation is converted by a rule from the tables of
[`capture_tables`][reachopt.graph.capture_rules.capture_tables] (the structural rules and those the primitive
records declare). Affine and structural operations (indexing, stack/cat, reshape, sums, constant
scaling, ...) are converted generically: the operation is applied to basis vectors to read off its
exact affine map, which is then checked against a concrete evaluation. Nonlinear operations become
primitive nodes. Anything else raises [`UnsupportedOperationError`][reachopt.errors.UnsupportedOperationError] naming
the
operation and the line of user code it came from.
"""

from __future__ import annotations

import math
import os
import traceback
from collections.abc import Callable
from typing import Any

import torch
from torch import fx, nn

from ..errors import UnsupportedOperationError
from ..primitives import PRIMITIVES
from .capture_rules import LIVE_OK, capture_tables
from .expr import Const, Param
from .graph import Graph, Node
from .values import SAMPLE_BATCH, ConstVal, LiveParam, Var, flatten, is_sym

__all__ = ["capture"]


def capture(module: nn.Module, input_size: int) -> Graph:
    """Trace ``module`` (mapping ``[B, input_size]`` to ``[B, ...]``) into a simplified graph.

    Raises:
        UnsupportedOperationError: an operation has no primitive record (the message names the
            operation and where it came from), or the module cannot be traced.
    """
    tracer = _Tracer()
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


class _Tracer(fx.Tracer):
    """``torch.fx`` tracing that records each node's user frames (from the traced ``forward`` on) for error messages.

    Cheaper than ``record_stack_traces``, whose filtering imports ``torch._dynamo`` (about 2 s on first capture).
    """

    def create_node(self, *args, **kwargs):
        node = super().create_node(*args, **kwargs)
        if not node.stack_trace:
            frames = traceback.extract_stack()[:-1]
            first = next((i for i, f in enumerate(frames) if f.name == "forward"), None)
            if first is not None:
                node.stack_trace = "".join(traceback.format_list(frames[first:])).strip()
        return node


def _module_dtype(module: nn.Module) -> torch.dtype:
    for t in list(module.parameters()) + list(module.buffers()):
        if t.is_floating_point():
            return t.dtype
    return torch.get_default_dtype()


def _concrete_values(gm: fx.GraphModule, module: nn.Module, input_size: int) -> dict[str, Any]:
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(SAMPLE_BATCH, input_size, generator=gen).to(_module_dtype(module))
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


class _Builder:
    """Walks an fx graph and emits reachopt nodes."""

    def __init__(self, module: nn.Module, input_size: int, concrete: dict[str, Any]) -> None:
        self.module = module
        self.input_size = input_size
        self.concrete = concrete
        self.nodes: list[Node] = [Node(0, "input", (), input_size, origin="state input")]
        self.values: list[torch.Tensor] = []  # concrete flat value per node (float64)
        self.current: fx.Node | None = None
        self.functions, self.modules = capture_tables()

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
        self.values[var.node] = value.reshape(SAMPLE_BATCH, -1).to(torch.float64)
        ref = self.expected()
        if ref is None:
            return
        if tuple(ref.shape) != (SAMPLE_BATCH, *var.shape):
            raise self.error(
                f"operation produced shape {tuple(ref.shape)}; expected a batch-first value of per-sample "
                f"shape {var.shape} (operations must act on each sample separately)"
            )
        ref64 = ref.to(torch.float64).reshape(SAMPLE_BATCH, -1)
        tol = 1e-4 if ref.dtype != torch.float64 else 1e-9
        if not torch.allclose(self.values[var.node], ref64, rtol=tol, atol=tol):
            raise self.error("operation is not affine per sample (or mixes samples of the batch)")

    def value(self, var: Var) -> torch.Tensor:
        return self.values[var.node]

    def out_shape(self) -> tuple[int, ...]:
        """The per-sample shape of the traced operation's value."""
        ref = self.expected()
        if ref is None:
            raise self.error("cannot determine the output shape")
        return tuple(ref.shape[1:])

    @staticmethod
    def depends_on_state(v: Any) -> bool:
        """Whether a converted argument is a state-dependent tensor."""
        return isinstance(v, Var)

    def constant(self, v: Any, default: float, what: str) -> torch.Tensor:
        """A constant argument as a float64 tensor (``default`` for ``None``); an error naming ``what`` otherwise."""
        if v is None:
            return torch.tensor(default, dtype=torch.float64)
        if isinstance(v, ConstVal):
            v = v.value
        if is_sym(v):
            raise self.error(f"{what} must be constants")
        return torch.as_tensor(v, dtype=torch.float64)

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
            rule = self.modules.get(type(mod))
            if rule is None:
                raise self.error(f"unsupported module {type(mod).__name__}")
            return rule(self, mod, args, kwargs)
        key = n.target if n.op == "call_function" else f".{n.target}"
        syms = [v for v in flatten((args, kwargs)) if is_sym(v)]
        if not syms:  # constant folding
            ref = self.concrete.get(n.name)
            batched = any(isinstance(v, ConstVal) and v.batched for v in flatten((args, kwargs)))
            if batched and isinstance(ref, torch.Tensor) and ref.dim() > 0 and ref.shape[0] == SAMPLE_BATCH:
                return ConstVal(ref[:1].detach().clone(), batched=True)  # stays one row per sample
            return ConstVal(ref.detach() if isinstance(ref, torch.Tensor) else ref)
        rule = self.functions.get(key)
        if rule is None:
            raise self.error(f"unsupported operation {_target_name(n)}")
        if any(isinstance(v, LiveParam) for v in syms) and rule not in LIVE_OK:
            raise self.error(f"trainable parameter used in {_target_name(n)}; only linear layers, matmul "
                             "and F.linear may read trainable parameters")
        return rule(self, args, kwargs)

    # ----------------------------------------------------------------- generic affine probing
    def affine_probe(self, fn: Callable[..., Any], args: tuple, kwargs: dict) -> Any:
        """Read off the exact affine map of a linear/structural operation by evaluating it."""
        vars_ = []
        for v in flatten((args, kwargs)):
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
        if ref is not None and tuple(ref.shape) != (SAMPLE_BATCH, *var.shape):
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
        pv = {k: e.value for k, e in p.items()}
        self.check(var, PRIMITIVES[op].forward(self.value(x), pv))
        return var

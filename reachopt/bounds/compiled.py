"""Compiled kernels of one planned CROWN step: forward and vector-Jacobian product, compiled once, cached on disk.

Compiling the unrolled horizon is prohibitively slow (DESIGN.md section 7); here one step is compiled and called
for every step. Both kernels are traced from the [`CrownPlan`][reachopt.bounds.plan.CrownPlan] with ``make_fx``
into plain aten graphs (no autograd inside them: the backward is its own kernel, traced from
[`step_vjp`][reachopt.bounds.plan.step_vjp]) and compiled by Inductor with its C++ wrapper, so a call costs a few
microseconds of overhead beyond the arithmetic. Their weight input ``theta`` is the flat vector of the leaves of the
graph's weight expressions ([`LeafLayout`][reachopt.bounds.leaves.LeafLayout]): the kernels evaluate the expressions
and derive the plan's tensors themselves.

* ``forward(theta, lower, upper) -> (lower', upper')``;
* ``vjp(theta, lower, upper, g_lower, g_upper, acc) -> (g_lower_in, g_upper_in, acc + g_theta)``.

The weights (and the dynamics' constants) are an input, so parameter updates never recompile; the graph structure,
the primitives' arithmetic, the batch size and the dtype are constants of a kernel. A kernel is stored under a
digest of exactly those ([`kernel_key`][reachopt.bounds.compiled.kernel_key]: the plan's structure, the source of
the code it runs, shapes, dtype, torch version, CPU), in [`cache_dir`][reachopt.bounds.compiled.cache_dir]; a later
process with the same digest loads it in about a second instead of tracing and compiling. Editing a primitive (or
this stage's code) changes the digest, so a stale kernel is never loaded.
"""

from __future__ import annotations

import hashlib
import inspect
import os
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..errors import CompileError
from ..graph.graph import ConcreteGraph, ConcreteNode, Graph
from .leaves import LeafLayout
from .plan import CrownPlan, step_vjp

__all__ = ["StepKernels", "cache_dir", "compiled_step", "flat_weights", "kernel_key", "step_kernels"]

#: Inductor settings of both kernels: the C++ wrapper removes most of the per-call Python overhead; the CPU's
#: vector instruction sets are taken from what it reports (Inductor otherwise probes each one by building and
#: loading a library in a child Python process, seconds in every new process)
INDUCTOR_OPTIONS = {"cpp_wrapper": True, "cpp.vec_isa_ok": True}


def cache_dir() -> Path | None:
    """Where compiled kernels are stored: ``$REACHOPT_CACHE_DIR`` (empty: no disk cache), else
    ``$XDG_CACHE_HOME/reachopt/kernels`` or ``~/.cache/reachopt/kernels``."""
    env = os.environ.get("REACHOPT_CACHE_DIR")
    if env is not None:
        return Path(env) if env else None
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "reachopt" / "kernels"


@dataclass
class StepKernels:
    """The compiled forward and vector-Jacobian-product kernels of one step, for one batch size and dtype.

    Attributes:
        forward: ``(theta, lower, upper) -> [lower', upper']``.
        vjp: ``(theta, lower, upper, g_lower, g_upper, acc) -> [g_lower_in, g_upper_in, acc + g_theta]``.
        seconds: time spent tracing and compiling (or loading) both.
        loaded: whether both came from the disk cache.
    """

    _forward: object
    _vjp: object
    seconds: float = 0.0
    loaded: bool = False
    paths: list[Path] = field(default_factory=list)

    def forward(self, theta, lower, upper):
        """One step's bounds (no autograd)."""
        out = self._forward(theta, lower, upper)
        return out[0], out[1]

    def vjp(self, theta, lower, upper, g_lower, g_upper, acc):
        """One step's vector-Jacobian product, accumulated into ``acc``."""
        out = self._vjp(theta, lower, upper, g_lower, g_upper, acc)
        return out[0], out[1], out[2]


def step_kernels(graph: Graph, plan: CrownPlan, layout: LeafLayout, dtype: torch.dtype, device: torch.device,
                 rows: int) -> StepKernels:
    """Compile (or load from the disk cache) both kernels of ``plan`` on ``graph`` for ``rows`` boxes.

    The kernels take the flat leaf vector of ``layout`` (``theta``) and evaluate the weight expressions
    themselves.

    Raises:
        CompileError: Inductor could not compile a kernel (e.g. no C++ compiler); bound without ``compile``.
    """
    start = time.perf_counter()
    device = torch.device(device)
    theta = torch.zeros(sum(layout.numels), dtype=dtype, device=device)  # example inputs: distinct tensors
    box = [torch.zeros(rows, plan.input_size, dtype=dtype, device=device) for _ in range(2)]
    cot = [torch.zeros(rows, plan.output_size, dtype=dtype, device=device) for _ in range(2)]
    folder = cache_dir()
    key = kernel_key(plan, layout, dtype, device, rows)
    kernels, paths, loaded = [], [], True
    for kind, inputs in (("forward", [theta, *box]), ("vjp", [theta, *box, *cot, torch.zeros_like(theta)])):
        path = folder / f"{kind}-{key}.bin" if folder is not None else None
        kernel = _load(path)
        if kernel is None:
            loaded = False
            kernel = _compile(_kernel_function(graph, plan, layout, kind), inputs)
            _save(kernel, path)
        kernels.append(kernel)
        paths.append(path)
    return StepKernels(kernels[0], kernels[1], time.perf_counter() - start, loaded, [p for p in paths if p])


def kernel_key(plan: CrownPlan, layout: LeafLayout, dtype: torch.dtype, device: torch.device, rows: int) -> str:
    """Digest of what a compiled step depends on, computable without tracing it.

    The plan's structure and the weight expressions' structure, the source files of the code the kernels run
    (this stage's plan, leaves and compiler, the graph's expressions, every primitive class of the plan with its
    bases), dtype, device, batch size, torch's version, the CPU's vector instruction set, the Inductor options.
    """
    h = hashlib.sha256()
    h.update(repr((plan.nodes, plan.passes, plan.shapes, layout.signature, rows, str(dtype), torch.device(device).type,
                   torch.__version__, platform.machine(), torch.backends.cpu.get_cpu_capability(),
                   sorted(INDUCTOR_OPTIONS.items()))).encode())
    here = Path(__file__).parent
    files = {here / "plan.py", here / "leaves.py", here / "compiled.py", here.parent / "graph" / "expr.py",
             here.parent / "graph" / "graph.py"}
    for prim in plan.primitives.values():
        for cls in type(prim).__mro__[:-1]:
            source = inspect.getsourcefile(cls)
            if source is not None:
                files.add(Path(source))
    for path in sorted(files):
        h.update(path.name.encode() + path.read_bytes())
    return h.hexdigest()[:40]


def _kernel_function(graph: Graph, plan: CrownPlan, layout: LeafLayout, kind: str) -> Callable:
    """The function a kernel is traced from: one step on the leaf vector ``theta`` (forward or its VJP)."""

    def bounds(params, lo, up):
        return plan.bounds(plan.tensors(layout.concrete(graph, params[0])), lo, up)

    def forward(theta, lo, up):
        return list(bounds([theta], lo, up))

    def vjp(theta, lo, up, g_lo, g_up, acc):
        g_l, g_u, (g_theta,) = step_vjp(bounds, [theta], lo, up, g_lo, g_up)
        return [g_l, g_u, acc + g_theta]

    return forward if kind == "forward" else vjp


def _compile(fn: Callable, inputs: list[torch.Tensor]):
    """Trace ``fn`` into an aten graph and compile it with Inductor."""
    from torch._inductor import standalone_compile
    from torch.fx.experimental.proxy_tensor import make_fx

    with torch.no_grad():
        gm = make_fx(fn, tracing_mode="fake")(*inputs)
    try:
        return standalone_compile(gm, inputs, dynamic_shapes="from_example_inputs",
                                  options={"config_patches": dict(INDUCTOR_OPTIONS)})
    except Exception as exc:
        raise CompileError(f"Inductor could not compile the CROWN step ({type(exc).__name__}: {exc}); "
                           "bound without compiling (compile=False, --compile off)") from exc


def _load(path: Path | None):
    """The kernel stored at ``path``, or ``None`` (absent, or unreadable: then it is removed)."""
    if path is None or not path.exists():
        return None
    from torch._inductor import CompiledArtifact, config

    try:
        with config.patch(INDUCTOR_OPTIONS):
            return CompiledArtifact.load(path=str(path), format="binary")
    except Exception:
        path.unlink(missing_ok=True)
        return None


def _save(kernel, path: Path | None) -> None:
    """Store a compiled kernel atomically (a concurrent reader never sees half a file)."""
    if path is None:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    kernel.save(path=str(tmp), format="binary")
    os.replace(tmp, path)


# ---------------------------------------------------------------- torch.compile of any one-step function
StepFn = Callable[[ConcreteGraph, torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]


def flat_weights(concrete: ConcreteGraph) -> list[torch.Tensor]:
    """All weight and bias tensors of a concrete graph, in node order."""
    out: list[torch.Tensor] = []
    for n in concrete.nodes:
        out.extend(n.weights)
        if n.bias is not None:
            out.append(n.bias)
    return out


def _rebuild(template: ConcreteGraph, weights: list[torch.Tensor]) -> ConcreteGraph:
    it = iter(weights)
    nodes = []
    for n in template.nodes:
        w = tuple(next(it) for _ in n.weights)
        b = next(it) if n.bias is not None else None
        nodes.append(ConcreteNode(n.index, n.op, n.inputs, n.size, w, b, n.params, n.primitive, n.exact_from_input))
    return ConcreteGraph(nodes, template.output, template.needs_bounds, template.dtype, template.device)


def compiled_step(
    graph: Graph, fn: StepFn, dtype: torch.dtype, device: torch.device
) -> Callable[[list[torch.Tensor], torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]:
    """``step(weights, lower, upper)`` computing ``fn`` on ``graph`` with ``torch.compile``, once per graph, dtype
    and device (``IBP(compile=True)``; compiled CROWN uses [`step_kernels`][reachopt.bounds.compiled.step_kernels]).

    The first call compiles; later calls, and later ``reach`` calls on the same loop, reuse the compiled code.
    """
    key = (fn.__module__, fn.__qualname__, dtype, torch.device(device))
    cache = graph.cache.setdefault("compiled", {})
    if key not in cache:
        template = graph.materialize(dtype, device)

        def step(weights, lower, upper):
            return fn(_rebuild(template, weights), lower, upper)

        cache[key] = torch.compile(step, dynamic=False)
    return cache[key]

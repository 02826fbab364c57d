"""Compiled kernels of one planned CROWN step: forward and backward, compiled once, cached on disk.

Compiling the unrolled horizon is prohibitively slow (DESIGN.md section 7); here one step is compiled and called
for every step. The step and its vector-Jacobian product are traced together from the
[`CrownPlan`][reachopt.bounds.plan.CrownPlan] with ``make_fx`` into one plain aten graph, which
[`split_joint`][reachopt.bounds.partition.split_joint] splits into two kernels, compiled by Inductor with its C++
wrapper:

* ``forward(theta, lower, upper) -> [lower', upper', *residuals]``: the bounds, and what the backward reads (one
  flat buffer per dtype, [`pack_residuals`][reachopt.bounds.partition.pack_residuals]);
* ``backward(*residuals, theta, lower, upper, g_lower, g_upper, acc) -> [g_lower_in, g_upper_in, acc + g_theta]``.

A kernel whose intermediate buffers fit in ``STACK_BYTES`` keeps them in
arrays on the C++ stack (Inductor's stack-allocating wrapper) instead of one heap tensor per buffer: a step has
hundreds of small buffers, and creating and freeing their tensor handles took most of a call (``perf``: the
arithmetic was about 7 %), so the unicycle's forward call falls from about 180 to about 24 microseconds. Larger
batches keep one memory pool per call.

Their weight input ``theta`` is the flat vector of the leaves of the graph's weight expressions
([`LeafLayout`][reachopt.bounds.leaves.LeafLayout]): the kernels evaluate the expressions and derive the plan's
tensors themselves. The weights (and the dynamics' constants) are an input, so parameter updates never recompile;
the graph structure, the primitives' arithmetic, the batch size and the dtype are constants of a kernel. Both are
stored under a digest of exactly those ([`kernel_key`][reachopt.bounds.compiled.kernel_key]: the plan's and the
expressions' structure, the source of the code they run, shapes, dtype, torch version, CPU) in
[`cache_dir`][reachopt.bounds.compiled.cache_dir], with the C++ libraries Inductor built for them
([`inductor_cache`][reachopt.bounds.compiled.inductor_cache]); a later process with the same digest loads them in
a few seconds instead of tracing and compiling. Editing a primitive (or this stage's code) changes the digest, so a
stale kernel is never loaded.
"""

from __future__ import annotations

import hashlib
import inspect
import os
import platform
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch.fx.experimental.proxy_tensor import make_fx

from ..errors import CompileError
from ..graph.graph import ConcreteGraph, ConcreteNode, Graph
from . import plan as plan_module
from .compile_worker import cancel_worker, finish_worker, start_worker
from .inductor_patches import MAX_STACK_BYTES, Settings, ours
from .leaves import LeafLayout
from .partition import pack_residuals, split_joint
from .plan import CrownPlan

__all__ = ["STACK_BYTES", "StepKernels", "cache_dir", "compiled_step", "flat_weights", "inductor_cache", "kernel_key",
           "step_kernels", "traced_step"]

#: Inductor settings of both kernels: the C++ wrapper removes most of the per-call Python overhead; one memory
#: pool per call instead of one allocation per buffer; small matrix products inlined as fused loops (below); the
#: CPU's base vector instruction set taken from what it reports, unprobed (see
#: [reachopt.bounds.inductor_patches][]); no precompiled C++ headers: building Inductor's (hundreds of MB, once per
#: machine and compiler flags) took 13-34 s of a first compile on a fresh install, and loading a stored kernel
#: built one more (8 s) for a header it never includes; without them each kernel's ``g++`` parses the headers
#: itself, about 5 s more per kernel, in parallel (see ``benchmarks/bench_compile_first_call.py``)
INDUCTOR_OPTIONS = {"cpp_wrapper": True, "memory_planning": True, "cpp.vec_isa_ok": True,
                    "cpp_cache_precompile_headers": False, "post_grad_fusion_options": {"decompose_mm_pass": {}}}
#: matrix products up to this many rows (and batch entries) ...
INLINE_ROWS = 8192
#: ... and this many columns and inner size are computed by Inductor's own fused loops rather than by a call to
#: the BLAS library per product: at these sizes the call costs several microseconds, the arithmetic far less
INLINE_COLUMNS = 256
#: kernels of at least this many boxes (partitions of ``X_0``) inline only products of up to ``INLINE_ROWS_MANY``
#: rows and batch entries: there the BLAS call is shared by many boxes, and Inductor's loops over batched
#: products are slower than it (measured: 64 cells 20-26 % faster, 8 cells 11-20 %; 2-4 cells are faster
#: inlined)
MANY_BOXES = 8
INLINE_ROWS_MANY = 16
#: a kernel whose buffers (all non-view values of its graph, an upper bound) take at most this many bytes keeps them
#: on the C++ stack of the calling thread: well inside glibc's default thread and main-thread stacks (8 MiB) and
#: CPython's macOS thread stacks (16 MiB); a thread started with a stack smaller than this must not call kernels
STACK_BYTES = MAX_STACK_BYTES


def cache_dir() -> Path | None:
    """Where compiled kernels are stored: ``$REACHOPT_CACHE_DIR`` (empty: no disk cache), else
    ``$XDG_CACHE_HOME/reachopt/kernels`` or ``~/.cache/reachopt/kernels``."""
    env = os.environ.get("REACHOPT_CACHE_DIR")
    if env is not None:
        return Path(env) if env else None
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "reachopt" / "kernels"


@contextmanager
def inductor_cache() -> Iterator[Path | None]:
    """Inductor's own cache (generated sources, compiled libraries, test builds) in ``cache_dir() / "inductor"``
    while one of our kernels is compiled or loaded; yields that folder (``None``: no disk cache, Inductor's
    default is kept).

    A stored kernel ([`StepKernels`][reachopt.bounds.compiled.StepKernels]) holds Inductor's generated code, not
    the library built from it: loading it looks the library up in Inductor's cache, by default under the system's
    temporary folder, and builds it again (about 25 s) when that folder was emptied, e.g. by a reboot. Kept next
    to the kernels, the libraries last as long as they do.
    """
    folder = cache_dir()
    if folder is None:
        yield None
        return
    target = folder / "inductor"
    target.mkdir(parents=True, exist_ok=True)
    saved = os.environ.get("TORCHINDUCTOR_CACHE_DIR")
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = str(target)
    try:
        yield target
    finally:
        if saved is None:
            os.environ.pop("TORCHINDUCTOR_CACHE_DIR", None)
        else:
            os.environ["TORCHINDUCTOR_CACHE_DIR"] = saved


@dataclass
class StepKernels:
    """The compiled forward and backward kernels of one step, for one batch size and dtype.

    Attributes:
        seconds: time spent tracing and compiling (or loading) both.
        loaded: whether both came from the disk cache.
        paths: where they are stored.
    """

    _forward: object
    _backward: object
    seconds: float = 0.0
    loaded: bool = False
    paths: list[Path] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._forward, self._backward = _direct(self._forward), _direct(self._backward)

    def forward(self, theta, lower, upper) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
        """One step's bounds and the residuals its backward reads: ``(lower', upper', residuals)``."""
        out = self._forward([theta, lower, upper])
        return out[0], out[1], out[2:]

    def vjp(self, residuals, theta, lower, upper, g_lower, g_upper, acc):
        """One step's vector-Jacobian product ``(g_lower_in, g_upper_in, acc + g_theta)``."""
        out = self._backward([*residuals, theta, lower, upper, g_lower, g_upper, acc])
        return out[0], out[1], out[2]


def _direct(artifact) -> Callable[[list[torch.Tensor]], list[torch.Tensor]]:
    """``call(inputs)`` of a compiled kernel, without the generic wrapper around Inductor's code when possible.

    The artifact's runtime wrapper (AOT autograd's) replays input mutations and output aliases and switches grad
    mode; the kernels here mutate nothing and run outside autograd, so their compiled graph
    (an Inductor ``CompiledFxGraph``) is called directly, saving tens of microseconds per call. The first call
    goes through the artifact itself (one-off set-up). Falls back to the artifact when the graph is not found.
    Outputs are copied: those of a stack-allocating kernel live in buffers that its next call overwrites.
    """
    from torch._inductor.output_code import CompiledFxGraph

    stack, seen, found = [getattr(artifact, "_compiled_fn", None)], set(), None
    while stack and found is None:
        f = stack.pop()
        if f is None or id(f) in seen:
            continue
        seen.add(id(f))
        if isinstance(f, CompiledFxGraph) and callable(getattr(f, "current_callable", None)):
            found = f
            break
        stack.append(getattr(f, "__wrapped__", None))
        for cell in getattr(f, "__closure__", None) or ():
            try:
                stack.append(cell.cell_contents)
            except ValueError:  # an empty cell
                continue
    state = {"first": True}

    def call(inputs: list[torch.Tensor]) -> list[torch.Tensor]:
        if found is None or state["first"]:
            state["first"] = False
            out = artifact(*inputs)
        else:
            out = found.current_callable(inputs)
        # a stack-allocating kernel returns views of its thread-local output buffers, which its next call
        # overwrites: every output is copied out (a few microseconds)
        return [t.clone() for t in out]

    return call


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
    folder = cache_dir()
    key = kernel_key(plan, layout, dtype, device, rows)
    paths = [folder / f"{kind}-{key}.bin" if folder is not None else None for kind in ("forward", "backward")]
    fwd, bwd = _load(paths[0]), _load(paths[1])
    loaded = fwd is not None and bwd is not None
    if not loaded:
        # the forward is traced and compiled by a second process (if any) while this one does the backward
        job = {"graph": graph, "plan": plan, "layout": layout, "dtype": dtype, "device": str(device), "rows": rows,
               "threads": torch.get_num_threads()}  # Inductor specialises a kernel on the thread count
        worker = start_worker(_forward_job, job, paths[0])
        try:
            traced = traced_step(graph, plan, layout, dtype, device, rows)
            bwd = _inductor(*traced["backward"])
            fwd = finish_worker(worker, _load)
        finally:
            cancel_worker(worker)
        if fwd is None:  # no second process, or it failed: compile the forward here
            fwd = _inductor(*traced["forward"])
            _save(fwd, paths[0])
        _save(bwd, paths[1])
    return StepKernels(fwd, bwd, time.perf_counter() - start, loaded, [p for p in paths if p])


def traced_step(graph: Graph, plan: CrownPlan, layout: LeafLayout, dtype: torch.dtype, device: torch.device,
                rows: int) -> dict[str, tuple]:
    """Both kernels of a step traced and prepared for Inductor: ``{"forward": (graph, inputs, on_stack, rows),
    "backward": (...)}`` (the arguments of the compiler; tracing is deterministic, so any process gets the same)."""
    n, m = plan.input_size, plan.output_size
    # example inputs (distinct tensors: Inductor must not assume that two inputs alias)
    primals = [torch.zeros(sum(layout.numels), dtype=dtype, device=device),
               *(torch.zeros(rows, n, dtype=dtype, device=device) for _ in range(2))]
    tangents = [*(torch.zeros(rows, m, dtype=dtype, device=device) for _ in range(2)), torch.zeros_like(primals[0])]
    with torch.no_grad():
        joint = make_fx(_joint_function(graph, plan, layout), tracing_mode="fake")(*primals, *tangents)
    gm_fwd, gm_bwd, n_residuals = split_joint(joint, len(primals), 2)
    n_packed = pack_residuals(gm_fwd, gm_bwd, 2, n_residuals)
    # the forward's packed residuals are flat contiguous buffers: their layout is known before compiling it
    holders = [h.meta["val"] for h in gm_bwd.graph.nodes if h.op == "placeholder"][:n_packed]
    residuals = [torch.zeros(r.shape, dtype=r.dtype, device=device) for r in holders]
    return {"forward": (gm_fwd, primals, _prepare(gm_fwd), rows),
            "backward": (gm_bwd, [*residuals, *primals, *tangents], _prepare(gm_bwd), rows)}


def _forward_job(job: dict) -> None:
    """What the second process runs ([`start_worker`][reachopt.bounds.compile_worker.start_worker]): trace the
    step, compile its forward kernel, store it at ``job["output"]``."""
    traced = traced_step(job["graph"], job["plan"], job["layout"], job["dtype"], torch.device(job["device"]),
                         job["rows"])
    _save(_inductor(*traced["forward"]), Path(job["output"]))


def kernel_key(plan: CrownPlan, layout: LeafLayout, dtype: torch.dtype, device: torch.device, rows: int) -> str:
    """Digest of what a compiled step depends on, computable without tracing it.

    The plan's structure and the weight expressions' structure, the source files of the code the kernels run
    (this stage's plan, leaves, partition and compiler, the graph's expressions, every primitive class of the plan
    with its bases), dtype, device, batch size, torch's version, the CPU's vector instruction set, the Inductor
    options and this module's and the plan's size thresholds.
    """
    h = hashlib.sha256()
    h.update(repr((plan.nodes, plan.passes, sorted(plan.groups.items()), plan.shapes, layout.signature, rows,
                   str(dtype), torch.device(device).type,
                   torch.__version__, platform.machine(), torch.backends.cpu.get_cpu_capability(),
                   sorted(INDUCTOR_OPTIONS.items()), INLINE_ROWS, INLINE_COLUMNS, MANY_BOXES, INLINE_ROWS_MANY,
                   STACK_BYTES, plan_module.FACTORED_MIN)).encode())
    here = Path(__file__).parent
    files = {here / "plan.py", here / "leaves.py", here / "partition.py", here / "compiled.py",
             here / "inductor_patches.py",
             here.parent / "graph" / "expr.py", here.parent / "graph" / "graph.py"}
    for prim in plan.primitives.values():
        for cls in type(prim).__mro__[:-1]:
            source = inspect.getsourcefile(cls)
            if source is not None:
                files.add(Path(source))
    for path in sorted(files):
        h.update(path.name.encode() + path.read_bytes())
    return h.hexdigest()[:40]


def _joint_function(graph: Graph, plan: CrownPlan, layout: LeafLayout) -> Callable:
    """``(theta, lower, upper, g_lower, g_upper, acc) -> [lower', upper', g_lower_in, g_upper_in, acc + g_theta]``:
    one step on the leaf vector ``theta`` and its vector-Jacobian product, to be traced and split."""

    def bounds(params, lo, up):
        return plan.bounds(plan.tensors(layout.concrete(graph, params[0])), lo, up)

    def joint(theta, lo, up, g_lo, g_up, acc):
        with torch.enable_grad():
            th, l, u = (x.detach().requires_grad_(True) for x in (theta, lo, up))
            out = bounds([th], l, u)
            grads = torch.autograd.grad(out, (l, u, th), (g_lo, g_up), allow_unused=True)
        g_l, g_u, g_th = (torch.zeros_like(x) if gr is None else gr for gr, x in zip(grads, (l, u, th), strict=True))
        return [out[0].detach(), out[1].detach(), g_l, g_u, acc + g_th]

    return joint


def _prepare(gm: torch.fx.GraphModule) -> bool:
    """Rewrite ``gm`` for Inductor (in place) and decide whether its buffers go on the stack (``STACK_BYTES``)."""
    _split_baddbmm(gm)
    return _buffer_bytes(gm) <= STACK_BYTES


def _inductor(gm: torch.fx.GraphModule, inputs: list[torch.Tensor], on_stack: bool, rows: int = 1):
    """Compile a prepared aten graph of ``rows`` boxes with Inductor (small matrix products inlined, see
    ``INLINE_ROWS`` and ``MANY_BOXES``; buffers on the stack if ``on_stack``)."""
    from torch._inductor import standalone_compile

    options = dict(INDUCTOR_OPTIONS)
    if on_stack:  # the stack arrays are the memory plan
        options.update({"memory_planning": False, "aot_inductor.allow_stack_allocation": True})
    settings = Settings(on_stack, INLINE_ROWS if rows < MANY_BOXES else INLINE_ROWS_MANY, INLINE_COLUMNS)
    try:
        with ours(settings), inductor_cache():
            return standalone_compile(gm, inputs, dynamic_shapes="from_example_inputs",
                                      options={"config_patches": options})
    except Exception as exc:  # any compiler failure becomes one clear error
        raise CompileError(f"Inductor could not compile the CROWN step ({type(exc).__name__}: {exc}); "
                           "bound without compiling (compile=False, --compile off)") from exc


def _buffer_bytes(gm: torch.fx.GraphModule) -> int:
    """Bytes of every value of ``gm`` that is not a view (at least what its compiled buffers take)."""
    total = 0
    for node in gm.graph.nodes:
        val = node.meta.get("val")
        if node.op == "call_function" and isinstance(val, torch.Tensor) and not getattr(node.target, "is_view", False):
            total += val.numel() * val.element_size()
    return total


def _split_baddbmm(gm: torch.fx.GraphModule) -> None:
    """``baddbmm(x, a, b)`` -> ``x + bmm(a, b)`` in place, so that the product can be inlined too."""
    aten = torch.ops.aten
    for node in list(gm.graph.nodes):
        if node.op == "call_function" and node.target is aten.baddbmm.default and not node.kwargs:
            with gm.graph.inserting_before(node):
                product = gm.graph.call_function(aten.bmm.default, (node.args[1], node.args[2]))
                total = gm.graph.call_function(aten.add.Tensor, (node.args[0], product))
            product.meta["val"] = total.meta["val"] = node.meta.get("val")
            node.replace_all_uses_with(total)
            gm.graph.erase_node(node)
    gm.recompile()


def _load(path: Path | None):
    """The kernel stored at ``path``, or ``None`` (absent, or unreadable: then it is removed)."""
    if path is None or not path.exists():
        return None
    from torch._inductor import CompiledArtifact, config

    try:
        with config.patch(INDUCTOR_OPTIONS), ours(), inductor_cache():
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
    try:
        kernel.save(path=str(tmp), format="binary")
        os.replace(tmp, path)
    except BaseException:  # a full disk or an interrupt: no half-written kernel is left in the cache
        tmp.unlink(missing_ok=True)
        raise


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
        nodes.append(ConcreteNode(n.index, n.op, n.inputs, n.size, w, b, n.params, n.primitive, n.interval_suffices))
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

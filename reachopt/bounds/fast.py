"""The fast CROWN path: planned steps outside autograd, and the gradient of a whole reach computed at once.

Recording autograd through every operation of every CROWN step costs more than the bounds themselves (thousands
of tiny nodes per epoch). Here each step of a reach runs the [`CrownPlan`][reachopt.bounds.plan.CrownPlan] without
recording (eagerly, or through compiled kernels from [`reachopt.bounds.compiled`][reachopt.bounds.compiled]), and
two small autograd functions carry the gradient:

* every step is one node whose backward maps the cotangent of its output box to its input box;
* one head node, an input of every step, returns the gradient of the weights the steps read after all steps.

[`FastCrown.tube`][reachopt.bounds.fast.FastCrown.tube] runs a whole tube as a single autograd node instead (what
``reach`` uses), which saves the per-step bookkeeping.

How the backward is computed (both are the exact derivative of the same bounds, tested against autograd of the
reference [`crown_bounds`][reachopt.bounds.crown.crown_bounds]; the per-step product is
[`step_vjp`][reachopt.bounds.plan.step_vjp]):

* **batched** (eager, few rows): at the first step backward, every step's state Jacobian is computed over the
  stacked input boxes of *all* steps, so the per-step backward is a ``[2m] x [2m, 2n]`` product; the head then
  takes the weights' vector-Jacobian product over all steps at once. For outputs of ``sweep_outputs`` or more
  coordinates (or many rows) both come from [`StepJacobian`][reachopt.bounds.jacobian.StepJacobian]'s single
  sweep, which does not carry ``2m`` cotangents through the per-box coefficients; otherwise one pass of the plan
  under autograd is recorded, backpropagated with the ``2m`` one-hot output cotangents side by side
  (``is_grads_batched``), and kept for the weights' product. Operation count: a few backward walks instead of one
  per step, which is what eager execution pays for. (Should autograd's batched backward fail for an operation,
  the Jacobians come from rows replicated once per output coordinate instead.)
* **sequential** (compiled kernels, or many rows, e.g. partitions with many cells): each step backward runs one
  vector-Jacobian product of its step and accumulates the weights' gradient; the head returns the sum. This is
  the cheapest in arithmetic.
* **recorded** (an eager tube that would go sequential): with many rows the batched pass would cost ``2m``
  times the backward arithmetic, and one vector-Jacobian product per step would compute every step once more; so
  each step runs under autograd in the forward instead, reading the previous step's recorded output, and the
  backward is one walk of that chain (one autograd call for the whole tube, no recomputation).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import torch
from torch.autograd.function import once_differentiable

from ..graph.graph import Graph
from .jacobian import StepJacobian
from .leaves import LeafLayout
from .plan import CrownPlan, batchable_derivatives, step_vjp

__all__ = ["FastCrown", "crown_plan", "leaf_layout"]

Bounds = tuple[torch.Tensor, torch.Tensor]


def crown_plan(graph: Graph) -> CrownPlan:
    """The [`CrownPlan`][reachopt.bounds.plan.CrownPlan] of a captured graph (built once, kept in ``graph.cache``)."""
    if "crown_plan" not in graph.cache:
        graph.cache["crown_plan"] = CrownPlan(graph.materialize(torch.float64, "cpu"))
    return graph.cache["crown_plan"]


class FastCrown:
    """Fast CROWN steps on one captured graph, dtype and device; eager, or through compiled kernels.

    Eager steps read the plan's per-epoch tensors ([`CrownPlan.tensors`][reachopt.bounds.plan.CrownPlan.tensors]),
    derived once per reach; compiled steps read the flat vector of the weight expressions' leaves
    ([`LeafLayout`][reachopt.bounds.leaves.LeafLayout]) and derive the rest inside the kernel.

    Args:
        graph: the captured one-step graph.
        dtype, device: of the boxes and weights.
        compile: run the steps through kernels compiled once per batch size
            ([`reachopt.bounds.compiled.step_kernels`][reachopt.bounds.compiled.step_kernels]).
    """

    #: the eager backward uses the batched pass while its arithmetic per step, ``2 x output size x boxes per step x``
    #: [`box_coefficients`][reachopt.bounds.plan.CrownPlan] of the plan, stays at most this: beyond it, recording
    #: each step in the forward costs less than ``2m`` cotangents per box (measured on 2 cores: the crossover is
    #: between 4 and 8 boxes for the quadrotor, about 490,000 and 980,000 here, and near 16 for the unicycle, 420,000)
    batched_work: int = 500_000
    #: ... and while the pass's coefficients over all steps (the same product with every step's boxes) stay at most
    #: this many elements (memory: 128 MiB in float32)
    batched_elements: int = 32 * 2**20
    #: the batched backward takes the Jacobians and the weights' product from
    #: [`StepJacobian`][reachopt.bounds.jacobian.StepJacobian] (one sweep instead of autograd's ``2m`` cotangents)
    #: for outputs of at least this many coordinates, or over at least ``sweep_rows`` rows (measured on 2 cores,
    #: time of Jacobians + weights' product against autograd's: quadrotor, 6 coordinates, 0.32-0.87x at 5-320 rows;
    #: unicycle, 3 coordinates, 1.06x at 5 rows, 0.99x at 20, 0.86-0.89x at 80-320; linear plants with ReLU
    #: policies at 20 rows: 0.99-1.23x for 2-3 coordinates, 0.92-0.95x for 4, 0.54-0.88x for 5-8)
    sweep_outputs: int = 4
    sweep_rows: int = 64
    #: ... and the batched choice above counts the sweep's arithmetic per box as this many cotangents' (measured:
    #: the quadrotor's batched and recorded epochs cross between 12 and 16 boxes per step with the sweep, between 4
    #: and 8 without it)
    sweep_work: int = 4

    def __init__(self, graph: Graph, dtype: torch.dtype, device: torch.device | str, compile: bool = False) -> None:
        self.graph = graph
        self.plan = crown_plan(graph)
        self.dtype, self.device = dtype, torch.device(device)
        self.compile = bool(compile)
        self.layout = leaf_layout(graph) if self.compile else None
        self._kernels: dict[int, object] = {}

    def sweeps(self, rows: int) -> bool:
        """Whether a batched backward over ``rows`` rows uses the sweep (see ``sweep_outputs``)."""
        return self.plan.elementwise and (self.plan.output_size >= self.sweep_outputs or rows >= self.sweep_rows)

    def kernels(self, rows: int):
        """The compiled kernels for batches of ``rows`` boxes (compiled or loaded on first use)."""
        if rows not in self._kernels:
            from .compiled import step_kernels

            self._kernels[rows] = step_kernels(self.graph, self.plan, self.layout, self.dtype, self.device, rows)
        return self._kernels[rows]

    def parameters(self) -> list[torch.Tensor]:
        """What the steps of one reach read: the leaf vector (compiled) or the plan's tensors (eager)."""
        if self.compile:
            return [self.layout.vector(self.dtype, self.device)]
        return self.plan.tensors(self.graph.materialize(self.dtype, self.device))

    def stepper(self) -> Callable[[torch.Tensor, torch.Tensor], Bounds]:
        """``step(lower, upper) -> (lower, upper)`` for one reach: the weights are read now, once.

        Boxes are ``[B, n]`` (or one box ``[n]``), bounds ``[B, m]`` (or ``[m]``); they are differentiable in
        the policy parameters and in the input box.
        """
        params = self.parameters()
        tape = _Tape(self, params)
        needs = [p.requires_grad for p in params]
        token = _Head.apply(tape, needs, *params) if any(needs) else None
        dummy = params[0].detach()

        def step(lower: torch.Tensor, upper: torch.Tensor) -> Bounds:
            if not (torch.is_grad_enabled() and (token is not None or lower.requires_grad or upper.requires_grad)):
                return _squeezed(_ordinary(tape.forward(*_rows(lower, upper))), lower.dim() == 1)
            return _Step.apply(tape, token if token is not None else dummy, lower, upper)

        return step

    def tube(self, lower: torch.Tensor, upper: torch.Tensor, horizon: int,
             times: list[float] | None = None) -> Bounds:
        """The boxes ``R_0 .. R_T`` of ``horizon`` steps from ``[lower, upper]`` (``[B, n]`` or one box ``[n]``).

        Returns stacked bounds ``[T + 1, B, n]`` (``[T + 1, n]`` for one box), differentiable in the policy
        parameters and in the initial box through one autograd node for the whole tube. ``times`` (if given)
        receives each step's wall time.
        """
        params = self.parameters()
        times = times if times is not None else []
        needs = [p.requires_grad for p in params]
        if torch.is_grad_enabled() and (any(needs) or lower.requires_grad or upper.requires_grad):
            return _Tube.apply(_Tape(self, params), int(horizon), times, needs, lower, upper, *params)
        return _run_tube(_Tape(self, params), int(horizon), times, lower, upper, record=False)

    # ------------------------------------------------------------------ the two executions
    def forward(self, params: list[torch.Tensor], lower: torch.Tensor, upper: torch.Tensor) -> tuple:
        """One step's bounds, without recording autograd: ``(lower', upper', residuals)`` (``None`` when eager)."""
        if self.compile:
            return self.kernels(lower.shape[0]).forward(params[0], lower, upper)
        with torch.inference_mode():  # cheaper per operation than no_grad; the results are never saved for backward
            return (*self.plan.bounds(params, lower, upper), None)

    def vjp(self, params: list[torch.Tensor], lower: torch.Tensor, upper: torch.Tensor, residuals, g: torch.Tensor,
            acc: list[torch.Tensor] | None) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
        """One step's vector-Jacobian product for the output cotangent ``g`` (``[B, 2m]``), accumulated into ``acc``.

        Returns ``(g_lower, g_upper, acc + g_params)``.
        """
        m = self.plan.output_size
        g_lo, g_up = g[:, :m].contiguous(), g[:, m:].contiguous()
        acc = acc if acc is not None else [torch.zeros_like(p) for p in params]
        if self.compile:
            kernels = self.kernels(lower.shape[0])
            gl, gu, total = kernels.vjp(residuals, params[0], lower, upper, g_lo, g_up, acc[0])
            return gl, gu, [total]
        gl, gu, grads = step_vjp(self.plan.bounds, params, lower, upper, g_lo, g_up)
        return gl, gu, [a + b for a, b in zip(acc, grads, strict=True)]


def leaf_layout(graph: Graph) -> LeafLayout:
    """The [`LeafLayout`][reachopt.bounds.leaves.LeafLayout] of a captured graph (kept in ``graph.cache``)."""
    if "leaf_layout" not in graph.cache:
        graph.cache["leaf_layout"] = LeafLayout.of(graph)
    return graph.cache["leaf_layout"]


class _Recorded:
    """The steps ``0 .. k-1`` at once: their state Jacobians, and their weights' vector-Jacobian product later.

    The Jacobians ``d(lower', upper') / d(lower, upper)`` of every row (``[rows, 2m, 2n]``) come from
    [`StepJacobian`][reachopt.bounds.jacobian.StepJacobian] (one backward sweep over the stacked input boxes of
    ``rows`` rows) when ``sweep``, which also gives the weights' product later (for the tensors ``needs`` marks);
    else from autograd (also for plans whose relaxations are not all elementwise, such as flow nodes): a pass
    recorded under autograd, one backward with the one-hot cotangents of all ``2m`` outputs side by side
    (``is_grads_batched``), and the pass kept until ``param_vjp`` takes the weights' product from it.
    """

    def __init__(self, plan: CrownPlan, params: list[torch.Tensor], lower: torch.Tensor,
                 upper: torch.Tensor, sweep: bool = False, needs: list[bool] | None = None) -> None:
        m, self.rows = plan.output_size, lower.shape[0]
        self.sweep: StepJacobian | None = None
        self.out = None
        if sweep and plan.elementwise:  # the Jacobians and, later, the weights' product from the sweep's records
            leaves = [p.detach().requires_grad_(need) for p, need in zip(params, needs or [True] * len(params),
                                                                           strict=True)]
            self.sweep = StepJacobian(plan, leaves, lower, upper)
            self.jacobians = self.sweep.jacobian
            return
        with torch.enable_grad():
            self.leaves = [p.detach().requires_grad_(True) for p in params]
            lo, up = lower.detach().requires_grad_(True), upper.detach().requires_grad_(True)
            with batchable_derivatives():
                self.out = plan.bounds(self.leaves, lo, up)
            basis = torch.eye(2 * m, dtype=lower.dtype, device=lower.device)[:, None, :].expand(-1, self.rows, -1)
            try:
                grads = torch.autograd.grad(self.out, (lo, up), (basis[..., :m], basis[..., m:]),
                                            retain_graph=True, allow_unused=True, is_grads_batched=True)
                grads = [None if g is None else g.transpose(0, 1) for g in grads]
            except RuntimeError:  # an operation without a batching rule: replicate the rows instead
                grads = _replicated_jacobians(plan, params, lower, upper)
        g_lo, g_up = (torch.zeros(self.rows, 2 * m, x.shape[1], dtype=x.dtype, device=x.device) if g is None
                      else g for g, x in zip(grads, (lower, upper), strict=True))
        self.jacobians = torch.cat([g_lo, g_up], -1)  # [rows, 2m, 2n]

    @property
    def usable(self) -> bool:
        """Whether ``param_vjp`` can still be called (it frees what it reads)."""
        return self.sweep is not None or self.out is not None

    def param_vjp(self, g: torch.Tensor) -> list[torch.Tensor]:
        """The weights' cotangents for the output cotangents ``g`` of every row (``[rows, 2m]``); frees the graph."""
        if self.sweep is not None:
            grads, self.sweep = self.sweep.param_vjp(g), None
            return grads
        m = g.shape[1] // 2
        grads = torch.autograd.grad(self.out, self.leaves, (g[:, :m], g[:, m:]), allow_unused=True)
        self.out = None
        return [torch.zeros_like(x) if gr is None else gr for gr, x in zip(grads, self.leaves, strict=True)]


def _replicated_jacobians(plan: CrownPlan, params: list[torch.Tensor], lower: torch.Tensor,
                          upper: torch.Tensor) -> list[torch.Tensor | None]:
    """``d lower' / d(lower)``, ``d upper' / d(upper)`` blocks as ``[rows, 2m, n]`` pairs, from replicated rows."""
    m, rows = plan.output_size, lower.shape[0]
    reps = 2 * m
    with torch.enable_grad():
        lo = lower.detach().repeat(reps, 1).requires_grad_(True)
        up = upper.detach().repeat(reps, 1).requires_grad_(True)
        out_lo, out_up = plan.bounds([p.detach() for p in params], lo, up)
        basis = torch.eye(reps, dtype=lower.dtype, device=lower.device).repeat_interleave(rows, 0)
        grads = torch.autograd.grad((out_lo, out_up), (lo, up), (basis[:, :m], basis[:, m:]), allow_unused=True)
    return [None if g is None else g.view(reps, rows, -1).transpose(0, 1) for g in grads]


def _rows(lower: torch.Tensor, upper: torch.Tensor) -> Bounds:
    """Boxes as contiguous ``[B, n]`` rows (one box ``[n]`` becomes ``[1, n]``)."""
    if lower.dim() == 1:
        lower, upper = lower.unsqueeze(0), upper.unsqueeze(0)
    return lower.contiguous(), upper.contiguous()


def _ordinary(bounds: Bounds) -> Bounds:
    """Results handed to the caller as ordinary tensors (eager steps run in inference mode)."""
    return tuple(t.clone() if t.is_inference() else t for t in bounds)


def _squeezed(bounds: Bounds, single: bool) -> Bounds:
    return (bounds[0][0], bounds[1][0]) if single else bounds


class _Tape:
    """What the steps of one reach share: the weights, every step's input box, the cotangents seen so far."""

    def __init__(self, engine: FastCrown, params: list[torch.Tensor]) -> None:
        self.engine = engine
        self.needs = [p.requires_grad for p in params]
        self.params = [p.detach() for p in params]
        self.inputs: list[Bounds] = []
        self.residuals: list = []
        self.grads: dict[int, torch.Tensor] = {}
        self.offsets: list[int] = [0]
        self.acc: list[torch.Tensor] | None = None
        self.batched: bool | None = None
        self.recorded: _Recorded | None = None  # batched mode: the pass over all steps' input boxes
        self.leaves: list[torch.Tensor] | None = None  # recorded mode: the weights as autograd leaves
        self.graphs: list[tuple] = []  # recorded mode: the first box (leaves), then each step's recorded output

    def record_graphs(self, rows: int, steps: int) -> None:
        """Decide the backward before the steps run, knowing ``rows`` (all rows of all ``steps`` steps): an eager
        tape that would go sequential records each step's autograd graph instead, so its backward needs no
        recomputation."""
        self._decide(rows, steps)
        if not self.batched and not self.engine.compile:
            self.leaves = [p.detach().requires_grad_(True) for p in self.params]

    def forward(self, lower: torch.Tensor, upper: torch.Tensor) -> Bounds:
        """One step's bounds (nothing recorded)."""
        return self.engine.forward(self.params, lower, upper)[:2]

    def record(self, lower: torch.Tensor, upper: torch.Tensor) -> tuple[int, Bounds]:
        """One step's bounds, its input box and residuals recorded for the backward: ``(index, bounds)``."""
        if self.leaves is not None:
            return self._record_graph(lower, upper)
        out_lo, out_up, residuals = self.engine.forward(self.params, lower, upper)
        self.inputs.append((lower.detach(), upper.detach()))
        self.residuals.append(residuals)
        self.offsets.append(self.offsets[-1] + lower.shape[0])
        return len(self.inputs) - 1, (out_lo, out_up)

    def _record_graph(self, lower: torch.Tensor, upper: torch.Tensor) -> tuple[int, Bounds]:
        """Recorded mode: one step under autograd, its input the previous step's recorded output (a chain)."""
        with torch.enable_grad():
            if not self.graphs:
                self.graphs.append((lower.detach().requires_grad_(True), upper.detach().requires_grad_(True)))
            out = self.engine.plan.bounds(self.leaves, *self.graphs[-1])
        self.graphs.append(out)
        self.offsets.append(self.offsets[-1] + lower.shape[0])
        return len(self.graphs) - 2, (out[0].detach(), out[1].detach())

    def chain_backward(self, g_lows: torch.Tensor, g_ups: torch.Tensor,
                       wants_input: bool) -> tuple[Bounds | None, list[torch.Tensor]]:
        """Recorded mode: the cotangents of the first box and of the weights, from those of every box
        (``[T + 1, B, n]``), by one walk of the recorded chain. Returns ``(first box or None, weights)``."""
        outs = [t for pair in self.graphs[1:] for t in pair]
        cots = [g for t in range(1, len(self.graphs)) for g in (g_lows[t], g_ups[t])]
        inputs = (*self.graphs[0], *self.leaves) if wants_input else tuple(self.leaves)
        grads = torch.autograd.grad(outs, inputs, cots, retain_graph=True, allow_unused=True)
        targets = (*self.graphs[0], *self.params) if wants_input else tuple(self.params)
        grads = [torch.zeros_like(x) if g is None else g for g, x in zip(grads, targets, strict=True)]
        if not wants_input:
            return None, grads
        return (g_lows[0] + grads[0], g_ups[0] + grads[1]), grads[2:]

    def _decide(self, rows: int | None = None, steps: int | None = None) -> None:
        """Batched or not, from ``rows`` boxes over ``steps`` steps (default: the steps recorded so far)."""
        if self.batched is None:
            rows = self.offsets[-1] if rows is None else rows
            steps = max(steps if steps is not None else len(self.offsets) - 1, 1)
            engine = self.engine
            # the Jacobians' arithmetic per box: 2m cotangents through the plan's per-box coefficients (autograd),
            # or the sweep's, which costs about as much as `sweep_work` cotangents would
            cotangents = engine.sweep_work if engine.sweeps(rows) else 2 * engine.plan.output_size
            per_box = cotangents * engine.plan.box_coefficients
            self.batched = (not engine.compile and per_box * math.ceil(rows / steps) <= engine.batched_work
                            and per_box * rows <= engine.batched_elements)

    def step_backward(self, index: int, g: torch.Tensor, wants_input: bool = True) -> Bounds | None:
        """Cotangent of step ``index``'s input box from that of its output box ``g`` (``[B, 2m]``).

        With ``wants_input=False`` (the first box of a tube that needs no gradient) only the weights' share is
        kept and ``None`` is returned.
        """
        self._decide()
        lower, upper = self.inputs[index]
        n = lower.shape[1]
        if not self.batched:
            g_lo, g_up, self.acc = self.engine.vjp(self.params, lower, upper, self.residuals[index], g, self.acc)
            return g_lo, g_up
        self.grads[index] = g
        if not wants_input:
            return None
        if self.recorded is None or self.recorded.rows != self.offsets[-1]:
            lows, ups = zip(*self.inputs, strict=True)  # (again, if steps were recorded since)
            self.recorded = _Recorded(self.engine.plan, self.params, torch.cat(lows), torch.cat(ups),
                                      self.engine.sweeps(self.offsets[-1]), self.needs)
        rows = slice(self.offsets[index], self.offsets[index + 1])
        g_in = torch.bmm(g.unsqueeze(1), self.recorded.jacobians[rows]).squeeze(1)
        return g_in[:, :n], g_in[:, n:]

    def param_backward(self) -> list[torch.Tensor]:
        """Gradient of the parameters over every step that received a cotangent (then forgets the cotangents)."""
        self._decide()
        if not self.batched:
            out, self.acc = self.acc, None
            return out if out is not None else [torch.zeros_like(p) for p in self.params]
        if not self.grads:
            return [torch.zeros_like(p) for p in self.params]
        steps = sorted(self.grads)
        recorded, self.recorded = self.recorded, None
        if recorded is not None and recorded.usable and recorded.rows == self.offsets[-1]:
            g = torch.zeros(recorded.rows, 2 * self.engine.plan.output_size, dtype=self.grads[steps[0]].dtype,
                            device=self.grads[steps[0]].device)
            for i in steps:
                g[self.offsets[i]:self.offsets[i + 1]] = self.grads[i]
            self.grads = {}
            return recorded.param_vjp(g)
        lower = torch.cat([self.inputs[i][0] for i in steps])
        upper = torch.cat([self.inputs[i][1] for i in steps])
        g = torch.cat([self.grads[i] for i in steps])
        self.grads = {}
        m = self.engine.plan.output_size
        return step_vjp(self.engine.plan.bounds, self.params, lower, upper, g[:, :m], g[:, m:])[2]


def _run_tube(tape: _Tape, horizon: int, times: list[float], lower: torch.Tensor, upper: torch.Tensor,
              record: bool) -> Bounds:
    """Every step of a tube (recorded on ``tape`` for the backward when ``record``), stacked."""
    single = lower.dim() == 1
    lo, up = _rows(lower, upper)
    lows, ups = [lo], [up]
    for _ in range(horizon):
        start = time.perf_counter()
        lo, up = tape.record(lo, up)[1] if record else tape.forward(lo, up)
        times.append(time.perf_counter() - start)
        lows.append(lo)
        ups.append(up)
    lows, ups = torch.stack(lows), torch.stack(ups)
    return (lows[:, 0], ups[:, 0]) if single else (lows, ups)


class _Tube(torch.autograd.Function):
    """A whole tube ``(lower_0, upper_0, params) -> (lowers, uppers)`` as one autograd node."""

    @staticmethod
    def forward(ctx, tape: _Tape, horizon: int, times: list[float], needs: list[bool], lower: torch.Tensor,
                upper: torch.Tensor, *params: torch.Tensor):
        ctx.tape, ctx.needs, ctx.single = tape, needs, lower.dim() == 1
        ctx.wants_input = ctx.needs_input_grad[4] or ctx.needs_input_grad[5]
        tape.record_graphs(horizon * (1 if lower.dim() == 1 else lower.shape[0]), horizon)
        return _run_tube(tape, horizon, times, lower, upper, record=True)

    @staticmethod
    @once_differentiable
    def backward(ctx, g_lows: torch.Tensor, g_ups: torch.Tensor):
        if ctx.single:
            g_lows, g_ups = g_lows.unsqueeze(1), g_ups.unsqueeze(1)
        if ctx.tape.leaves is not None:  # recorded mode: one walk of the chain
            first, grads = ctx.tape.chain_backward(g_lows, g_ups, ctx.wants_input)
            if first is not None and ctx.single:
                first = (first[0][0], first[1][0])
            return (None, None, None, None, *(first or (None, None)),
                    *(g if need else None for g, need in zip(grads, ctx.needs, strict=True)))
        g_lo, g_up = g_lows[-1], g_ups[-1]
        for index in range(len(ctx.tape.inputs) - 1, -1, -1):  # the cotangent of R_t from that of R_{t+1}
            wants = index > 0 or ctx.wants_input
            g_in = ctx.tape.step_backward(index, torch.cat([g_lo, g_up], -1), wants)
            if g_in is not None:
                g_lo, g_up = g_lows[index] + g_in[0], g_ups[index] + g_in[1]
        grads = ctx.tape.param_backward()
        first = (None, None)
        if ctx.wants_input:
            first = (g_lo[0], g_up[0]) if ctx.single else (g_lo, g_up)
        return (None, None, None, None, *first, *(g if need else None for g, need in zip(grads, ctx.needs,
                                                                                             strict=True)))


class _Head(torch.autograd.Function):
    """``params -> token``: every step takes the token, so this backward runs once, after all of theirs."""

    @staticmethod
    def forward(ctx, tape: _Tape, needs: list[bool], *params: torch.Tensor) -> torch.Tensor:
        ctx.tape, ctx.needs = tape, needs
        return params[0].new_zeros(())

    @staticmethod
    @once_differentiable
    def backward(ctx, _grad: torch.Tensor):
        grads = ctx.tape.param_backward()
        return None, None, *(g if need else None for g, need in zip(grads, ctx.needs, strict=True))


class _Step(torch.autograd.Function):
    """One CROWN step ``(lower, upper) -> (lower', upper')``, its weights reached through the token."""

    @staticmethod
    def forward(ctx, tape: _Tape, token: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor):
        ctx.tape, ctx.single = tape, lower.dim() == 1
        ctx.index, out = tape.record(*_rows(lower, upper))
        return _squeezed(_ordinary(out), ctx.single)

    @staticmethod
    @once_differentiable
    def backward(ctx, g_lo: torch.Tensor, g_up: torch.Tensor):
        g = torch.cat([g_lo, g_up], -1)
        g_lower, g_upper = ctx.tape.step_backward(ctx.index, g.unsqueeze(0) if ctx.single else g)
        return (None, None, *_squeezed((g_lower, g_upper), ctx.single))

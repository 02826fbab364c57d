"""The state Jacobian of a planned CROWN step, ``d(lower', upper') / d(lower, upper)``, from one backward sweep.

The fast path's eager backward needs every step's Jacobian ``[2m, 2n]`` (see [`reachopt.bounds.fast`][]).
Autograd gets it from one backward with the ``2m`` one-hot output cotangents side by side, and so carries ``2m``
cotangents through every per-box coefficient matrix ``[B, rows, d]`` of every backward pass: most of the
arithmetic of an eager epoch. This module computes the same Jacobian (the exact derivative, as autograd's: ties
of ``max``/``min`` share it equally) from the structure of the step instead:

* every CROWN backward pass is a function of the relaxations it meets and of the input box's centre and
  radius, and each of its rows depends on its own row only; with those inputs given one leaf per row, **one**
  backward sweep with unit cotangents gives each row's partial derivatives (``[B, rows, d]`` per input);
* every relaxation is elementwise in its inputs' bounds, so its partial derivatives come out of the same sweep:
  it is evaluated once over its inputs repeated side by side, one copy per output field (``[l, l, ...]``), each
  field's unit cotangent on its own copy;
* interval rules of affine nodes are linear in their inputs' bounds.

The Jacobians of the nodes' bounds (``[B, size, 2n]``) are then composed in the plan's order by small matrix
products. The same records give the weights' vector-Jacobian product for output cotangents known later
([`StepJacobian.param_vjp`][reachopt.bounds.jacobian.StepJacobian.param_vjp]): the cotangents of the nodes' bounds
are propagated back through the same partials (one cotangent, not ``2m``), and a second sweep over the recorded
passes, interval rules and relaxations takes the weights' share, so no separate pass under autograd is needed.
Relaxations of new primitives must be elementwise in the bounds (every registered one is); the tests compare this
Jacobian and product with autograd's on every registered problem.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from .plan import CrownPlan, _ibp_affine, _Node, _Pass

__all__ = ["StepJacobian", "step_jacobian"]

Bounds = tuple[torch.Tensor, torch.Tensor]
Jac = tuple[torch.Tensor, torch.Tensor]  # (d lower / d box, d upper / d box), each [B or 1, size, 2n]


def step_jacobian(plan: CrownPlan, tensors: Sequence[torch.Tensor], lower: torch.Tensor,
                  upper: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(lower', upper', J)`` of one step over the boxes ``[lower, upper]`` (``[B, n]``), ``J`` ``[B, 2m, 2n]``.

    Rows of ``J`` are ``lower'`` then ``upper'``, columns ``lower`` then ``upper``. Nothing is recorded for the
    caller's autograd: the tensors are treated as constants.

    Raises:
        ValueError: a node's relaxation is not elementwise (``plan.elementwise`` is false).
    """
    step = StepJacobian(plan, [t.detach() for t in tensors], lower, upper)
    return step.lower, step.upper, step.jacobian


class StepJacobian:
    """One step over ``B`` boxes: its bounds, its state Jacobian and, later, its weights' vector-Jacobian product.

    Args:
        plan: the step's plan.
        tensors: its per-epoch tensors; those that require gradients get them from
            [`param_vjp`][reachopt.bounds.jacobian.StepJacobian.param_vjp] (their graph is kept until then).
        lower, upper: the boxes, ``[B, n]`` (treated as constants).

    Attributes:
        lower, upper: the step's bounds ``[B, m]`` (those of [`CrownPlan.bounds`][reachopt.bounds.plan.CrownPlan],
            to rounding).
        jacobian: ``d(lower', upper') / d(lower, upper)``, ``[B, 2m, 2n]`` (rows ``lower'`` then ``upper'``).

    Raises:
        ValueError: a node's relaxation is not elementwise (``plan.elementwise`` is false).
    """

    def __init__(self, plan: CrownPlan, tensors: Sequence[torch.Tensor], lower: torch.Tensor,
                 upper: torch.Tensor) -> None:
        if not plan.elementwise:
            raise ValueError("step_jacobian needs relaxations elementwise in their inputs' bounds; this graph has "
                             "nodes (e.g. flow nodes of an integrated plant) whose relaxations are not")
        self.plan, self.tensors = plan, list(tensors)
        self.weights = [i for i, t in enumerate(self.tensors) if t.requires_grad]  # what param_vjp differentiates
        lower, upper = lower.detach(), upper.detach()
        self.boxes, n = lower.shape
        eye = torch.eye(n, dtype=lower.dtype, device=lower.device)
        zero = torch.zeros_like(eye)
        self.input_jac = (torch.cat([eye, zero], 1), torch.cat([zero, eye], 1))  # shared by every box
        self.cr = ((lower + upper) / 2, (upper - lower) / 2)
        count = len(plan.nodes)
        self.bounds: list[Bounds | None] = [None] * count  # every node's bounds (constants)
        self.bounds[0] = (lower, upper)
        self.relax: list[tuple | None] = [None] * count
        # per nonlinear node: for each relaxation field and then the interval's two sides, the partial
        # derivatives [(input node, side, partial [B, d])] (empty: constant), filled after the sweep
        self.partials: list[list | None] = [None] * count
        self.live: list[set[int] | None] = [None] * count  # the fields that get per-row leaves in passes
        self.relaxations: list[dict] = []  # per relaxation call: its record (see _relax)
        self.steps: list[tuple] = []  # the program, in node order
        # the backward sweep: outputs, their cotangents, the leaves whose gradients are wanted
        self.outs: list[torch.Tensor] = []
        self.cots: list[torch.Tensor] = []
        self.leaves: list[torch.Tensor] = []
        self._forward()
        with torch.no_grad():
            self.lower, self.upper, self.jacobian = self._compose()
        if not self.weights:
            self.outs = self.cots = []

    # ------------------------------------------------------------------ forward, recording
    def _forward(self) -> None:
        """The step with every input of a pass or relaxation a leaf, then the sweep with unit cotangents."""
        plan = self.plan
        with torch.enable_grad():
            for node in plan.nodes[1:]:
                if node.op != "affine" and self.relax[node.index] is None:
                    self._relax(node)
                if node.backward is None:
                    if node.op == "affine":
                        out = _ibp_affine(node, self.tensors, self.bounds)
                        self.bounds[node.index] = (out[0].detach(), out[1].detach())
                        self.steps.append(("ibp", node, out))
                    else:
                        self.steps.append(("interval", node))
                    continue
                p = plan.passes[node.backward]
                first = len(self.leaves)
                sources, out = self._pass(p)
                self.outs += out
                self.cots += [torch.ones_like(out[0]), torch.ones_like(out[1])]
                lo, up = out[0].detach(), out[1].detach()
                choice = interval = None
                if p.relaxed:
                    if node.op == "affine":
                        interval = _ibp_affine(node, self.tensors, self.bounds)
                    ilo, iup = (t.detach() for t in interval) if interval is not None else self.bounds[node.index]
                    choice = (_share(lo, ilo), _share(iup, up))  # weight of the pass's side
                    lo, up = torch.maximum(lo, ilo), torch.minimum(up, iup)
                self.bounds[node.index] = (lo, up)
                self.steps.append(("pass", node, p, sources, first, len(self.leaves) - first, choice, out, interval))
            self.grads = torch.autograd.grad(self.outs, self.leaves, self.cots, allow_unused=True,
                                             retain_graph=bool(self.weights))
        for record in self.relaxations:
            self._partials(record)

    def _relax(self, node: _Node) -> None:
        """Relaxation, interval and their partial derivatives of ``node`` (and of its group, if any)."""
        plan = self.plan
        group = next((g for g in plan.groups.values() if node.index in g.members), None)
        members = [plan.nodes[i] for i in group.members] if group is not None else [node]
        sizes = group.sizes if group is not None else (node.size,)
        prim = group.primitive if group is not None else plan.primitives[node.index]
        params = {k: self.tensors[s] for k, s in (group.params if group is not None else node.params)}
        arity = len(node.inputs)
        sides = []  # (input nodes of the members, side) per argument of the relaxation
        values = []
        for j in range(arity):
            for k in range(2):
                sides.append(([m.inputs[j] for m in members], k))
                values.append(torch.cat([self.bounds[m.inputs[j]][k] for m in members], -1))
        total = sum(sizes)
        count = (6 if node.op == "mul" else 4) + 2  # the relaxation's fields, then the interval's two sides
        leaves = [v.detach().repeat(1, count).requires_grad_(True) for v in values]
        wide = {k: _widen(v, total, count) for k, v in params.items()}
        args = [x.unsqueeze(1) for x in leaves]
        rel, interval = prim.relax_interval(*args) if node.op == "mul" else prim.relax_interval(*args, wide)
        if len(rel) + 2 != count:
            raise TypeError(f"{type(prim).__name__}.relax_interval returned {len(rel)} relaxation fields, "
                            f"expected {count - 2}")
        shape = (self.boxes, 1, count * total)  # every field as one row of copies per box
        fields = [x.expand(shape) if isinstance(x, torch.Tensor) else x for x in rel]
        fields += [x.expand(shape).squeeze(1) if isinstance(x, torch.Tensor) else x for x in interval]
        live = [f for f, x in enumerate(fields) if isinstance(x, torch.Tensor) and x.requires_grad]
        first = len(self.leaves)
        blocks = torch.eye(count, dtype=values[0].dtype, device=values[0].device).repeat_interleave(total, 1)
        for f in live:
            self.outs.append(fields[f])
            self.cots.append(blocks[f].expand_as(fields[f]))  # unit cotangents on the field's own copy
        self.leaves += leaves
        values = [x.detach()[..., :total] if isinstance(x, torch.Tensor) else x for x in fields]
        offsets = [0]
        for size in sizes:
            offsets.append(offsets[-1] + size)
        for m, member in enumerate(members):
            cut = slice(offsets[m], offsets[m + 1])
            values_m = [v[..., cut] if isinstance(v, torch.Tensor) else v for v in values]
            self.relax[member.index] = type(rel)(*values_m[: len(rel)])
            self.live[member.index] = set(live)
            self.bounds[member.index] = (values_m[len(rel)], values_m[len(rel) + 1])
        weighted = any(v.requires_grad for v in params.values())  # the weights' product reaches its parameters
        self.relaxations.append({"members": members, "sides": sides, "live": live, "first": first,
                                 "count": len(leaves), "total": total, "offsets": offsets, "copies": count,
                                 "fields": fields if weighted else None})
        self.steps.append(("relax", len(self.relaxations) - 1))

    def _partials(self, record: dict) -> None:
        """The partial derivatives of one relaxation call's fields, from the sweep's gradients of its inputs."""
        members, sides, live, total, offsets = (record[k] for k in ("members", "sides", "live", "total", "offsets"))
        grads = self.grads[record["first"]:record["first"] + record["count"]]
        for m, member in enumerate(members):
            cut = slice(offsets[m], offsets[m + 1])
            partials = [[] for _ in range(len(self.relax[member.index]) + 2)]
            for f in live:
                block = slice(f * total + cut.start, f * total + cut.stop)
                for i, g in enumerate(grads):
                    if g is not None:
                        partials[f].append((sides[i][0][m], sides[i][1], g[:, block]))
            self.partials[member.index] = partials

    def _pass(self, p: _Pass) -> tuple[list, Bounds]:
        """The pass with its inputs as per-row leaves (appended to the sweep's): ``(sources, (lower, upper))``."""
        plan, boxes, rows = self.plan, self.boxes, 2 * p.size
        sources, leaves = [], self.leaves

        def leaf(value: torch.Tensor, source) -> torch.Tensor:
            d = value.shape[-1]
            x = torch.zeros(boxes, rows, d, dtype=value.dtype, device=value.device, requires_grad=True)
            sources.append(source)
            leaves.append(x)
            return value.detach().reshape(-1, 1, d) + x if value.dim() < 3 else value.detach() + x

        rel_rows = {}
        for idx in p.visits:
            node = plan.nodes[idx]
            if node.op in ("input", "affine"):
                continue
            fields = []
            for f, value in enumerate(self.relax[idx]):
                fields.append(leaf(value, ("relax", idx, f)) if f in self.live[idx] else value)
            rel_rows[idx] = type(self.relax[idx])(*fields)
        center, radius = leaf(self.cr[0], ("center",)), leaf(self.cr[1], ("radius",))  # last, as _compose reads
        return sources, plan._backward(p, self.tensors, rel_rows, (center, radius), per_row=True)

    # ------------------------------------------------------------------ composition
    def _compose(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The nodes' Jacobians in the plan's order; returns the output's bounds and Jacobian."""
        plan, grads = self.plan, self.grads
        jac: list[Jac | None] = [None] * len(plan.nodes)
        jac[0] = self.input_jac
        field_jac: dict[tuple[int, int], torch.Tensor | None] = {}

        def of_field(idx: int, f: int) -> torch.Tensor | None:
            key = (idx, f)
            if key not in field_jac:
                total = None
                for src, side, part in self.partials[idx][f]:
                    term = part.unsqueeze(-1) * jac[src][side]
                    total = term if total is None else total + term
                field_jac[key] = total
            return field_jac[key]

        for step in self.steps:
            kind, node = step[0], step[1]
            if kind == "relax":
                continue
            if kind == "ibp":
                jac[node.index] = _ibp_jacobian(node, self.tensors, jac)
            elif kind == "interval":
                k = len(self.relax[node.index])
                jac[node.index] = (self._zero_if_none(of_field(node.index, k), node.size),
                                   self._zero_if_none(of_field(node.index, k + 1), node.size))
            else:
                _, _, p, sources, start, count, choice, _, _ = step
                gs, js = [], []
                for source, g in zip(sources, grads[start:start + count], strict=True):
                    j = of_field(source[1], source[2]) if source[0] == "relax" else None
                    if g is not None and j is not None:
                        gs.append(g)
                        js.append(j.expand(self.boxes, *j.shape[-2:]))
                g_c, g_r = (torch.zeros(self.boxes, 2 * p.size, self.cr[0].shape[1], dtype=self.cr[0].dtype,
                                        device=self.cr[0].device) if g is None else g
                            for g in grads[start + count - 2:start + count])  # the centre's and the radius's
                direct = torch.cat([g_c - g_r, g_c + g_r], -1) / 2  # their products with [I, I] / 2, [-I, I] / 2
                rows = direct if not gs else direct + torch.cat(gs, -1) @ torch.cat(js, 1)
                d = p.size
                j_lo, j_up = rows[:, d:], rows[:, :d]
                if choice is not None:
                    if node.op == "affine":
                        i_lo, i_up = _ibp_jacobian(node, self.tensors, jac)
                    else:
                        k = len(self.relax[node.index])
                        i_lo = self._zero_if_none(of_field(node.index, k), node.size)
                        i_up = self._zero_if_none(of_field(node.index, k + 1), node.size)
                    w_lo, w_up = (c.unsqueeze(-1) for c in choice)
                    j_lo = w_lo * j_lo + (1 - w_lo) * i_lo
                    j_up = w_up * j_up + (1 - w_up) * i_up
                jac[node.index] = (j_lo, j_up)
        lo, up = self.bounds[plan.output]
        j_lo, j_up = jac[plan.output]
        shape = (self.boxes, plan.output_size, j_lo.shape[-1])
        return lo, up, torch.cat([j_lo.expand(shape), j_up.expand(shape)], 1)

    def _zero_if_none(self, j: torch.Tensor | None, size: int) -> torch.Tensor:
        if j is not None:
            return j
        ref = self.input_jac[0]
        return torch.zeros(self.boxes, size, ref.shape[1], dtype=ref.dtype, device=ref.device)

    # ------------------------------------------------------------------ the weights' product
    def param_vjp(self, g: torch.Tensor) -> list[torch.Tensor]:
        """The cotangents of ``tensors`` for the output cotangent ``g`` of every box (``[B, 2m]``, ``lower'`` then
        ``upper'``): zeros for tensors that do not require gradients. Frees the recorded graph (call once)."""
        m = self.plan.output_size
        walk = _Adjoints(self)
        with torch.no_grad():
            walk.add_bound(self.plan.output, 0, g[:, :m])
            walk.add_bound(self.plan.output, 1, g[:, m:])
            for step in reversed(self.steps):
                walk.step(step)
        wanted = [self.tensors[i] for i in self.weights]
        outs, cots = walk.outs, walk.cots
        grads = torch.autograd.grad(outs, wanted, cots, allow_unused=True) if wanted and outs else [None] * len(wanted)
        self.outs = self.cots = []
        result = [torch.zeros_like(t) for t in self.tensors]
        for i, gr in zip(self.weights, grads, strict=True):
            if gr is not None:
                result[i] = gr
        return result


class _Adjoints:
    """The reverse walk of [`StepJacobian.param_vjp`][reachopt.bounds.jacobian.StepJacobian.param_vjp]: the
    cotangents of the nodes' bounds and of the relaxation fields, and the second sweep's outputs and cotangents."""

    def __init__(self, step: StepJacobian) -> None:
        self.s = step
        self.bounds: list[list | None] = [None] * len(step.plan.nodes)  # per node: [lower, upper] cotangents
        self.fields: dict[tuple[int, int], torch.Tensor] = {}  # per (node, relaxation field)
        self.outs: list[torch.Tensor] = []
        self.cots: list[torch.Tensor] = []

    def add_bound(self, idx: int, side: int, value: torch.Tensor) -> None:
        if self.bounds[idx] is None:
            self.bounds[idx] = [None, None]
        old = self.bounds[idx][side]
        self.bounds[idx][side] = value if old is None else old + value

    def add_field(self, idx: int, f: int, value: torch.Tensor) -> None:
        old = self.fields.get((idx, f))
        self.fields[(idx, f)] = value if old is None else old + value

    def sweep(self, out: Bounds, a_lo: torch.Tensor, a_up: torch.Tensor) -> None:
        """Take the weights' share of a recorded ``out`` with these cotangents in the second sweep."""
        if out[0].requires_grad:
            self.outs.extend(out)
            self.cots.extend((a_lo, a_up))

    def through_ibp(self, node: _Node, out: Bounds, a_lo: torch.Tensor, a_up: torch.Tensor) -> None:
        """An interval rule's cotangents: to its inputs' bounds (through ``M``) and to the weights (the sweep)."""
        both = torch.cat([a_lo, a_up], -1)
        for i, s in zip(node.inputs, node.interval, strict=True):
            g_in = both @ self.s.tensors[s].detach().T
            size = g_in.shape[1] // 2
            self.add_bound(i, 0, g_in[:, :size])
            self.add_bound(i, 1, g_in[:, size:])
        self.sweep(out, a_lo, a_up)

    def step(self, step: tuple) -> None:
        """One step of the program, backwards."""
        if step[0] == "relax":
            self.relax(self.s.relaxations[step[1]])
            return
        kind, node = step[0], step[1]
        a = self.bounds[node.index]
        if a is None:
            return
        a_lo, a_up = (torch.zeros_like(b) if x is None else x for x, b in zip(a, self.s.bounds[node.index],
                                                                               strict=True))
        k = len(self.s.relax[node.index]) if node.op != "affine" else None  # the interval's fields
        if kind == "ibp":
            self.through_ibp(node, step[2], a_lo, a_up)
            return
        if kind == "interval":
            self.add_field(node.index, k, a_lo)
            self.add_field(node.index, k + 1, a_up)
            return
        _, _, _, sources, start, count, choice, out, interval = step
        if choice is not None:  # the interval's share of max(pass, interval) and min(pass, interval)
            w_lo, w_up = choice
            i_lo, i_up = (1 - w_lo) * a_lo, (1 - w_up) * a_up
            if interval is not None:
                self.through_ibp(node, interval, i_lo, i_up)
            else:
                self.add_field(node.index, k, i_lo)
                self.add_field(node.index, k + 1, i_up)
            a_lo, a_up = w_lo * a_lo, w_up * a_up
        rows = torch.cat([a_up, a_lo], -1).unsqueeze(-1)  # the pass's rows: the upper ones first
        for source, grad in zip(sources, self.s.grads[start:start + count], strict=True):
            if source[0] == "relax" and grad is not None:
                self.add_field(source[1], source[2], (rows * grad).sum(1))
        self.sweep(out, a_lo, a_up)

    def relax(self, record: dict) -> None:
        """A relaxation call's field cotangents: to its inputs' bounds (the partials), and to its parameters."""
        members, total, offsets, copies = (record[k] for k in ("members", "total", "offsets", "copies"))
        widened = {}
        for m, member in enumerate(members):
            for f, entries in enumerate(self.s.partials[member.index]):
                a = self.fields.get((member.index, f))
                if a is None:
                    continue
                a = a.reshape(self.s.boxes, -1)
                for src, side, part in entries:
                    self.add_bound(src, side, a * part)
                if record["fields"] is not None and f in record["live"]:
                    if f not in widened:
                        widened[f] = torch.zeros(self.s.boxes, copies * total, dtype=a.dtype, device=a.device)
                    widened[f][:, f * total + offsets[m]:f * total + offsets[m + 1]] = a
        for f, cot in widened.items():
            out = record["fields"][f]
            self.outs.append(out)
            self.cots.append(cot.view(out.shape))


def _ibp_jacobian(node: _Node, tensors, jac) -> Jac:
    """Jacobian of an affine node's interval rule ``[l, u] @ M + b`` from its inputs' Jacobians."""
    out = None
    for i, s in zip(node.inputs, node.interval, strict=True):
        j_lo, j_up = jac[i]
        if j_lo.dim() != j_up.dim():
            j_lo, j_up = torch.broadcast_tensors(j_lo, j_up)
        term = tensors[s].T @ torch.cat([j_lo, j_up], -2)
        out = term if out is None else out + term
    return out[..., : node.size, :], out[..., node.size :, :]


def _share(first: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
    """Weight of ``first`` in the derivative of ``max(first, second)`` (or ``min(second, first)``): 1, 0.5 at
    ties, 0 (autograd's rule)."""
    return (first > second).to(first.dtype) + 0.5 * (first == second).to(first.dtype)


def _widen(v: torch.Tensor, total: int, copies: int) -> torch.Tensor:
    """A per-element parameter repeated for the side-by-side copies (a broadcast one kept)."""
    return v.repeat(*([1] * (v.dim() - 1)), copies) if v.dim() and v.shape[-1] == total else v

"""The state Jacobian of a planned CROWN step, ``d(lower', upper') / d(lower, upper)``, from one backward sweep.

The fast path's eager backward needs every step's Jacobian ``[2m, 2n]`` (see [`reachopt.bounds.fast`][]).
Autograd gets it from one backward with the ``2m`` one-hot output cotangents side by side, and so carries ``2m``
cotangents through every per-box coefficient matrix ``[B, rows, d]`` of every backward pass: most of the
arithmetic of an eager epoch. This module computes the same Jacobian (the exact derivative, as autograd's: ties
of ``max``/``min`` share it equally) from the structure of the step instead:

* every CROWN backward pass is a function of the relaxations it meets and of the input box's centre and
  radius, and each of its rows depends on its own row only; with those inputs given one leaf per row, **one**
  backward sweep with unit cotangents gives each row's partial derivatives (``[B, rows, d]`` per input);
* every relaxation is elementwise in its inputs' bounds, so its partial derivatives come out of one evaluation
  under forward-mode AD over its inputs placed side by side (``[l, l]``, ``[u, u]`` with unit tangents on one
  copy each);
* interval rules of affine nodes are linear in their inputs' bounds.

The Jacobians of the nodes' bounds (``[B, size, 2n]``) are then composed in the plan's order by small matrix
products. Relaxations of new primitives must be elementwise in the bounds (every registered one is); the tests
compare this Jacobian with autograd's on every registered problem.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from .plan import CrownPlan, _acc, _add, _dense, _ibp_affine, _Node, _Pass

__all__ = ["step_jacobian"]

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
    if not plan.elementwise:
        raise ValueError("step_jacobian needs relaxations elementwise in their inputs' bounds; this graph has "
                         "nodes (e.g. flow nodes of an integrated plant) whose relaxations are not")
    return _Sweep(plan, [t.detach() for t in tensors], lower.detach(), upper.detach()).run()


class _Sweep:
    """One step's bounds with what the Jacobian needs recorded, then the sweep and the composition."""

    def __init__(self, plan: CrownPlan, tensors: list[torch.Tensor], lower: torch.Tensor,
                 upper: torch.Tensor) -> None:
        self.plan, self.tensors = plan, tensors
        self.boxes, n = lower.shape
        eye = torch.eye(n, dtype=lower.dtype, device=lower.device)
        zero = torch.zeros_like(eye)
        self.input_jac = (torch.cat([eye, zero], 1), torch.cat([zero, eye], 1))  # shared by every box
        self.cr = ((lower + upper) / 2, (upper - lower) / 2)
        self.cr_jac = ((self.input_jac[0] + self.input_jac[1]) / 2, (self.input_jac[1] - self.input_jac[0]) / 2)
        count = len(plan.nodes)
        self.bounds: list[Bounds | None] = [None] * count
        self.bounds[0] = (lower, upper)
        self.relax: list[tuple | None] = [None] * count
        # per nonlinear node: for each relaxation field and then the interval's two sides, the partial
        # derivatives [(input node, side, partial [B, d])] (empty: constant), filled after the sweep
        self.partials: list[list | None] = [None] * count
        self.live: list[set[int] | None] = [None] * count  # the fields that depend on the box
        self.relaxations: list[tuple] = []  # per relaxation call: what turns the sweep's gradients into partials
        self.steps: list[tuple] = []  # the composition's program, in node order
        # the one backward sweep: outputs, their cotangents, the leaves whose gradients are wanted
        self.outs: list[torch.Tensor] = []
        self.cots: list[torch.Tensor] = []
        self.leaves: list[torch.Tensor] = []

    # ------------------------------------------------------------------ forward, recording
    def run(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        plan = self.plan
        with torch.enable_grad():
            for node in plan.nodes[1:]:
                if node.op != "affine" and self.relax[node.index] is None:
                    self._relax(node)
                if node.backward is None:
                    if node.op == "affine":
                        self.bounds[node.index] = _ibp_affine(node, self.tensors, self.bounds)
                        self.steps.append(("ibp", node))
                    else:
                        self.steps.append(("interval", node))
                    continue
                p = plan.passes[node.backward]
                first = len(self.leaves)
                sources, (lo, up) = self._pass(p)
                self.outs += [lo, up]
                self.cots += [torch.ones_like(lo), torch.ones_like(up)]
                lo, up = lo.detach(), up.detach()
                interval = None
                if p.relaxed:
                    interval = self.bounds[node.index] if node.op != "affine" else _ibp_affine(node, self.tensors,
                                                                                               self.bounds)
                    ilo, iup = interval
                    choice = (_share(lo, ilo), _share(iup, up))  # weight of the pass's side
                    lo, up = torch.maximum(lo, ilo), torch.minimum(up, iup)
                else:
                    choice = None
                self.bounds[node.index] = (lo, up)
                self.steps.append(("pass", node, p, sources, first, len(self.leaves) - first, choice))
            grads = torch.autograd.grad(self.outs, self.leaves, self.cots, allow_unused=True)
        for record in self.relaxations:
            self._partials(grads, *record)
        return self._compose(grads)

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
        fields = [*rel, interval[0].squeeze(1), interval[1].squeeze(1)]
        if len(fields) != count:
            raise TypeError(f"{type(prim).__name__}.relax_interval returned {len(rel)} relaxation fields, "
                            f"expected {count - 2}")
        live = [f for f, x in enumerate(fields) if isinstance(x, torch.Tensor) and x.requires_grad
                and x.shape[-1] == count * total]
        first = len(self.leaves)
        blocks = torch.eye(count, dtype=values[0].dtype, device=values[0].device).repeat_interleave(total, 1)
        for f in live:
            self.outs.append(fields[f])
            self.cots.append(blocks[f].expand_as(fields[f]))  # unit cotangents on the field's own copy
        self.leaves += leaves
        values = [x.detach()[..., :total] if isinstance(x, torch.Tensor) and x.shape[-1] == count * total
                  else x.detach() if isinstance(x, torch.Tensor) else x for x in fields]
        offsets = [0]
        for size in sizes:
            offsets.append(offsets[-1] + size)
        for m, member in enumerate(members):
            cut = slice(offsets[m], offsets[m + 1])
            values_m = [v[..., cut] if isinstance(v, torch.Tensor) and v.shape[-1] == total else v for v in values]
            self.relax[member.index] = type(rel)(*values_m[: len(rel)])
            self.live[member.index] = set(live)
            self.bounds[member.index] = (values_m[len(rel)], values_m[len(rel) + 1])
        self.relaxations.append((members, sides, live, first, len(leaves), total, offsets))

    def _partials(self, grads, members, sides, live, first, count, total, offsets) -> None:
        """The partial derivatives of one relaxation call's fields, from the sweep's gradients of its inputs."""
        grads = grads[first:first + count]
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
        A: dict = {}
        for i, s in p.start:
            _acc(A, i, self.tensors[s])
        if p.spec is not None:
            A[p.target] = self.tensors[p.spec]
        bias = self.tensors[p.start_bias] if p.start_bias is not None else None
        for idx in p.visits:
            a = A.pop(idx)
            node = plan.nodes[idx]
            if node.op == "input":
                bias = _add(bias, (a * center).sum(-1) + (a.abs() * radius).sum(-1))
            elif node.op == "affine":
                for i, s in zip(node.inputs, node.weights, strict=True):
                    _acc(A, i, a @ self.tensors[s])
                if node.bias is not None:
                    bias = _add(bias, a @ self.tensors[node.bias])
            else:
                bias = _add(bias, plan._through_relaxation(node, _dense(a), rel_rows[idx], A, boxes, factored=False))
        d = p.size
        return sources, (-bias[:, d:], bias[:, :d])

    # ------------------------------------------------------------------ composition
    def _compose(self, grads) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        plan = self.plan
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
            if kind == "ibp":
                jac[node.index] = _ibp_jacobian(node, self.tensors, jac)
            elif kind == "interval":
                k = len(self.relax[node.index])
                jac[node.index] = (self._zero_if_none(of_field(node.index, k), node.size),
                                   self._zero_if_none(of_field(node.index, k + 1), node.size))
            else:
                _, _, p, sources, start, count, choice = step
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

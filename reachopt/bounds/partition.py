"""Split a traced forward-and-backward graph into a forward that keeps what the backward needs, and that backward.

The joint graph of one step, ``(primals..., tangents...) -> (outputs..., gradients...)``, comes from ``make_fx``
of a function that computes the outputs and their vector-Jacobian product. A node belongs to the backward when it
depends on a tangent, to the forward otherwise. The forward graph returns its outputs and every forward value a
backward node reads (the *residuals*); the backward graph takes the residuals, the primals and the tangents.
Views, elementwise operations, constants and values made from nothing are not kept: the backward recomputes them
(Inductor fuses the recomputation into its own loops), so the residuals are the outputs of matrix products,
reductions and the like, and never an alias of an input or of another residual.

[`pack_residuals`][reachopt.bounds.partition.pack_residuals] then passes the residuals as one flat buffer per
dtype: a compiled graph's per-tensor call overhead is paid for a handful of tensors instead of hundreds.
"""

from __future__ import annotations

import operator

import torch
from torch import fx
from torch.fx.passes.fake_tensor_prop import FakeTensorProp

__all__ = ["pack_residuals", "split_joint"]

_aten = torch.ops.aten
#: not views nor elementwise by their schema, but as cheap to recompute as those
_CHEAP = {_aten._unsafe_view, _aten._to_copy, _aten.zeros_like, _aten.ones_like, _aten.empty_like, _aten.full_like,
          _aten.clone}


def _recomputable(node: fx.Node) -> bool:
    """Views, elementwise operations, constants and factories: cheaper to recompute than to keep."""
    if node.op == "get_attr" or not node.all_input_nodes:
        return True
    if node.op != "call_function":
        return False
    if node.target is operator.getitem:
        return _recomputable(node.args[0])
    tags = getattr(node.target, "tags", ())
    cheap = getattr(node.target, "overloadpacket", None) in _CHEAP
    return cheap or bool(getattr(node.target, "is_view", False)) or torch.Tag.pointwise in tags


def split_joint(joint: fx.GraphModule, n_primals: int, n_outputs: int) -> tuple[fx.GraphModule, fx.GraphModule, int]:
    """``(forward, backward, n_residuals)`` from a joint graph.

    ``joint`` has ``n_primals`` primal placeholders followed by tangent placeholders, and returns a flat list
    whose first ``n_outputs`` entries are the forward outputs. ``forward(*primals)`` returns
    ``[*outputs, *residuals]``; ``backward(*residuals, *primals, *tangents)`` returns the remaining entries.
    """
    nodes = list(joint.graph.nodes)
    placeholders = [n for n in nodes if n.op == "placeholder"]
    primals, tangents = placeholders[:n_primals], placeholders[n_primals:]
    (out_node,) = [n for n in nodes if n.op == "output"]
    results = list(out_node.args[0])
    backward: set[fx.Node] = set(tangents)
    for n in nodes:
        if n.op == "call_function" and any(a in backward for a in n.all_input_nodes):
            backward.add(n)
    # forward values the backward reads; views among them are recomputed in the backward from their bases
    recomputed: set[fx.Node] = set()
    residuals: list[fx.Node] = []
    stack = [a for n in nodes if n in backward for a in n.all_input_nodes if a not in backward]
    stack += [r for r in results[n_outputs:] if isinstance(r, fx.Node) and r not in backward]
    while stack:
        a = stack.pop()
        if a in recomputed or a in residuals or a.op == "placeholder":
            continue
        if _recomputable(a):
            recomputed.add(a)
            stack.extend(a.all_input_nodes)
        else:
            residuals.append(a)
    residuals.sort(key=nodes.index)
    fwd = _subgraph(joint, primals, results[:n_outputs] + residuals, exclude=backward)
    bwd_nodes = [n for n in nodes if n in backward or n in recomputed]
    bwd = _subgraph(joint, residuals + primals + tangents, results[n_outputs:], keep=bwd_nodes)
    return fwd, bwd, len(residuals)


def _subgraph(joint: fx.GraphModule, inputs: list[fx.Node], outputs: list, exclude: set | None = None,
              keep: list[fx.Node] | None = None) -> fx.GraphModule:
    """A graph module with ``inputs`` as placeholders computing ``outputs`` (dead code removed)."""
    graph = fx.Graph()
    env: dict[fx.Node, fx.Node] = {}
    for i, n in enumerate(inputs):
        env[n] = graph.placeholder(f"in_{i}")
        env[n].meta = dict(n.meta)
    chosen = keep if keep is not None else [
        n for n in joint.graph.nodes if n.op not in ("placeholder", "output") and n not in exclude]
    for n in chosen:
        if n not in env and n.op not in ("placeholder", "output"):
            env[n] = graph.node_copy(n, lambda a: env[a])
    graph.output([env[o] if isinstance(o, fx.Node) else o for o in outputs])
    graph.eliminate_dead_code()
    module = fx.GraphModule(joint, graph)
    module.recompile()
    return module


def pack_residuals(fwd: fx.GraphModule, bwd: fx.GraphModule, n_outputs: int, n_residuals: int) -> int:
    """Rewrite both graphs (in place) to pass the residuals as one flat buffer per dtype; returns the buffer count.

    ``fwd`` then returns ``[*outputs, *buffers]`` and ``bwd`` takes ``(*buffers, *rest)``, where ``rest`` are
    its inputs after the residuals.
    """
    out_node = next(n for n in fwd.graph.nodes if n.op == "output")
    outputs = list(out_node.args[0])
    residuals = outputs[n_outputs:]
    dtypes = sorted({r.meta["val"].dtype for r in residuals}, key=str)
    groups = {d: [i for i, r in enumerate(residuals) if r.meta["val"].dtype == d] for d in dtypes}
    fake_mode = residuals[0].meta["val"].fake_mode
    buffers = []
    with fwd.graph.inserting_before(out_node), fake_mode:
        for d in dtypes:
            flat = []
            for i in groups[d]:
                flat.append(fwd.graph.call_function(_aten.reshape.default, (residuals[i], [-1])))
                flat[-1].meta["val"] = residuals[i].meta["val"].reshape(-1)
            buffers.append(fwd.graph.call_function(_aten.cat.default, (flat,)))
            buffers[-1].meta["val"] = torch.cat([f.meta["val"] for f in flat])
    out_node.args = (outputs[:n_outputs] + buffers,)
    fwd.recompile()
    holders = [n for n in bwd.graph.nodes if n.op == "placeholder"][:n_residuals]
    with bwd.graph.inserting_before(holders[0]):
        packed = [bwd.graph.placeholder(f"packed_{k}") for k in range(len(dtypes))]
    with fake_mode:
        for holder, buffer in zip(packed, buffers, strict=True):
            holder.meta["val"] = torch.empty_like(buffer.meta["val"])
    body = next(n for n in bwd.graph.nodes if n.op != "placeholder")
    with bwd.graph.inserting_before(body), fake_mode:
        for k, d in enumerate(dtypes):
            offset = 0
            for i in groups[d]:
                val = residuals[i].meta["val"]
                numel = val.numel()
                piece = bwd.graph.call_function(_aten.slice.Tensor, (packed[k], 0, offset, offset + numel))
                view = bwd.graph.call_function(_aten.view.default, (piece, list(val.shape)))
                piece.meta["val"] = packed[k].meta["val"][offset:offset + numel]
                view.meta["val"] = piece.meta["val"].view(val.shape)
                holders[i].replace_all_uses_with(view)
                offset += numel
    for h in holders:
        bwd.graph.erase_node(h)
    bwd.recompile()
    if not all(r.meta["val"].is_contiguous() for r in residuals):
        # a residual now read as a contiguous view: the strides of what the backward computes from it change
        inputs = [n.meta["val"] for n in bwd.graph.nodes if n.op == "placeholder"]
        FakeTensorProp(bwd, mode=fake_mode).propagate_dont_convert_inputs(*inputs)
    return len(dtypes)

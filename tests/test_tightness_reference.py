"""Tightness against auto_LiRPA's CROWN on a one-step graph with ``v |v|`` and ``v_j v_k`` terms (float64).

auto_LiRPA is not installed here, so the reference boxes in ``data/tightness/quadrotor_reference.json`` were
produced by the reference CROWN below: an independent, dense re-implementation written from the operator
definitions of auto_LiRPA 0.7's ``method="CROWN"`` for this one graph (ReLU MLP policy, then the
[Quadrotor6D][reachopt.systems.Quadrotor6D] step written out by hand), not from reachopt's graph or bound code:

* ReLU: chord above; below slope 1 if ``u > -l`` else 0 (``BoundRelu``, adaptive lower bound);
* ``|x|``: chord of ``[min(l, 0), max(u, 0)]`` above; below ``-x`` if ``u <= 0``, ``x`` if ``l >= 0``,
  else ``0`` (``BoundAbs``); its output bounds by interval arithmetic (``ibp_intermediate``);
* ``x * y``: McCormick planes through ``x``'s lower end, ``y_l x + x_l y - x_l y_l <= x y <=
  y_u x + x_l y - x_l y_u`` (``BoundMul``, ``middle=False``), ``x`` the first factor as written;
* every ReLU pre-activation bounded by a backward pass to the input (CROWN intermediate bounds); the
  factors ``cd v``, ``|v|``, ``v_j`` are exact (affine in the input, or IBP of one).

``python tests/test_tightness_reference.py --write`` regenerates the file (policy weights, input boxes and
reference boxes); the tests check that the stored boxes are reproduced, that they contain 10^4 sampled
next states per box (they are sound), and that reachopt's CROWN box is inside every reference box.
"""

from __future__ import annotations

import itertools
import json
import sys
from pathlib import Path

import torch

import reachopt as ro
from reachopt.bounds.crown import crown_bounds

DT = torch.float64
DATA = Path(__file__).parent / "data" / "tightness" / "quadrotor_reference.json"
HIDDEN = (16, 16)
DT_STEP, CD, CC = 0.4, 0.01, 0.005


# ----------------------------------------------------------------------------- the reference CROWN
def _relu_planes(l, u):
    """``(k_l, k_u, b_u)`` of ReLU over ``[l, u]`` (lower offset 0)."""
    active, dead = l >= 0, u <= 0
    k_u = torch.where(active, torch.ones_like(l), torch.where(dead, torch.zeros_like(l), u / (u - l).clamp(min=1e-300)))
    b_u = torch.where(active | dead, torch.zeros_like(l), -l * k_u)
    k_l = torch.where(active, torch.ones_like(l), torch.where(dead, torch.zeros_like(l), (u > -l).to(l.dtype)))
    return k_l, k_u, b_u


def _concretize(coef, const, lo, up):
    """``max`` of ``coef @ x + const`` over the box (rows of ``coef``)."""
    return const + coef.clamp(min=0) @ up + coef.clamp(max=0) @ lo


def _backward(lam, layers, pre, depth):
    """Back-substitute ``lam @ z_depth`` (upper-bound rows; ``z_i`` the output of linear layer ``i``, before its
    ReLU) through the MLP to the input; returns ``(coefficients on x, constant)``."""
    const = torch.zeros(lam.shape[0], dtype=DT)
    for i in range(depth, -1, -1):
        w, b = layers[i]
        const = const + lam @ b
        lam = lam @ w
        if i > 0:
            k_l, k_u, b_u = _relu_planes(*pre[i - 1])
            pos, neg = lam.clamp(min=0), lam.clamp(max=0)
            const = const + pos @ b_u
            lam = pos * k_u + neg * k_l
    return lam, const


def _pre_activation_bounds(layers, lo, up):
    """CROWN bounds of every hidden pre-activation (each layer by a backward pass to the input)."""
    pre = []
    for depth in range(len(layers) - 1):
        n = layers[depth][0].shape[0]
        rows = torch.cat([torch.eye(n, dtype=DT), -torch.eye(n, dtype=DT)])
        val = _concretize(*_backward(rows, layers, pre, depth), lo, up)
        pre.append((-val[n:], val[:n]))
    return pre


def reference_crown(layers, lo, up):
    """auto_LiRPA-style CROWN box of the quadrotor step (no acceleration limit) over ``[lo, up]`` (``[6]``)."""
    pre = _pre_activation_bounds(layers, lo, up)
    vl, vu = lo[3:], up[3:]
    rows = torch.cat([torch.eye(6, dtype=DT), -torch.eye(6, dtype=DT)])
    # out = W_x x + W_a a + W_d d + W_q q: d_i = (cd v_i) |v_i|, q = (vy vz, vz vx, vx vy)
    w_x = torch.eye(6, dtype=DT)
    w_x[0:3, 3:6] = DT_STEP * torch.eye(3, dtype=DT)
    w_a = torch.zeros(6, 3, dtype=DT)
    w_a[3:6] = DT_STEP * torch.eye(3, dtype=DT)
    w_d, w_q = -w_a, -CC * w_a  # v+ = v + dt (a - d - cc q)
    coef_a, const = _backward(rows @ w_a, layers, pre, len(layers) - 1)
    lam_x = rows @ w_x + coef_a
    lam_x, const = _drag_backward(rows @ w_d, vl, vu, lam_x, const)
    lam_x, const = _coupling_backward(rows @ w_q, vl, vu, lam_x, const)
    val = _concretize(lam_x, const, lo, up)
    return -val[6:], val[:6]


def _abs_planes(l, u):
    """auto_LiRPA's ``|x|`` planes: ``(k_l, b_l, k_u, b_u)``."""
    xl, xu = l.clamp(max=0), torch.maximum(u.clamp(min=0), l.clamp(max=0) + 1e-8)
    k_u = (xu.abs() - xl.abs()) / (xu - xl)
    b_u = xl.abs() - k_u * xl
    neg, pos = xu <= 0, xl >= 0
    k_l = neg.to(DT) * -1.0 + pos.to(DT)
    b_l = (neg | pos).to(DT) * (xl.abs() - k_l * xl)
    return k_l, b_l, k_u, b_u


def _mccormick(xl, xu, yl, yu):
    """``(a_l, c_l, e_l, a_u, c_u, e_u)``: planes ``a x + c y + e`` below / above ``x y``."""
    return yl, xl, -xl * yl, yu, xl, -xl * yu


def _drag_backward(lam, vl, vu, lam_x, const):
    """Back-substitute ``lam @ d`` with ``d_i = (cd v_i) * |v_i|`` (mul over abs) into the state."""
    al = torch.where((vl < 0) & (vu > 0), torch.zeros_like(vl), torch.minimum(vl.abs(), vu.abs()))
    au = torch.maximum(vl.abs(), vu.abs())
    sl, su = torch.minimum(CD * vl, CD * vu), torch.maximum(CD * vl, CD * vu)
    a_l, c_l, e_l, a_u, c_u, e_u = _mccormick(sl, su, al, au)
    k_l, b_l, k_u, b_u = _abs_planes(vl, vu)
    pos, neg = lam.clamp(min=0), lam.clamp(max=0)
    coef_s = pos * a_u + neg * a_l  # on cd v
    coef_abs = pos * c_u + neg * c_l  # on |v|
    const = const + (pos * e_u + neg * e_l).sum(-1)
    cp, cn = coef_abs.clamp(min=0), coef_abs.clamp(max=0)
    const = const + (cp * b_u + cn * b_l).sum(-1)
    lam_x = lam_x.clone()
    lam_x[:, 3:6] += CD * coef_s + cp * k_u + cn * k_l
    return lam_x, const


def _coupling_backward(lam, vl, vu, lam_x, const):
    """Back-substitute ``lam @ q`` with ``q = (vy vz, vz vx, vx vy)`` (first factor as written)."""
    lam_x = lam_x.clone()
    for c, (j, k) in enumerate(((1, 2), (2, 0), (0, 1))):
        a_l, c_l, e_l, a_u, c_u, e_u = _mccormick(vl[j], vu[j], vl[k], vu[k])
        pos, neg = lam[:, c].clamp(min=0), lam[:, c].clamp(max=0)
        lam_x[:, 3 + j] += pos * a_u + neg * a_l
        lam_x[:, 3 + k] += pos * c_u + neg * c_l
        const = const + pos * e_u + neg * e_l
    return lam_x, const


# ----------------------------------------------------------------------------- the problem
def _loop(weights) -> ro.ClosedLoop:
    policy = ro.policies.MLP(6, list(HIDDEN), 3).double()
    linears = [m for m in policy.modules() if isinstance(m, torch.nn.Linear)]
    with torch.no_grad():
        for lin, (w, b) in zip(linears, weights, strict=True):
            lin.weight.copy_(torch.tensor(w, dtype=DT))
            lin.bias.copy_(torch.tensor(b, dtype=DT))
    return ro.ClosedLoop(ro.systems.Quadrotor6D(dt=DT_STEP, cd=CD, cc=CC), policy).double()


def _layers(weights):
    return [(torch.tensor(w, dtype=DT), torch.tensor(b, dtype=DT)) for w, b in weights]


def generate() -> dict:
    """Policy weights, input boxes (velocities crossing 0, one-signed, mixed) and their reference boxes."""
    g = torch.Generator().manual_seed(2026)
    sizes = (6, *HIDDEN, 3)
    weights = []
    for i, o in itertools.pairwise(sizes):
        w = (2 * torch.rand(o, i, generator=g, dtype=DT) - 1) * (6.0 / (i + o)) ** 0.5
        weights.append((w.tolist(), (0.1 * torch.randn(o, generator=g, dtype=DT)).tolist()))
    boxes = []
    for case in range(24):
        c = torch.randn(6, generator=g, dtype=DT) * torch.tensor([1, 1, 1, 2, 2, 2], dtype=DT)
        r = (0.05 + torch.rand(6, generator=g, dtype=DT)) * (0.5 if case % 3 else 2.0)
        if case % 4 == 0:
            c[3:] = 0.1 * c[3:]  # velocities crossing zero
        lo, up = c - r, c + r
        ref_lo, ref_up = reference_crown(_layers(weights), lo, up)
        boxes.append({"input": [lo.tolist(), up.tolist()], "reference": [ref_lo.tolist(), ref_up.tolist()]})
    return {"source": "tests/test_tightness_reference.py (reference CROWN, auto_LiRPA 0.7 relaxations)",
            "system": {"dt": DT_STEP, "cd": CD, "cc": CC}, "hidden": list(HIDDEN), "weights": weights,
            "boxes": boxes}


# ----------------------------------------------------------------------------- tests
def _data() -> dict:
    return json.loads(DATA.read_text())


def test_stored_reference_boxes_are_reproduced():
    data = _data()
    layers = _layers(data["weights"])
    for case in data["boxes"]:
        lo, up = (torch.tensor(v, dtype=DT) for v in case["input"])
        ref_lo, ref_up = reference_crown(layers, lo, up)
        assert torch.allclose(ref_lo, torch.tensor(case["reference"][0], dtype=DT), rtol=1e-12, atol=1e-12)
        assert torch.allclose(ref_up, torch.tensor(case["reference"][1], dtype=DT), rtol=1e-12, atol=1e-12)


def test_reference_boxes_are_sound():
    data = _data()
    loop = _loop(data["weights"])
    g = torch.Generator().manual_seed(0)
    for case in data["boxes"]:
        box = ro.Box(*case["input"], dtype=DT)
        x = torch.cat([box.sample(10_000, generator=g), box.corners()])
        nxt = loop(x).detach()
        ref = ro.Box(*case["reference"], dtype=DT)
        assert bool(ref.contains(nxt, tol=1e-9).all())


def test_crown_never_looser_than_reference():
    """reachopt's CROWN box lies inside auto_LiRPA-style CROWN's on every stored box (``v |v|`` is one node)."""
    data = _data()
    loop = _loop(data["weights"])
    assert "mul_abs" in loop.graph.op_counts()
    graph = loop.graph.materialize(DT)
    lo = torch.tensor([c["input"][0] for c in data["boxes"]], dtype=DT)
    up = torch.tensor([c["input"][1] for c in data["boxes"]], dtype=DT)
    ref_lo = torch.tensor([c["reference"][0] for c in data["boxes"]], dtype=DT)
    ref_up = torch.tensor([c["reference"][1] for c in data["boxes"]], dtype=DT)
    ours_lo, ours_up = crown_bounds(graph, lo, up)
    tol = 1e-10 * (1 + ref_up.abs() + ref_lo.abs())
    assert bool((ours_lo >= ref_lo - tol).all()), (ref_lo - ours_lo).max()
    assert bool((ours_up <= ref_up + tol).all()), (ours_up - ref_up).max()
    gain = ((ref_up - ref_lo) - (ours_up - ours_lo)) / (ref_up - ref_lo)
    assert float(gain.max().detach()) > 0  # strictly tighter somewhere: the drag term is relaxed as one function


if __name__ == "__main__" and "--write" in sys.argv:
    DATA.parent.mkdir(parents=True, exist_ok=True)
    DATA.write_text(json.dumps(generate(), indent=0))
    print(f"wrote {DATA}")


def test_mul_abs_planes_inside_the_two_step_planes():
    """Per interval, ``mul_abs``'s default planes have the two-step (McCormick, then abs) slopes and offsets at least
    as tight, for either sign of the scale and either factor order: the dominance the CROWN test relies on."""
    from reachopt.primitives import PRIMITIVES

    g = torch.Generator().manual_seed(5)
    n = 2000
    c = 3 * torch.randn(n, generator=g, dtype=DT)
    lo = 2 * torch.randn(n, generator=g, dtype=DT)
    up = lo + torch.rand(n, generator=g, dtype=DT) * 3
    first = (torch.arange(n) % 2).to(DT)
    rel = PRIMITIVES["mul_abs"].relax(lo, up, {"scale": c, "abs_first": first})
    k_l, b_l, k_u, b_u = _abs_planes(lo, up)
    sl, su = torch.minimum(c * lo, c * up), torch.maximum(c * lo, c * up)
    al = torch.where((lo < 0) & (up > 0), torch.zeros_like(lo), torch.minimum(lo.abs(), up.abs()))
    au = torch.maximum(lo.abs(), up.abs())
    for is_first in (False, True):
        m = first == float(is_first)
        planes = _mccormick(al, au, sl, su) if is_first else _mccormick(sl, su, al, au)
        a_l, cc_l, e_l, a_u, cc_u, e_u = planes
        coef = [(a_l, cc_l, e_l, rel.k_l, rel.b_l, -1.0), (a_u, cc_u, e_u, rel.k_u, rel.b_u, 1.0)]
        for a, cc, e, k_ours, b_ours, side in coef:
            coef_s, coef_abs = (cc, a) if is_first else (a, cc)
            use_up = (coef_abs >= 0) == (side > 0)
            k_two = coef_s * c + coef_abs * torch.where(use_up, k_u, k_l)
            b_two = e + coef_abs * torch.where(use_up, b_u, b_l)
            assert torch.allclose(k_ours[m], k_two[m], rtol=1e-12, atol=1e-12)
            slack = side * (b_two - b_ours)[m]  # >= 0: ours at least as tight on the whole interval
            assert bool((slack >= -1e-9 * (1 + b_two[m].abs())).all())

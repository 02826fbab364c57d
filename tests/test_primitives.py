"""Per-primitive relaxations: sound over many random intervals, in float64.

For every elementwise primitive ``f`` and interval ``[l, u]`` the planes must satisfy
``k_l x + b_l <= f(x) <= k_u x + b_u`` on dense samples of ``[l, u]`` and at its endpoints, and
``interval()`` must contain every sample and be attained (it is an exact range).
"""

from __future__ import annotations

import math

import pytest
import torch

from reachopt.primitives import PRIMITIVES

DT = torch.float64
N_INTERVALS = 400
N_DENSE = 400
GEN_SEED = 1234

ELEMENTWISE = ["relu", "tanh", "sigmoid", "sin", "cos", "square", "abs", "clamp", "mul_abs"]


def _tol(*ts: torch.Tensor) -> torch.Tensor:
    """Absolute tolerance ~1e-9 scaled by the magnitude of the quantities compared."""
    scale = sum(t.abs() for t in ts)
    return 1e-9 * (1 + scale)


def random_intervals(op: str, n: int = N_INTERVALS, seed: int = GEN_SEED) -> tuple[torch.Tensor, torch.Tensor]:
    """Intervals of many kinds: narrow, wide, huge, degenerate, crossing kinks, > 2 pi for sin/cos."""
    g = torch.Generator().manual_seed(seed)
    k = n // 8

    def r(m, lo, hi):
        return lo + (hi - lo) * torch.rand(m, generator=g, dtype=DT)

    kinds = [
        ((-3, 3), None),  # narrow: widths 1e-8 .. 1e-3
        ((-3, 3), (0.1, 4)),  # moderate
        ((-10, 10), (4, 20)),  # wide
        ((-50, 50), (2 * math.pi, 6 * math.pi - 0.1)),  # sin/cos: wider than 2 pi
        ((-1e3, 1e3), (10, 200)),  # huge, far from 0
        ((-5, 5), (0, 0)),  # degenerate l == u
        ((-0.5, 0.5), (0.01, 3)),  # crossing 0 (kinks of relu / abs)
        ((-1e-3, 1e-3), (0, 1e-2)),  # tiny around 0
    ]
    centers, widths = [], []
    for i, ((c_lo, c_hi), w_range) in enumerate(kinds):
        m = k if i < len(kinds) - 1 else n - k * (len(kinds) - 1)
        centers.append(r(m, c_lo, c_hi))
        widths.append(10 ** r(m, -8, -3) if w_range is None else r(m, *w_range))
    c, w = torch.cat(centers), torch.cat(widths)
    l, u = c - w / 2, c + w / 2
    return l, u


def clamp_params(n: int, seed: int = 99) -> dict[str, torch.Tensor]:
    """Per-element clamp limits: two-sided, one-sided infinite (either side), and narrow."""
    g = torch.Generator().manual_seed(seed)
    lo = -3 + 4 * torch.rand(n, generator=g, dtype=DT)
    hi = lo + 3 * torch.rand(n, generator=g, dtype=DT)
    kind = torch.arange(n) % 4
    lo = torch.where(kind == 1, torch.full_like(lo, -math.inf), lo)
    hi = torch.where(kind == 2, torch.full_like(hi, math.inf), hi)
    hi = torch.where(kind == 3, lo, hi)  # lo == hi: constant
    return {"lo": lo, "hi": hi}


def mul_abs_params(n: int, seed: int = 7) -> dict[str, torch.Tensor]:
    """Per-element scales of ``c x |x|`` (either sign, some 0) and factor orders."""
    g = torch.Generator().manual_seed(seed)
    scale = 4 * torch.rand(n, generator=g, dtype=DT) - 2
    scale = torch.where(torch.arange(n) % 9 == 0, torch.zeros_like(scale), scale)
    return {"scale": scale, "abs_first": (torch.arange(n) % 2).to(DT)}


def params_for(op: str, n: int) -> dict[str, torch.Tensor]:
    if op == "mul_abs":
        return mul_abs_params(n)
    return clamp_params(n) if op == "clamp" else {}


def dense_points(l: torch.Tensor, u: torch.Tensor, m: int = N_DENSE, seed: int = 5) -> torch.Tensor:
    """``[n, m]`` points: a uniform grid, random points, both endpoints and 0 / clamp kinks when inside."""
    g = torch.Generator().manual_seed(seed)
    t = torch.cat([torch.linspace(0, 1, m // 2, dtype=DT).expand(l.shape[0], -1),
                   torch.rand(l.shape[0], m // 2, generator=g, dtype=DT)], dim=1)
    x = l[:, None] + t * (u - l)[:, None]
    zero = torch.zeros_like(l).clamp(l, u)[:, None]
    return torch.cat([l[:, None], u[:, None], zero, x], dim=1)


def with_kinks(x: torch.Tensor, l: torch.Tensor, u: torch.Tensor, p: dict[str, torch.Tensor]) -> torch.Tensor:
    """Add the clamp limits (clipped into the interval) as sample points."""
    if not p:
        return x
    extra = [torch.nan_to_num(v, posinf=0.0, neginf=0.0)[:, None] for k, v in p.items() if k in ("lo", "hi")]
    extra = [torch.minimum(torch.maximum(e, l[:, None]), u[:, None]) for e in extra]
    return torch.cat([x, *extra], dim=1)


def trail(p: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v[:, None] for k, v in p.items()}


def check_planes(op, l, u, p, k_l, b_l, k_u, b_u):
    rec = PRIMITIVES[op]
    x = with_kinks(dense_points(l, u), l, u, p)
    fx = rec.forward(x, trail(p))
    low = k_l[:, None] * x + b_l[:, None]
    up = k_u[:, None] * x + b_u[:, None]
    assert bool(torch.isfinite(low).all() and torch.isfinite(up).all()), f"{op}: non-finite plane"
    viol_l = (low - fx) - _tol(fx, k_l[:, None] * x)
    viol_u = (fx - up) - _tol(fx, k_u[:, None] * x)
    bad_l, bad_u = viol_l.max(1).values > 0, viol_u.max(1).values > 0
    if bool(bad_l.any()):
        i = int(bad_l.nonzero()[0])
        raise AssertionError(f"{op} lower plane above f on [{l[i].item()}, {u[i].item()}]: "
                             f"excess {viol_l[i].max().item()}")
    if bool(bad_u.any()):
        i = int(bad_u.nonzero()[0])
        raise AssertionError(f"{op} upper plane below f on [{l[i].item()}, {u[i].item()}]: "
                             f"excess {viol_u[i].max().item()}")


# ----------------------------------------------------------------------------- default relaxation
@pytest.mark.parametrize("op", ELEMENTWISE)
def test_default_relaxation_is_sound(op):
    l, u = random_intervals(op)
    p = params_for(op, l.shape[0])
    rel = PRIMITIVES[op].relax(l, u, p)
    for t in rel:
        assert t.shape == l.shape and t.dtype == DT
    check_planes(op, l, u, p, *rel)


@pytest.mark.parametrize("op", ELEMENTWISE)
def test_relaxation_exact_for_degenerate_intervals(op):
    """With ``l == u`` both planes pass through ``f(l)`` (within tolerance)."""
    g = torch.Generator().manual_seed(3)
    l = -4 + 8 * torch.rand(64, generator=g, dtype=DT)
    p = params_for(op, 64)
    rel = PRIMITIVES[op].relax(l, l.clone(), p)
    fl = PRIMITIVES[op].forward(l, p)
    assert torch.allclose(rel.k_l * l + rel.b_l, fl, atol=1e-9)
    assert torch.allclose(rel.k_u * l + rel.b_u, fl, atol=1e-9)


@pytest.mark.parametrize("op", ELEMENTWISE)
def test_relax_with_random_slopes_is_sound(op):
    l, u = random_intervals(op, seed=77)
    p = params_for(op, l.shape[0])
    g = torch.Generator().manual_seed(11)
    k_l = 4 * torch.randn(l.shape, generator=g, dtype=DT)
    k_u = 4 * torch.randn(l.shape, generator=g, dtype=DT)
    rec = PRIMITIVES[op]
    k_l, k_u = rec.project_slopes(l, u, k_l, k_u)
    rel = rec.relax_with_slopes(l, u, k_l, k_u, p)
    check_planes(op, l, u, p, *rel)


@pytest.mark.parametrize("op", ELEMENTWISE)
def test_offsets_sound_for_any_slope(op):
    """``offsets`` gives min/max of ``f(x) - k x``: any slope yields a sound pair of planes."""
    l, u = random_intervals(op, seed=21)
    p = params_for(op, l.shape[0])
    g = torch.Generator().manual_seed(12)
    k = 3 * torch.randn(l.shape, generator=g, dtype=DT)
    if op in ("sin", "cos"):  # offsets are exact for slope != 0 only on intervals narrower than 6 pi
        k = torch.where(u - l >= 6 * math.pi - 1e-9, torch.zeros_like(k), k)
    lo, hi = PRIMITIVES[op].offsets(l, u, k, p)
    check_planes(op, l, u, p, k, lo, k, hi)
    # and the offsets are attained (exact): some sample point is close to each extreme
    x = with_kinks(dense_points(l, u, m=2000), l, u, p)
    g_x = PRIMITIVES[op].forward(x, trail(p)) - k[:, None] * x
    width = (u - l).abs()
    slack = 1e-6 * (1 + g_x.abs().max(1).values) + 1e-3 * width * (1 + k.abs())
    assert bool((g_x.min(1).values - lo <= slack).all())
    assert bool((hi - g_x.max(1).values <= slack).all())


@pytest.mark.parametrize("op", ELEMENTWISE)
def test_interval_contains_samples_and_is_attained(op):
    l, u = random_intervals(op, seed=31)
    p = params_for(op, l.shape[0])
    rec = PRIMITIVES[op]
    lo, hi = rec.interval(l, u, p)
    assert bool((lo <= hi).all())
    x = with_kinks(dense_points(l, u, m=2000), l, u, p)
    fx = rec.forward(x, trail(p))
    assert bool((fx >= lo[:, None] - _tol(fx)).all()), f"{op}: sample below interval"
    assert bool((fx <= hi[:, None] + _tol(fx)).all()), f"{op}: sample above interval"
    # attained: the exact range's ends are hit up to sampling resolution (Lipschitz <= 2 |x| + 1 here)
    lip = 2 * torch.maximum(l.abs(), u.abs()) + 1
    slack = 1e-9 * (1 + fx.abs().max(1).values) + (u - l) / 500 * lip
    assert bool((fx.min(1).values - lo <= slack).all()), f"{op}: interval lower end not attained"
    assert bool((hi - fx.max(1).values <= slack).all()), f"{op}: interval upper end not attained"


def test_relu_relaxation_matches_crown_closed_form():
    l = torch.tensor([-2.0, -1.0, 0.5, -3.0, -1.0], dtype=DT)
    u = torch.tensor([1.0, 3.0, 2.0, -1.0, 1.5], dtype=DT)
    rel = PRIMITIVES["relu"].relax(l, u, {})
    # unstable: upper chord u/(u-l) (x - l); lower slope 1 if u > -l else 0 (Zhang et al. 2018;
    # the tie u == -l may go either way, both are sound)
    assert torch.allclose(rel.k_u[[0, 1, 4]], torch.tensor([1 / 3, 3 / 4, 3 / 5], dtype=DT))
    assert torch.allclose(rel.b_u[[0, 1, 4]], torch.tensor([2 / 3, 3 / 4, 3 / 5], dtype=DT))
    assert rel.k_l.tolist() == [0.0, 1.0, 1.0, 0.0, 1.0]
    # stable: exact
    assert rel.k_u[2] == 1 and rel.b_u[2] == 0 and rel.k_u[3] == 0 and rel.b_u[3] == 0


def test_sin_wide_interval_uses_exact_range():
    l = torch.tensor([0.0, -100.0], dtype=DT)
    u = torch.tensor([2 * math.pi + 0.1, 100.0], dtype=DT)
    rel = PRIMITIVES["sin"].relax(l, u, {})
    assert torch.allclose(rel.k_l, torch.zeros(2, dtype=DT)) and torch.allclose(rel.k_u, torch.zeros(2, dtype=DT))
    assert torch.allclose(rel.b_l, -torch.ones(2, dtype=DT), atol=1e-12)
    assert torch.allclose(rel.b_u, torch.ones(2, dtype=DT), atol=1e-12)


def test_relaxations_differentiable_in_bounds():
    """Relaxations keep autograd in the interval ends (needed for training through CROWN)."""
    l = torch.tensor([-0.5, 0.2], dtype=DT, requires_grad=True)
    u = torch.tensor([0.7, 1.1], dtype=DT, requires_grad=True)
    for op in ELEMENTWISE:
        p = params_for(op, 2)
        rel = PRIMITIVES[op].relax(l, u, p)
        total = sum(t.sum() for t in rel)
        grads = [g for g in torch.autograd.grad(total, (l, u), allow_unused=True) if g is not None]
        assert grads, f"{op}: relaxation does not depend on the interval ends"
        assert all(bool(torch.isfinite(g).all()) for g in grads), f"{op}: non-finite gradient"


# ----------------------------------------------------------------------------- bilinear
def _bilinear_boxes(n: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    cx, cy = 5 * torch.randn(n, generator=g, dtype=DT), 5 * torch.randn(n, generator=g, dtype=DT)
    wx = torch.rand(n, generator=g, dtype=DT) * 10 ** (4 * torch.rand(n, generator=g, dtype=DT) - 2)
    wy = torch.rand(n, generator=g, dtype=DT) * 10 ** (4 * torch.rand(n, generator=g, dtype=DT) - 2)
    wx[: n // 10] = 0.0  # degenerate factors
    return cx - wx / 2, cx + wx / 2, cy - wy / 2, cy + wy / 2


def _grid(lx, ux, ly, uy, m: int = 40):
    t = torch.linspace(0, 1, m, dtype=DT)
    tx, ty = torch.meshgrid(t, t, indexing="ij")
    tx, ty = tx.reshape(-1), ty.reshape(-1)
    x = lx[:, None] + tx * (ux - lx)[:, None]
    y = ly[:, None] + ty * (uy - ly)[:, None]
    return x, y


def _check_bilinear(rel, x, y):
    a_l, c_l, e_l, a_u, c_u, e_u = (t[:, None] if t.dim() == 1 else t for t in rel)
    xy = x * y
    low = a_l * x + c_l * y + e_l
    up = a_u * x + c_u * y + e_u
    tol = 1e-9 * (1 + xy.abs() + (a_l * x).abs() + (c_l * y).abs() + (a_u * x).abs() + (c_u * y).abs())
    assert bool((low <= xy + tol).all()), f"lower plane above x*y by {(low - xy).max().item()}"
    assert bool((up >= xy - tol).all()), f"upper plane below x*y by {(xy - up).max().item()}"


def test_bilinear_relax_sound():
    lx, ux, ly, uy = _bilinear_boxes(300, 0)
    rec = PRIMITIVES["mul"]
    x, y = _grid(lx, ux, ly, uy)
    _check_bilinear(rec.relax(lx, ux, ly, uy), x, y)
    lo, hi = rec.interval(lx, ux, ly, uy)
    xy = x * y
    assert bool((xy >= lo[:, None] - 1e-9 * (1 + xy.abs())).all())
    assert bool((xy <= hi[:, None] + 1e-9 * (1 + xy.abs())).all())
    # the grid contains the corners, where the extremes of x*y are attained
    assert torch.allclose(xy.min(1).values, lo) and torch.allclose(xy.max(1).values, hi)
    assert torch.equal(rec.forward(x, y), xy)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_bilinear_relax_mixed_sound(seed):
    lx, ux, ly, uy = _bilinear_boxes(200, seed)
    g = torch.Generator().manual_seed(seed + 10)
    t_l = torch.rand(lx.shape, generator=g, dtype=DT)
    t_u = torch.rand(lx.shape, generator=g, dtype=DT)
    t_l[:20], t_u[:20] = 0.0, 0.0
    t_l[20:40], t_u[20:40] = 1.0, 1.0
    x, y = _grid(lx, ux, ly, uy, m=30)
    _check_bilinear(PRIMITIVES["mul"].relax_mixed(lx, ux, ly, uy, t_l, t_u), x, y)


def test_bilinear_planes_tight_at_corners():
    """McCormick planes touch x*y at their defining corners."""
    lx, ux, ly, uy = (torch.tensor([v], dtype=DT) for v in (-1.0, 2.0, 0.5, 3.0))
    rel = PRIMITIVES["mul"].relax(lx, ux, ly, uy)
    assert torch.allclose(rel.a_l * lx + rel.c_l * ly + rel.e_l, lx * ly)
    assert torch.allclose(rel.a_u * lx + rel.c_u * uy + rel.e_u, lx * uy)


def test_register_encoding_attaches_to_record():
    from reachopt.errors import UnsupportedOperationError
    from reachopt.primitives import register_encoding

    rec = PRIMITIVES["relu"]
    with pytest.raises(UnsupportedOperationError, match="test-backend-xyz"):
        rec.encoding("test-backend-xyz")

    @register_encoding("relu", "test-backend-xyz")
    def _enc(*args):
        return "encoded"

    try:
        assert rec.encoding("test-backend-xyz")() == "encoded"
    finally:
        rec.encodings.pop("test-backend-xyz", None)


def test_broadcast_shape_matches_torch():
    from reachopt.primitives.base import broadcast_shape

    for shapes in [((2, 1, 3, 1), (2, 1, 3, 1), (1, 1, 3, 10)), ((3,), (2, 1)), ((), (4,)), ((5, 0), (1, 1)),
                   ((1, 1, 3), (2, 1, 3), (2, 4, 1))]:
        assert broadcast_shape(*shapes) == tuple(torch.broadcast_shapes(*shapes)), shapes
    with pytest.raises(ValueError, match="do not broadcast"):
        broadcast_shape((2, 3), (3, 3))

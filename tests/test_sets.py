"""Box and Ball: validation, geometry, partitions, sampling and corners."""

from __future__ import annotations

import math

import pytest
import torch

import reachopt as ro
from reachopt.errors import InvalidSetError


# ----------------------------------------------------------------------------- validation
def test_shape_mismatch_names_both_shapes():
    with pytest.raises(InvalidSetError, match=r"shape \(2,\).*shape \(3,\)"):
        ro.Box([0.0, 0.0], [1.0, 1.0, 1.0])


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_nonfinite_values_name_the_dimension(bad):
    with pytest.raises(InvalidSetError, match=r"lower has NaN or infinite values in dimension\(s\) \[2\]"):
        ro.Box([0.0, 0.0, bad], [1.0, 1.0, 1.0])
    with pytest.raises(InvalidSetError, match=r"upper has NaN or infinite values in dimension\(s\) \[0\]"):
        ro.Box([0.0, 0.0], [bad, 1.0])


def test_inverted_bounds_name_the_dimension():
    with pytest.raises(InvalidSetError, match=r"lower > upper in dimension\(s\) \[1\]"):
        ro.Box([0.0, 2.0, 0.0], [1.0, 1.0, 1.0])
    with pytest.raises(InvalidSetError, match=r"dimension\(s\) \[0, 2\]"):
        ro.Box([3.0, 0.0, 3.0], [1.0, 1.0, 1.0])


def test_batched_validation_names_the_dimension():
    lo = torch.zeros(4, 3)
    up = torch.ones(4, 3)
    lo[2, 1] = 5.0
    with pytest.raises(InvalidSetError, match=r"dimension\(s\) \[1\]"):
        ro.Box(lo, up)


def test_invalid_set_error_is_a_value_error():
    with pytest.raises(ValueError):
        ro.Box([1.0], [0.0])


def test_empty_box_rejected():
    with pytest.raises(InvalidSetError, match="at least one dimension"):
        ro.Box(torch.zeros(0), torch.zeros(0))


def test_degenerate_box_allowed():
    b = ro.Box([1.0, 2.0], [1.0, 2.0])
    assert torch.equal(b.width, torch.zeros(2))
    assert float(b.volume()) == 0.0


# ----------------------------------------------------------------------------- geometry
def test_center_width_radius_volume():
    b = ro.Box([-1.0, 0.0, 2.0], [1.0, 4.0, 2.5], dtype=torch.float64)
    assert b.dtype == torch.float64
    assert torch.allclose(b.center, torch.tensor([0.0, 2.0, 2.25], dtype=torch.float64))
    assert torch.allclose(b.width, torch.tensor([2.0, 4.0, 0.5], dtype=torch.float64))
    assert torch.allclose(b.radius, torch.tensor([1.0, 2.0, 0.25], dtype=torch.float64))
    assert float(b.volume()) == pytest.approx(4.0)
    assert float(b.volume(dims=(0, 1))) == pytest.approx(8.0)
    assert b.dim == 3
    assert b.batch_shape == torch.Size([])


def test_from_center():
    b = ro.Box.from_center([1.0, 2.0], 0.5)
    assert torch.allclose(b.lower, torch.tensor([0.5, 1.5]))
    assert torch.allclose(b.upper, torch.tensor([1.5, 2.5]))
    with pytest.raises(InvalidSetError, match="negative radius"):
        ro.Box.from_center([0.0, 0.0], [-1.0, 1.0])


def test_contains_points_and_boxes():
    b = ro.Box([0.0, 0.0], [1.0, 2.0])
    pts = torch.tensor([[0.5, 1.0], [0.0, 0.0], [1.0, 2.0], [1.1, 1.0], [0.5, -0.01]])
    assert b.contains(pts).tolist() == [True, True, True, False, False]
    assert b.contains(pts, tol=0.2).tolist() == [True] * 5
    assert b.contains(ro.Box([0.2, 0.2], [0.8, 1.9]))
    assert not b.contains(ro.Box([0.2, 0.2], [1.2, 1.9]))
    assert b.contains(ro.Box([0.2, 0.2], [1.2, 1.9]), tol=0.25)


def test_intersects_and_intersection():
    a = ro.Box([0.0, 0.0], [2.0, 2.0])
    b = ro.Box([1.0, -1.0], [3.0, 1.0])
    c = ro.Box([2.5, 2.5], [3.0, 3.0])
    touching = ro.Box([2.0, 0.0], [3.0, 1.0])
    assert a.intersects(b) and b.intersects(a)
    assert not a.intersects(c)
    assert a.intersects(touching)  # closed boxes
    inter = a.intersection(b)
    assert torch.equal(inter.lower, torch.tensor([1.0, 0.0]))
    assert torch.equal(inter.upper, torch.tensor([2.0, 1.0]))
    assert a.intersection(c) is None
    assert torch.equal(a.intersection(touching).width, torch.tensor([0.0, 1.0]))


def test_hull_of_two_and_of_batch():
    a = ro.Box([0.0, 0.0], [1.0, 1.0])
    b = ro.Box([-1.0, 0.5], [0.5, 3.0])
    h = a.hull(b)
    assert torch.equal(h.lower, torch.tensor([-1.0, 0.0]))
    assert torch.equal(h.upper, torch.tensor([1.0, 3.0]))
    assert h.contains(a) and h.contains(b)
    batch = ro.Box(torch.stack([a.lower, b.lower]), torch.stack([a.upper, b.upper]))
    hb = batch.hull()
    assert torch.equal(hb.lower, h.lower) and torch.equal(hb.upper, h.upper)
    assert a.hull() is a
    hh = ro.Box.hull_of([a, b])
    assert torch.equal(hh.lower, h.lower) and torch.equal(hh.upper, h.upper)


def test_batched_indexing():
    batch = ro.Box(torch.zeros(3, 2), torch.ones(3, 2) * torch.tensor([[1.0], [2.0], [3.0]]))
    assert batch.batch_shape == torch.Size([3])
    assert torch.equal(batch[1].upper, torch.tensor([2.0, 2.0]))
    with pytest.raises(IndexError):
        ro.Box([0.0], [1.0])[0]


# ----------------------------------------------------------------------------- split
@pytest.mark.parametrize("cells", [1, 3, (2, 1, 4)])
def test_split_cells_tile_the_box_exactly(cells):
    box = ro.Box([-1.0, 0.5, 2.0], [1.0, 1.5, 2.3], dtype=torch.float64)
    parts = box.split(cells)
    counts = [cells] * 3 if isinstance(cells, int) else list(cells)
    n_cells = math.prod(counts)
    assert parts.lower.shape == (n_cells, 3)
    # hull equals the box
    h = parts.hull()
    assert torch.allclose(h.lower, box.lower, atol=1e-15) and torch.allclose(h.upper, box.upper, atol=1e-15)
    # volumes add up: no overlaps of positive volume, no gaps (with coverage below)
    assert float(parts.volume().sum()) == pytest.approx(float(box.volume()), rel=1e-12)
    # every cell has the grid width
    expected_w = box.width / torch.tensor(counts, dtype=torch.float64)
    assert torch.allclose(parts.width, expected_w.expand_as(parts.width), rtol=1e-12)
    # every sample of the box lies in at least one cell
    pts = box.sample(4000, generator=torch.Generator().manual_seed(1))
    inside = (pts[:, None, :] >= parts.lower[None] - 1e-15) & (pts[:, None, :] <= parts.upper[None] + 1e-15)
    n_in = inside.all(-1).sum(-1)
    assert bool((n_in >= 1).all())
    # interior points of the cells' centres lie in exactly one cell
    ctr = parts.center
    inside_c = ((ctr[:, None, :] >= parts.lower[None]) & (ctr[:, None, :] <= parts.upper[None])).all(-1)
    assert torch.equal(inside_c.sum(-1), torch.ones(n_cells, dtype=torch.long))


def test_split_errors():
    box = ro.Box([0.0, 0.0], [1.0, 1.0])
    with pytest.raises(InvalidSetError, match="positive cell counts"):
        box.split((2, 0))
    with pytest.raises(InvalidSetError, match="positive cell counts"):
        box.split((2, 2, 2))
    with pytest.raises(InvalidSetError, match="single box"):
        box.split(2).split(2)


# ----------------------------------------------------------------------------- sample / corners
def test_sample_inside_and_seeded():
    box = ro.Box([-1.0, 10.0, 0.0], [1.0, 10.5, 1e-3], dtype=torch.float64)
    a = box.sample(10_000, generator=torch.Generator().manual_seed(7))
    b = box.sample(10_000, generator=torch.Generator().manual_seed(7))
    c = box.sample(10_000, generator=torch.Generator().manual_seed(8))
    assert a.shape == (10_000, 3) and a.dtype == torch.float64
    assert bool(box.contains(a).all())
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    # uniform: mean near the centre, spread near width / sqrt(12)
    assert torch.allclose(a.mean(0), box.center, atol=0.02 * float(box.width.max()))
    assert torch.allclose(a.std(0), box.width / math.sqrt(12), rtol=0.05)


def test_sample_of_batch_lies_in_hull():
    batch = ro.Box(torch.tensor([[0.0, 0.0], [2.0, 2.0]]), torch.tensor([[1.0, 1.0], [3.0, 3.0]]))
    pts = batch.sample(500, generator=torch.Generator().manual_seed(0))
    assert bool(batch.hull().contains(pts).all())


def test_corners():
    box = ro.Box([0.0, -1.0, 2.0], [1.0, 1.0, 5.0])
    c = box.corners()
    assert c.shape == (8, 3)
    assert len({tuple(r) for r in c.tolist()}) == 8
    for d in range(3):
        assert set(c[:, d].tolist()) == {float(box.lower[d]), float(box.upper[d])}
    with pytest.raises(InvalidSetError, match="single box"):
        box.split(2).corners()


def test_to_and_detach_keep_values():
    lo = torch.tensor([0.0, 1.0], requires_grad=True)
    box = ro.Box(lo, lo + 1)
    assert box.lower.requires_grad
    d = box.detach()
    assert not d.lower.requires_grad
    b64 = box.to(torch.float64)
    assert b64.dtype == torch.float64 and torch.allclose(b64.lower, lo.double())
    assert box.tolist() == [[0.0, 1.0], [1.0, 2.0]]


# ----------------------------------------------------------------------------- Ball
def test_ball_contains_and_box_distance():
    ball = ro.Ball([2.5, 1.5, 1.0], 0.5)
    assert ball.dims == [0, 1, 2]
    pts = torch.tensor([[2.5, 1.5, 1.0, 9.0], [3.0, 1.5, 1.0, 0.0], [3.1, 1.5, 1.0, 0.0]])
    assert ball.contains(pts).tolist() == [True, True, False]
    far = ro.Box([4.0, 1.5, 1.0, 0.0], [5.0, 2.0, 1.5, 1.0])
    assert float(ball.distance_to_box(far)) == pytest.approx(1.5)
    assert not ball.intersects(far)
    near = ro.Box([2.9, 1.0, 0.0, 0.0], [5.0, 2.0, 1.5, 1.0])
    assert ball.intersects(near)
    inside = ro.Box([2.4, 1.4, 0.9, -5.0], [2.6, 1.6, 1.1, 5.0])
    assert float(ball.distance_to_box(inside)) == 0.0
    bb = ball.bounding_box()
    assert torch.allclose(bb.lower, torch.tensor([2.0, 1.0, 0.5]))
    assert torch.allclose(bb.upper, torch.tensor([3.0, 2.0, 1.5]))


def test_ball_custom_dims_and_errors():
    ball = ro.Ball([0.0, 0.0], 1.0, dims=[1, 2])
    pts = torch.tensor([[100.0, 0.5, 0.5], [0.0, 1.0, 1.0]])
    assert ball.contains(pts).tolist() == [True, False]
    with pytest.raises(InvalidSetError, match="radius"):
        ro.Ball([0.0, 0.0], -1.0)
    with pytest.raises(InvalidSetError, match="radius"):
        ro.Ball([0.0, 0.0], math.nan)
    with pytest.raises(InvalidSetError, match="NaN or infinite"):
        ro.Ball([0.0, math.inf], 1.0)
    with pytest.raises(InvalidSetError, match="dims"):
        ro.Ball([0.0, 0.0], 1.0, dims=[0])

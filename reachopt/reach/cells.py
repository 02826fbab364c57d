"""Cells of an initial set: an exact cover check and bisection.

A reach tube over cells (``reach(..., partition=cells)``) bounds the whole initial set only if the cells
cover it; [covers][reachopt.reach.cells.covers] decides that exactly (float comparisons only, no volume
sums), for any boxes: regular grids, bisection trees, overlapping cells. Zero-width dimensions of the
initial set are handled (a cell must contain the point there).
"""

from __future__ import annotations

import torch

from ..errors import InvalidSetError
from ..sets import Box

__all__ = ["bisect", "covers"]


def covers(outer: Box, cells: Box) -> bool:
    """Whether the union of the batched ``cells`` (``[N, n]``) contains the single box ``outer``.

    Exact: ``outer`` is split at the cells' faces that cross it until every piece lies inside one cell
    (covered) or meets no cell (a gap).
    """
    if outer.lower.dim() != 1 or cells.lower.dim() != 2 or cells.dim != outer.dim:
        raise InvalidSetError(f"covers() needs one box and cells [N, {outer.dim}], got {tuple(cells.lower.shape)}")
    c_lo, c_up = cells.lower.detach().double(), cells.upper.detach().double()
    stack = [(outer.lower.detach().double(), outer.upper.detach().double(), torch.arange(c_lo.shape[0]))]
    while stack:
        lo, up, idx = stack.pop()
        flat = lo == up
        meet = torch.where(flat, (c_lo[idx] <= lo) & (c_up[idx] >= up), (c_lo[idx] < up) & (c_up[idx] > lo)).all(-1)
        idx = idx[meet]
        if idx.numel() == 0:
            return False
        if bool(((c_lo[idx] <= lo) & (c_up[idx] >= up)).all(-1).any()):
            continue
        cut = _cut(lo, up, c_lo[idx], c_up[idx])
        if cut is None:  # unreachable for finite boxes: a meeting cell without an inner face contains the piece
            return False
        d, v = cut
        up_a, lo_b = up.clone(), lo.clone()
        up_a[d], lo_b[d] = v, v
        stack += [(lo, up_a, idx), (lo_b, up, idx)]
    return True


def _cut(lo: torch.Tensor, up: torch.Tensor, c_lo: torch.Tensor, c_up: torch.Tensor) -> tuple[int, float] | None:
    """A cell face strictly inside the piece ``[lo, up]``: the one closest to its centre (relative to width)."""
    faces = torch.cat([c_lo, c_up])  # [2M, n]
    inner = (faces > lo) & (faces < up)
    if not bool(inner.any()):
        return None
    width = torch.where(up > lo, up - lo, torch.ones_like(lo))
    dist = torch.where(inner, ((faces - (lo + up) / 2) / width).abs(), torch.full_like(faces, torch.inf))
    k = int(dist.argmin())
    row, d = divmod(k, lo.shape[0])
    return d, float(faces[row, d])


def bisect(cells: Box, which: torch.Tensor, dims: torch.Tensor) -> tuple[Box, torch.Tensor]:
    """Split the cells selected by the boolean mask ``which`` in half along ``dims`` (one per selected cell).

    Returns the children (``[2K, n]``: all lower halves, then all upper halves, in the order of the selected
    cells) and the indices of the cells kept whole. The halves share the exact midpoint, so they cover
    their parent.
    """
    sel = which.nonzero().flatten()
    lo, up = cells.lower[sel], cells.upper[sel]
    rows = torch.arange(sel.numel())
    mid = (lo[rows, dims] + up[rows, dims]) / 2
    up_a, lo_b = up.clone(), lo.clone()
    up_a[rows, dims] = mid
    lo_b[rows, dims] = mid
    children = Box(torch.cat([lo, lo_b]), torch.cat([up_a, up]), validate=False)
    return children, (~which).nonzero().flatten()

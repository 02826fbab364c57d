"""The PSD blocks' part of a safe dual bound: a rigorous lower bound on the smallest eigenvalue of the solver's dual
matrix, and what a negative one costs.

For a PSD block with slack ``S`` (PSD on the feasible set) and dual matrix ``Z``, ``<Z, S> >= min(0, lambda_min(Z))
tr(S)``. So the safe bound of [reachopt.solvers.safe_bounds][] stays valid for ANY dual point once the term
``min(0, lambda_min(Z)) * tau`` is added, with ``tau`` an upper bound of ``tr(S)`` over the variable box (itself a
safe bound: the trace is linear in the variables). When ``Z`` is verified PSD the term is (up to the rounding of
``Z`` itself) zero.

Verification of ``lambda_min`` without trusting the eigensolver: with ``V`` the computed eigenvectors of ``Z``,
``M = V^T Z V`` is evaluated with a bound on its rounding error (``|fl(M) - M| <= gamma(2n) |V|^T |Z| |V|``,
doubled), Gershgorin's theorem on ``M`` gives ``lambda_min(M) >= g``, and Gershgorin on ``V^T V`` gives
``sigma_min(V)^2 >= s > 0``; then ``Z >= (g / s) I`` when ``g < 0`` (congruence), ``Z >= 0`` otherwise. Only IEEE
arithmetic is assumed, not the accuracy of LAPACK. Blocks arrive in the solver's layout: the upper (Clarabel) or
lower (SCS) triangle, column by column, off-diagonal entries scaled by ``sqrt(2)``; unpacking them rounds each entry
by at most ``2.0001 u |Z_ij| + 2^-1075``, so by at most ``4 u n max|Z_ij| + (n + 1) 2^-1074`` in spectral norm
(``||E||_2 <= ||E||_F <= n max|E_ij|``; no norm of ``Z`` is formed, whose squares could underflow), which is
subtracted too.

**Underflow.** A rounded product of floats errs by ``|x y| u`` *plus* up to ``2^-1075`` (a subnormal result); the
relative terms above do not cover the second part, which matters when ``Z`` is tiny (``|Z_ij|`` near ``1e-300``).
Each entry of ``fl(fl(V^T Z) V)`` (and of ``fl(|V|^T |Z| |V|)``) loses at most ``(1 + gamma) n (n max|V| + 1)
2^-1075`` to it, each Gershgorin radius ``n`` times that: ``n^2 (n max|V| + 1) 2^-1074`` is subtracted from ``g``;
each row of ``V^T V`` loses at most ``(1 + gamma) n^2 2^-1075``: ``n^2 2^-1074`` is added to the deviation from
``I``. These pads are absolute and tiny (about ``1e-320`` for ``n = 10``), but no relative margin can replace them.
Every final subtraction or quotient is rounded outward with ``nextafter``.

**Empty rows.** A row of a PSD block without nonzeros is a constant entry of the slack matrix ``S``; it is neither
dropped from ``Z`` ([`dual_point`][reachopt.solvers.safe_bounds.dual_point] keeps it) nor from the trace bound: a
constant diagonal entry ``b_i`` is part of ``tr(S)`` (dropping it would understate ``tau`` and overstate the bound).
"""

from __future__ import annotations

import math

import numpy as np

from .safe_bounds import _TINY, UNIT_ROUNDOFF, ConicData, dual_point, gamma, safe_bound

__all__ = ["lambda_min_lower", "psd_term", "svec_positions", "unpack_svec"]


def svec_positions(n: int, triangle: str) -> tuple[np.ndarray, np.ndarray]:
    """``(i, j)`` of each position of a scaled triangle vector of an ``n x n`` matrix (column-major order)."""
    if triangle == "upper":
        pairs = [(i, j) for j in range(n) for i in range(j + 1)]
    elif triangle == "lower":
        pairs = [(i, j) for j in range(n) for i in range(j, n)]
    else:
        raise ValueError(f"unknown triangle layout {triangle!r}")
    ij = np.array(pairs, dtype=np.int64).reshape(-1, 2)
    return ij[:, 0], ij[:, 1]


def unpack_svec(v: np.ndarray, n: int, triangle: str) -> tuple[np.ndarray, float]:
    """The symmetric matrix of a scaled triangle vector, and a bound on the spectral norm of its rounding error."""
    i, j = svec_positions(n, triangle)
    if v.shape[0] != i.shape[0]:
        raise ValueError(f"a PSD block of size {n} has {i.shape[0]} entries, got {v.shape[0]}")
    vals = np.where(i == j, v, v / math.sqrt(2.0))
    z = np.zeros((n, n))
    z[i, j] = vals
    z[j, i] = vals
    with np.errstate(over="ignore"):
        err = 4.0 * UNIT_ROUNDOFF * n * float(np.abs(z).max(initial=0.0)) + (n + 1) * _TINY
    return z, err


def lambda_min_lower(z: np.ndarray) -> float:
    """A rigorous lower bound of the smallest eigenvalue of the symmetric float matrix ``z`` (``-inf``: no bound).

    Returns ``0.0`` when ``z`` is verified PSD.
    """
    n = z.shape[0]
    if n == 0:
        return 0.0
    if not np.isfinite(z).all():
        return -math.inf
    try:
        _, v = np.linalg.eigh(z)
    except np.linalg.LinAlgError:
        return -math.inf
    av, az = np.abs(v), np.abs(z)
    with np.errstate(over="ignore", invalid="ignore"):
        m = v.T @ z @ v
        err = 2.0 * gamma(2 * n + 2) * (av.T @ az @ av)
        d = np.diag(m)
        radius = np.abs(m).sum(1) - np.abs(d) + err.sum(1)
        under = (n * n * (n * float(av.max()) + 1.0) + 1.0) * _TINY  # underflow (module docstring)
        pad = 2.0 * gamma(2 * n + 4) * float((np.abs(d) + radius).max()) + under
        g = float(np.nextafter(float((d - radius).min()) - pad, -np.inf))
        gram = v.T @ v
        dev = np.abs(gram - np.eye(n)).sum(1) + 2.0 * gamma(n + 2) * (av.T @ av).sum(1)
    worst = float(np.nextafter(float(dev.max()) + n * n * _TINY, np.inf))
    s = 1.0 - worst - 2.0 * gamma(n + 4) * (1.0 + worst)
    if not (s > 0.5 and math.isfinite(g)):
        return -math.inf
    if g >= 0.0:
        return 0.0
    return float(np.nextafter(g / s, -np.inf))


def _trace_bound(cd: ConicData, start: int, n: int, triangle: str) -> float:
    """An upper bound of ``tr(S)`` over the box for the PSD block whose rows begin at ``start``."""
    i, j = svec_positions(n, triangle)
    pick = np.zeros(cd.a.shape[0])
    pick[start + np.flatnonzero(i == j)] = 1.0
    low = safe_bound(cd.with_objective(np.zeros_like(cd.c)), pick).bound[0]  # >= -max tr(S) over the box
    return -float(low)


def psd_term(cd: ConicData, z: np.ndarray, triangle: str) -> tuple[float, list[float]]:
    """The (rigorous, rounded-down) term ``sum_blocks min(0, lambda_min(Z_k)) tau_k``, and each block's bound.

    ``-inf`` if some block's eigenvalue or trace cannot be bounded.
    """
    z = dual_point(cd, z)  # the same vector safe_bound uses
    total, lams = 0.0, []
    start = cd.n_linear
    for n in cd.psd:
        size = n * (n + 1) // 2
        zh, err = unpack_svec(z[start:start + size], n, triangle)
        lam = float(np.nextafter(lambda_min_lower(zh) - err, -np.inf))
        lams.append(lam)
        if not math.isfinite(lam):
            return -math.inf, lams
        if lam < 0.0:
            tau = _trace_bound(cd, start, n, triangle)
            term = lam * tau if math.isfinite(tau) and tau >= 0.0 else -math.inf
            total = float(np.nextafter(total + float(np.nextafter(term, -np.inf)), -np.inf))
        start += size
    return total, lams

"""Safe lower bounds of a linear minimisation from ANY dual point: weak duality, with the dual residual paid for on
the variable boxes and the float64 rounding bounded explicitly (Neumaier and Shcherbina 2004).

**Form.** cvxpy compiles every problem of the ``lp``, ``milp`` and ``sdp`` verifiers to conic data (the solver's
own input): minimise ``c^T x + d`` subject to ``A x + s = b``, ``s`` in a product of cones, ``zero`` rows first,
then ``nonneg`` rows, then PSD blocks. A row with a single nonzero is a bound on one variable; together with the
bounds cvxpy passes separately and the ``[0, 1]`` of binaries they give a box ``l <= x <= u`` that contains the
feasible set ([`column_box`][reachopt.solvers.safe_bounds.column_box]). Every node variable of the encodings has
such rows (its box from CROWN's intermediate bounds), so the box is finite.

**Bound.** For every ``z`` with ``z_i >= 0`` on the ``nonneg`` rows (free on ``zero`` rows) and every feasible
``x``, ``c^T x = -b^T z + r^T x + z^T s`` with ``r = c + A^T z`` and ``z^T s >= 0`` (PSD blocks: see
[reachopt.solvers.safe_psd][]), so

    c^T x + d  >=  d - b^T z + sum_j min(r_j l_j, r_j u_j).

Nothing is assumed about ``z``: an optimal, inaccurate or perturbed dual (negative ``nonneg`` entries are set to
``0``, non-finite ones too) gives a valid bound, only a looser one. At an exact optimum ``r = 0`` and the bound is
the optimum; the box term is the *residual correction*.

**Rounding.** The sum is evaluated in float64 and then lowered by an explicit margin. The model of IEEE
round-to-nearest: a product (or quotient) of floats is ``fl(x y) = x y (1 + delta) + eta`` with ``|delta| <= u =
2^-53``, ``|eta| <= 2^-1075`` (half the smallest subnormal) and ``delta eta = 0``; a sum or difference of floats has
no ``eta`` (a subnormal sum is exact). With ``gamma(n) = n u / (1 - n u)``, ``k`` the largest number of nonzeros in a
column, ``N`` the number of rows plus columns, ``a_j = |c_j| + sum_i |A_ij| |z_i|`` and ``M_j = max(|l_j|, |u_j|)``:

* the relative part of every rounding error of ``r``, of the products and of the sums is at most
  ``gamma(k + N + 3) S`` with ``S = |d| + sum_i |b_i z_i| + sum_j M_j a_j`` (standard dot-product error bounds,
  valid in any summation order); the margin has ``2 gamma(k + N + 3) S`` (the factor 2 covers the rounding of ``S``
  itself, whose own underflow is absorbed by the terms below);
* the underflow part is NOT an absolute constant: the ``n_j`` products ``A_ij z_i`` of column ``j`` that are not
  exactly zero may each lose ``2^-1075`` in ``r_j``, and ``r_j`` is then multiplied by the box, so the column
  contributes up to ``(1 + gamma) n_j M_j 2^-1075``. The margin has ``n_j (fl(M_j 2^-1074) + 2^-1074)`` per column,
  at least that whatever the magnitudes (``fl(M_j 2^-1074) >= M_j 2^-1074 - 2^-1075``; the factor 2 in
  ``2^-1074`` covers ``1 + gamma`` and the rounding of this sum; ``n_j M_j`` is never formed, so nothing overflows
  below ``M_j = inf``), plus ``4 * 2^-1074`` per entry, row and column for the underflow of the other products
  (``b_i z_i``, ``r_j l_j``, ``M_j a_j``, ``gamma S``), which the box does not amplify;
* a column counts as exactly zero (contributing nothing, whatever its box, even an infinite one) only when
  ``c_j = 0`` and every product ``A_ij z_i`` has a zero factor; a product that underflows to ``0.0`` does not make
  ``r_j`` zero.

The result is moved one more ulp down (``nextafter`` after a single rounded operation bounds its exact value,
underflow included). The bound is rigorous for the problem data as cvxpy hands it to the solver; those data come
from the same float64 relaxations as CROWN's bounds. No absolute tolerance enters a comparison: the only tests are
``a > b`` on rigorous bounds and exact zero tests.

**Empty rows.** A row without nonzeros is a constant slack ``s_i = b_i``. In a ``nonneg`` or ``zero`` row its dual
entry is set to ``0`` (valid for any constant slack). In a PSD block it is kept: it is an entry of the dual matrix
``Z`` (often one that makes ``Z`` PSD) and ``b_i`` is an entry of the slack matrix (on the diagonal, part of its
trace), so its ``-b_i z_i`` is counted in the dual objective and its ``b_i`` in the trace bound of
[reachopt.solvers.safe_psd][].
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["ConicData", "SafeBound", "column_box", "copy_groups", "dual_point", "gamma", "proves_infeasible",
           "safe_bound", "sparsity"]

UNIT_ROUNDOFF = 2.0 ** -53
"""float64 unit roundoff ``u``."""

_TINY = 2.0 ** -1074
"""The smallest positive (subnormal) float64, twice the largest underflow error of one rounded product."""


def gamma(n: int) -> float:
    """``gamma(n) = n u / (1 - n u)``: the relative error bound of an ``n``-term float64 dot product."""
    nu = n * UNIT_ROUNDOFF
    if nu >= 0.5:
        raise ValueError(f"gamma({n}) undefined: the problem is too large for this rounding bound")
    return nu / (1.0 - nu)


def sparsity(a, holder: dict | None = None) -> dict:
    """Index data of a CSC matrix: entry columns ``col_of``, row counts, empty rows, the longest column ``k`` and
    the entries alone in their row (``single``).

    ``holder`` (a dict the caller keeps between solves of one parametrised problem, whose matrices keep their
    pattern) caches the last result: it is reused when the pattern is the same, else replaced (never modified).
    """
    last = None if holder is None else holder.get("pattern")
    if last is not None and last["shape"] == a.shape and np.array_equal(last["indptr"], a.indptr) \
            and np.array_equal(last["indices"], a.indices):
        return last
    per_col = np.diff(a.indptr)
    count = np.bincount(a.indices, minlength=a.shape[0])
    out = {"shape": a.shape, "indptr": a.indptr.copy(), "indices": a.indices.copy(), "count": count,
           "empty": count == 0, "k": int(per_col.max(initial=0)),
           "col_of": np.repeat(np.arange(a.shape[1]), per_col), "single": np.flatnonzero(count[a.indices] == 1)}
    if holder is not None:
        holder["pattern"] = out
    return out


def column_box(a, b: np.ndarray, n_zero: int, n_nonneg: int, lower: np.ndarray | None = None,
               upper: np.ndarray | None = None, boolean=(),
               pattern: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The box ``(l, u)`` implied by the single-nonzero rows of ``A x + s = b`` (``zero`` and ``nonneg`` cones).

    A row ``a x_j <= b_i`` bounds ``x_j`` by ``b_i / a``; the quotient is rounded outward unless ``|a| = 1``
    (then it is exact). ``lower``/``upper`` (variable bounds passed to the solver) and the ``[0, 1]`` of the
    ``boolean`` columns are intersected in. Columns without any bound get ``-inf``/``+inf``. ``pattern`` is
    ``a``'s [`sparsity`][reachopt.solvers.safe_bounds.sparsity] when the caller has it.

    Raises:
        ValueError: the rows imply ``l_j > u_j`` (the problem is infeasible as stated).
    """
    a = a if a.format == "csc" else a.tocsc()
    n = a.shape[1]
    lo, up = np.full(n, -np.inf), np.full(n, np.inf)
    pat = sparsity(a) if pattern is None else pattern
    cand = pat["single"]  # entries alone in their row
    cand = cand[a.indices[cand] < n_zero + n_nonneg]
    coef = a.data[cand]
    keep = coef != 0
    cand, coef = cand[keep], coef[keep]
    rows, cols = a.indices[cand], pat["col_of"][cand]
    q = b[rows] / coef
    unit = np.abs(coef) == 1.0
    q_up = np.where(unit, q, np.nextafter(q, np.inf))
    q_lo = np.where(unit, q, np.nextafter(q, -np.inf))
    eq = rows < n_zero
    pos = coef > 0
    np.minimum.at(up, cols[pos | eq], q_up[pos | eq])  # a > 0: x <= b/a; equality: both sides
    np.maximum.at(lo, cols[~pos | eq], q_lo[~pos | eq])  # a < 0: x >= b/a
    if lower is not None:
        lo = np.maximum(lo, np.asarray(lower, dtype=np.float64))
    if upper is not None:
        up = np.minimum(up, np.asarray(upper, dtype=np.float64))
    idx = np.asarray(list(boolean), dtype=np.int64)
    if idx.size:
        lo[idx], up[idx] = np.maximum(lo[idx], 0.0), np.minimum(up[idx], 1.0)
    if bool((lo > up).any()):
        j = int(np.flatnonzero(lo > up)[0])
        raise ValueError(f"the bound rows are inconsistent: variable {j} has lower {lo[j]!r} > upper {up[j]!r}")
    return lo, up


@dataclass
class ConicData:
    """A compiled problem ``min c^T x + d  s.t.  A x + s = b, s in K`` with its column box.

    Attributes:
        c, b: objective and right-hand side (float64).
        a: constraint matrix (CSC, as cvxpy hands it to the solver).
        offset: the objective constant ``d``.
        n_zero, n_nonneg: numbers of ``zero`` and ``nonneg`` rows (they come first, in this order).
        psd: sizes of the PSD blocks that follow (rows in the solver's scaled-triangle layout).
        lower, upper: the column box ([`column_box`][reachopt.solvers.safe_bounds.column_box]).
        boolean: indices of binary columns.
    """

    c: np.ndarray
    a: object
    b: np.ndarray
    offset: float
    n_zero: int
    n_nonneg: int
    psd: tuple[int, ...]
    lower: np.ndarray
    upper: np.ndarray
    boolean: np.ndarray
    cache: dict = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        if getattr(self.a, "format", None) != "csc":
            self.a = self.a.tocsc()

    def structure(self) -> dict:
        """The matrix's [`sparsity`][reachopt.solvers.safe_bounds.sparsity] (entry columns, empty rows, longest
        column): computed once, shared with the problems derived by
        [`with_box`][reachopt.solvers.safe_bounds.ConicData.with_box] and
        [`with_objective`][reachopt.solvers.safe_bounds.ConicData.with_objective]."""
        if "pattern" not in self.cache:
            self.cache["pattern"] = sparsity(self.a)
        return self.cache["pattern"]

    @classmethod
    def from_cvxpy(cls, data: dict, inverse_data, holder: dict | None = None) -> ConicData:
        """From ``problem.get_problem_data(solver)``'s ``data`` and ``inverse_data`` (conic solvers only).

        ``holder``: a dict kept between solves of one problem
        ([`sparsity`][reachopt.solvers.safe_bounds.sparsity]).
        """
        dims = data["dims"]
        if getattr(dims, "soc", []) or getattr(dims, "exp", 0) or getattr(dims, "p3d", []):
            raise ValueError("safe bounds cover zero, nonneg and PSD cones only")
        a = data["A"].tocsc()
        b = np.asarray(data["b"], dtype=np.float64)
        boolean = np.asarray(data.get("bool_vars_idx", []) or [], dtype=np.int64)
        pat = sparsity(a, holder)
        lower, upper = column_box(a, b, dims.zero, dims.nonneg, data.get("lower_bounds"), data.get("upper_bounds"),
                                  boolean, pat)
        offset = float(inverse_data[-1]["offset"]) if inverse_data else 0.0
        return cls(np.asarray(data["c"], dtype=np.float64), a, b, offset, int(dims.zero), int(dims.nonneg),
                   tuple(int(p) for p in dims.psd), lower, upper, boolean, {"pattern": pat})

    @property
    def n_linear(self) -> int:
        """Rows of the ``zero`` and ``nonneg`` cones."""
        return self.n_zero + self.n_nonneg

    def with_box(self, lower: np.ndarray, upper: np.ndarray) -> ConicData:
        """The same problem restricted to a sub-box (e.g. binaries fixed in a branch-and-bound node)."""
        return ConicData(self.c, self.a, self.b, self.offset, self.n_zero, self.n_nonneg, self.psd,
                         np.maximum(self.lower, lower), np.minimum(self.upper, upper), self.boolean, self.cache)

    def with_objective(self, c: np.ndarray, offset: float = 0.0) -> ConicData:
        """The same constraints with another objective."""
        return ConicData(np.asarray(c, dtype=np.float64), self.a, self.b, float(offset), self.n_zero, self.n_nonneg,
                         self.psd, self.lower, self.upper, self.boolean, self.cache)


def copy_groups(param_prob, copies: int) -> np.ndarray:
    """Column -> copy index for problems whose every variable is ``[copies, size]`` (cvxpy stacks column-major)."""
    groups = np.full(int(param_prob.x.size), -1, dtype=np.int64)
    for var in param_prob.variables:
        if var.ndim != 2 or var.shape[0] != copies:
            raise ValueError(f"variable {var.name()} of shape {var.shape} is not [copies={copies}, size]")
        start = param_prob.var_id_to_col[var.id]
        groups[start:start + var.size] = np.arange(var.size) % copies
    if bool((groups < 0).any()):
        raise ValueError("some columns belong to no variable")
    return groups


def _row_groups(cd: ConicData, groups: np.ndarray | None) -> np.ndarray:
    """Group of each row (``-1``: an empty linear row, whose dual entry is 0); every row must stay inside one
    group, and so must every PSD block (its empty rows take the block's group; a block without any nonzero, group
    0)."""
    st = cd.structure()
    if groups is None:
        rows = np.where(st["empty"], -1, 0)
        rows[cd.n_linear:] = 0
        return rows
    seen = st.get("row_groups")
    if seen is not None and seen[0] is groups and seen[1] == (cd.n_linear, cd.psd):  # checked already
        return seen[2]
    rows = np.full(cd.a.shape[0], -1, dtype=np.int64)
    entry_groups = groups[st["col_of"]]
    rows[cd.a.indices] = entry_groups
    if not np.array_equal(rows[cd.a.indices], entry_groups):
        raise ValueError("a constraint row couples two groups: the per-group dual bounds would not be valid")
    start = cd.n_linear
    for n in cd.psd:
        block = rows[start:start + n * (n + 1) // 2]  # a view: assigned in place
        found = np.unique(block[block >= 0])
        if found.size > 1:
            raise ValueError("a PSD block couples two groups: the per-group dual bounds would not be valid")
        block[block < 0] = int(found[0]) if found.size else 0
        start += n * (n + 1) // 2
    st["row_groups"] = (groups, (cd.n_linear, cd.psd), rows)
    return rows


@dataclass
class SafeBound:
    """Per group: the safe lower bound, the dual objective it starts from, and the rounding margin included.

    ``correction = dual_objective - bound`` is the residual correction plus the margin: how much the bound gives up
    for the dual point not being exactly feasible.
    """

    bound: np.ndarray
    dual_objective: np.ndarray
    margin: np.ndarray

    @property
    def correction(self) -> np.ndarray:
        """``dual_objective - bound`` per group."""
        return self.dual_objective - self.bound


def dual_point(cd: ConicData, z: np.ndarray) -> np.ndarray:
    """``z`` moved (exactly) into the dual cone of the linear rows: non-finite entries and the entries of empty
    linear rows set to 0, ``nonneg`` rows clipped at 0; PSD rows kept, empty ones too (their part is
    [reachopt.solvers.safe_psd][]'s).

    Idempotent; [`safe_bound`][reachopt.solvers.safe_bounds.safe_bound] applies it to whatever it is given.
    """
    z = np.array(z, dtype=np.float64).reshape(-1)
    if z.shape[0] != cd.a.shape[0]:
        raise ValueError(f"dual vector has {z.shape[0]} entries, the problem {cd.a.shape[0]} rows")
    z[~np.isfinite(z)] = 0.0
    lin = slice(cd.n_zero, cd.n_linear)
    z[lin] = np.maximum(z[lin], 0.0)
    empty = cd.structure()["empty"].copy()
    empty[cd.n_linear:] = False  # an empty PSD row is an entry of Z: never dropped
    z[empty] = 0.0
    return z


def safe_bound(cd: ConicData, z: np.ndarray, groups: np.ndarray | None = None, n_groups: int = 1,
               extra: np.ndarray | None = None) -> SafeBound:
    """Rigorous lower bound of ``min c^T x + d`` (per column group) from any dual vector ``z``.

    ``groups`` assigns columns to independent copies (no row may couple two groups; checked once per groups array
    and matrix pattern, so do not modify the array in place); the objective ``c`` is split with them and each group
    gets its own bound. ``extra`` (per group, already rigorous and rounded down) is added:
    the PSD blocks' term of [reachopt.solvers.safe_psd][]. ``-inf`` where the box is unbounded in a column whose
    residual is not exactly zero.
    """
    rows = _row_groups(cd, groups)
    g_cols = np.zeros(cd.c.shape[0], dtype=np.int64) if groups is None else groups
    if g_cols.size and int(g_cols.max()) >= n_groups:
        raise ValueError(f"group index {int(g_cols.max())} out of range for n_groups={n_groups}")
    z = dual_point(cd, z)
    st = cd.structure()
    zi = z[cd.a.indices]
    prod = cd.a.data * zi  # A_ij z_i, entry by entry (CSC order)
    n = cd.c.shape[0]
    r = cd.c + np.bincount(st["col_of"], weights=prod, minlength=n)
    a_j = np.abs(cd.c) + np.bincount(st["col_of"], weights=np.abs(prod), minlength=n)
    live = np.bincount(st["col_of"], weights=(cd.a.data != 0.0) & (zi != 0.0), minlength=n)  # n_j (exact counts)
    l, u = cd.lower, cd.upper
    m_j = np.maximum(np.abs(l), np.abs(u))
    with np.errstate(invalid="ignore", over="ignore"):
        t = np.minimum(r * l, r * u)
        m_a = m_j * a_j
        under = np.where(live > 0, live * (m_j * _TINY + _TINY), 0.0)  # r_j's underflow times the box
    zero = (cd.c == 0.0) & (live == 0)  # then r_j = 0 exactly: the column contributes nothing, whatever its box
    t[zero], m_a[zero], under[zero] = 0.0, 0.0, 0.0
    bz = -cd.b * z
    keep = rows >= 0
    dual = np.bincount(rows[keep], weights=bz[keep], minlength=n_groups)[:n_groups] + cd.offset
    box = np.bincount(g_cols, weights=t, minlength=n_groups)[:n_groups]
    s = (np.bincount(rows[keep], weights=np.abs(bz[keep]), minlength=n_groups)[:n_groups]
         + np.bincount(g_cols, weights=m_a, minlength=n_groups)[:n_groups] + abs(cd.offset))
    n_terms = st["k"] + cd.a.shape[0] + cd.a.shape[1] + 3
    margin = (2.0 * gamma(n_terms) * s + np.bincount(g_cols, weights=under, minlength=n_groups)[:n_groups]
              + 4.0 * _TINY * (cd.a.nnz + cd.a.shape[0] + cd.a.shape[1] + 1))
    bound = np.nextafter(dual + box - margin, -np.inf)  # one ulp for the rounding of the subtraction
    if extra is not None:
        bound = np.nextafter(bound + np.asarray(extra, dtype=np.float64), -np.inf)
    bound[~np.isfinite(bound)] = -np.inf
    return SafeBound(bound, dual, margin)


def proves_infeasible(cd: ConicData, ray: np.ndarray) -> bool:
    """Whether ``ray`` rigorously certifies that no ``x`` in the box satisfies the linear rows (a Farkas proof).

    With ``c = 0`` the safe bound of ``min 0`` is ``> 0`` only if the problem is infeasible; both signs of ``ray``
    are tried (solvers differ in their sign convention). PSD blocks are ignored (their dual part set to 0).
    """
    ray = np.array(ray, dtype=np.float64).reshape(-1)
    if ray.shape[0] != cd.a.shape[0] or not np.isfinite(ray).all():
        return False
    ray[cd.n_linear:] = 0.0
    zero = cd.with_objective(np.zeros_like(cd.c))
    return any(float(safe_bound(zero, sign * ray).bound[0]) > 0.0 for sign in (1.0, -1.0))

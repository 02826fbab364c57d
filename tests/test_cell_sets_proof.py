"""A verified verdict re-proved from the ``--json`` file alone, by a checker that shares no code with reachopt.

The checker ([check_proof][]) reads X_0, the sample period, the number of periods and the property from the TOML
problem file itself (``tomllib``), and from the JSON file only ``verdict`` and ``cell_sets``. In exact rational
arithmetic (``fractions.Fraction``) it proves:

1. the cells' ``x0`` boxes cover X_0 (recursive splitting of X_0 at the cells' faces, no tolerance);
2. for every cell, ``x0`` lies in its box at time 0, and every clause holds on every box it concerns: the
   sample-time boxes ``boxes[k]`` with ``k h`` in the clause's window and, for a continuous-time plant, the
   per-period boxes ``enclosures[k]`` of every period whose open interior ``(k h, (k + 1) h)`` meets the window.

That the boxes are *sound* (contain every reachable state of their cell) is the tool's claim, which this file does
not re-derive; what it checks is that the verdict follows from them. Numbers read as the binary64 value they round
to (Python's ``float``), as the tool computed them; times (period, windows) as the decimals written in the problem
file, so that sample 20 of period 0.05 is at t = 1 exactly.

The runs take under 20 s each on the 2-core development machine (double-pendulum-less-robust, 256 cells, the slowest).
"""

from __future__ import annotations

import ast
import copy
import json
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from fractions import Fraction
from functools import cache
from pathlib import Path
from typing import Any

import pytest

Interval = tuple[Fraction, Fraction]
QBox = list[Interval]


class ProofError(AssertionError):
    """The JSON file does not prove the verdict (the message says where)."""


# --------------------------------------------------------------------------------------------- the problem file
@dataclass(frozen=True)
class Clause:
    """One clause of the property: what (``inside`` / ``avoid`` a box on some coordinates, or ``constraints``
    ``(g, strict)``: ``g >= 0``, ``> 0`` when strict) and when (``window`` ``None``: the final time; else
    ``(t0, t1)``, ``t1`` ``None`` for no end; ``continuous``: at every time of it, not only at samples)."""

    kind: str
    box: dict[int, Interval]
    constraints: tuple[tuple[ast.expr, bool], ...]
    window: tuple[Fraction, Fraction | None] | None
    continuous: bool


@dataclass(frozen=True)
class Problem:
    """X_0, the sample period ``h``, the number of periods ``K`` and the clauses of a problem file."""

    x0: QBox
    period: Fraction
    steps: int
    clauses: tuple[Clause, ...]


def _number(v: Any) -> Fraction:
    """A number of the problem or JSON file, exactly the binary64 value it reads as."""
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ProofError(f"not a finite number: {v!r}")
    return Fraction(v)


def _time(v: Any) -> Fraction | None:
    """A time as the decimal written (``None`` for infinity)."""
    if v == math.inf:
        return None
    _number(v)
    return Fraction(repr(v)) if isinstance(v, float) else Fraction(v)


def _constraint(text: str) -> tuple[ast.expr, bool]:
    """``lhs >= rhs`` (``<=``, ``>``, ``<``) as ``(g, strict)`` with the property ``g >= 0`` (``> 0``)."""
    node = ast.parse(text, mode="eval").body
    if not (isinstance(node, ast.Compare) and len(node.ops) == 1):
        raise ProofError(f"not a constraint: {text!r}")
    lhs, op, rhs = node.left, node.ops[0], node.comparators[0]
    if isinstance(op, ast.GtE | ast.Gt):
        return ast.BinOp(lhs, ast.Sub(), rhs), isinstance(op, ast.Gt)
    if isinstance(op, ast.LtE | ast.Lt):
        return ast.BinOp(rhs, ast.Sub(), lhs), isinstance(op, ast.Lt)
    raise ProofError(f"not a constraint: {text!r}")


def _clause(item: dict[str, Any]) -> Clause:
    at = item.get("at", "all")
    window = None if at == "final" else (Fraction(0), None) if at == "all" else (_time(at[0]), _time(at[1]))
    box = {int(k[1:]) - 1: (_number(lo), _number(hi)) for k, (lo, hi) in item.get("box", {}).items()}
    texts = item.get("constraints", [])
    texts = [texts] if isinstance(texts, str) else texts
    return Clause(item["kind"], box, tuple(_constraint(t) for t in texts), window, bool(item.get("continuous", True)))


def read_problem(path: Path) -> Problem:
    """The problem file's X_0 (``[initial]``: each coordinate a number or ``[lo, hi]``), ``[time]`` and
    ``[[property]]``."""
    with path.open("rb") as fh:
        data = tomllib.load(fh)
    initial = data["initial"]
    x0 = []
    for i in range(1, len(initial) + 1):
        v = initial[f"x{i}"]
        lo, hi = (v, v) if isinstance(v, int | float) else v
        x0.append((_number(lo), _number(hi)))
    items = data["property"]
    items = [items] if isinstance(items, dict) else items
    return Problem(x0, _time(data["time"]["period"]), int(data["time"]["steps"]), tuple(map(_clause, items)))


# --------------------------------------------------------------------------------- exact interval arithmetic
def _mul(a: Interval, b: Interval) -> Interval:
    p = [a[0] * b[0], a[0] * b[1], a[1] * b[0], a[1] * b[1]]
    return min(p), max(p)


def _pow(a: Interval, e: int) -> Interval:
    lo, hi = a[0] ** e, a[1] ** e
    if e % 2 == 0 and a[0] <= 0 <= a[1]:
        return Fraction(0), max(lo, hi)
    return (min(lo, hi), max(lo, hi))


_SQRT_BITS = 64
"""Binary digits of the rational bounds of a square root."""


def _sqrt(a: Interval) -> Interval:
    """Rational bounds of ``sqrt`` over ``a`` (``a >= 0``): ``isqrt(floor(lo 4^k)) / 2^k <= sqrt(lo)`` and
    ``sqrt(hi) <= (isqrt(ceil(hi 4^k)) + 1) / 2^k``, exactly."""
    if a[0] < 0:
        raise ProofError("sqrt of an interval reaching below 0")
    scale = 4 ** _SQRT_BITS
    lo = Fraction(math.isqrt(math.floor(a[0] * scale)), 2 ** _SQRT_BITS)
    hi = Fraction(math.isqrt(math.ceil(a[1] * scale)) + 1, 2 ** _SQRT_BITS)
    return lo, hi


_BINARY: dict[type, Callable[[Interval, Interval], Interval]] = {
    ast.Add: lambda a, b: (a[0] + b[0], a[1] + b[1]),
    ast.Sub: lambda a, b: (a[0] - b[1], a[1] - b[0]),
    ast.Mult: _mul,
}


def interval(node: ast.expr, box: QBox) -> Interval:
    """An exact interval extension of a polynomial expression of ``x1 .. xn`` (``+ - *``, ``**`` by a natural
    number, numbers, and ``sqrt`` with rational bounds) over ``box``; anything else is refused (this checker needs no
    more for the instances used)."""
    if isinstance(node, ast.Constant):
        v = _number(node.value)
        return v, v
    if isinstance(node, ast.Name) and node.id.startswith("x") and node.id[1:].isdigit():
        return box[int(node.id[1:]) - 1]
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub | ast.UAdd):
        lo, hi = interval(node.operand, box)
        return (-hi, -lo) if isinstance(node.op, ast.USub) else (lo, hi)
    if isinstance(node, ast.BinOp) and type(node.op) in _BINARY:
        return _BINARY[type(node.op)](interval(node.left, box), interval(node.right, box))
    if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "sqrt"
            and len(node.args) == 1 and not node.keywords):
        return _sqrt(interval(node.args[0], box))
    if (isinstance(node, ast.BinOp) and isinstance(node.op, ast.Pow) and isinstance(node.right, ast.Constant)
            and isinstance(node.right.value, int) and node.right.value >= 0):
        return _pow(interval(node.left, box), node.right.value)
    raise ProofError(f"the checker cannot evaluate {ast.unparse(node)!r}")


# ------------------------------------------------------------------------------------------------ the checks
def holds(clause: Clause, box: QBox) -> bool:
    """Whether the clause holds at every point of ``box`` (exactly)."""
    if clause.kind == "inside":
        return all(lo <= box[d][0] and box[d][1] <= hi for d, (lo, hi) in clause.box.items())
    if clause.kind == "avoid":
        return any(box[d][1] < lo or box[d][0] > hi for d, (lo, hi) in clause.box.items())
    if clause.kind == "constraint":
        lows = [(interval(g, box)[0], strict) for g, strict in clause.constraints]
        return all(low > 0 if strict else low >= 0 for low, strict in lows)
    raise ProofError(f"unknown clause kind {clause.kind!r}")


def sample_steps(clause: Clause, h: Fraction, steps: int) -> list[int]:
    """The sample indices ``k`` whose time ``k h`` lies in the clause's window."""
    if clause.window is None:
        return [steps]
    t0, t1 = clause.window
    return [k for k in range(steps + 1) if t0 <= k * h and (t1 is None or k * h <= t1)]


def periods(clause: Clause, h: Fraction, steps: int) -> list[int]:
    """The periods ``k`` whose open interior ``(k h, (k + 1) h)`` meets the window of a continuous clause."""
    if clause.window is None or not clause.continuous:
        return []
    t0, t1 = clause.window
    return [k for k in range(steps) if (k + 1) * h > t0 and (t1 is None or k * h < t1)]


def _meets(a: QBox, b: QBox) -> bool:
    return all(x[0] <= y[1] and y[0] <= x[1] for x, y in zip(a, b, strict=True))


def _contains(outer: QBox, inner: QBox) -> bool:
    return all(o[0] <= i[0] and i[1] <= o[1] for o, i in zip(outer, inner, strict=True))


def covers(target: QBox, boxes: list[QBox]) -> bool:
    """Whether the union of the closed ``boxes`` contains ``target``: a region that no box contains is split at
    a face of a box strictly inside it (the coordinate with most such faces, at the median one); a region with no
    such face that no box contains has uncovered points (any point of its relative interior)."""
    stack = [(target, boxes)]
    while stack:
        region, near = stack.pop()
        near = [b for b in near if _meets(b, region)]
        if any(_contains(b, region) for b in near):
            continue
        faces = [sorted({v for b in near for v in b[d] if lo < v < hi}) for d, (lo, hi) in enumerate(region)]
        d = max(range(len(region)), key=lambda i: len(faces[i]))
        if not faces[d]:
            return False
        cut = faces[d][len(faces[d]) // 2]
        low, high = list(region), list(region)
        low[d], high[d] = (region[d][0], cut), (cut, region[d][1])
        stack += [(low, near), (high, near)]
    return True


def _qbox(value: Any, n: int, what: str) -> QBox:
    if not (isinstance(value, list) and len(value) == 2 and all(isinstance(s, list) and len(s) == n for s in value)):
        raise ProofError(f"{what} is not [lo, hi] with {n} coordinates each")
    box = [(_number(lo), _number(hi)) for lo, hi in zip(value[0], value[1], strict=True)]
    if any(lo > hi for lo, hi in box):
        raise ProofError(f"{what} is empty (lo > hi)")
    return box


def _check_cell(i: int, cell: dict[str, Any], problem: Problem, continuous: bool) -> QBox:
    """The cell's ``x0`` box, after checking the property on its sets (ProofError if it fails)."""
    n, h, steps = len(problem.x0), problem.period, problem.steps
    x0 = _qbox(cell.get("x0"), n, f"cell {i}: x0")
    boxes = [_qbox(b, n, f"cell {i}: box {k}") for k, b in enumerate(cell.get("boxes") or [])]
    encs = [_qbox(b, n, f"cell {i}: enclosure {k}") for k, b in enumerate(cell.get("enclosures") or [])]
    if len(boxes) != steps + 1 or len(encs) != (steps if continuous else 0):
        raise ProofError(f"cell {i}: {len(boxes)} boxes and {len(encs)} enclosures for {steps} periods")
    if not _contains(boxes[0], x0):
        raise ProofError(f"cell {i}: its box at time 0 does not contain its x0")
    box_sets = _pieces(cell, "box_pieces", boxes, i)
    enc_sets = _pieces(cell, "enclosure_pieces", encs, i)
    for j, clause in enumerate(problem.clauses):
        for k in sample_steps(clause, h, steps):
            if not all(holds(clause, piece) for piece in box_sets[k]):
                raise ProofError(f"cell {i}: clause {j + 1} fails on the box at sample {k}")
        for k in periods(clause, h, steps) if continuous else []:
            if not all(holds(clause, piece) for piece in enc_sets[k]):
                raise ProofError(f"cell {i}: clause {j + 1} fails on the enclosure of period {k}")
    return x0


def _pieces(cell: dict[str, Any], key: str, hulls: list[QBox], i: int) -> list[list[QBox]]:
    """Per time, the boxes whose union holds the cell's states: the ``key`` pieces where the file has them (each
    inside that time's box), else the box itself."""
    if key not in cell:
        return [[b] for b in hulls]
    raw = cell[key]
    if not isinstance(raw, list) or len(raw) != len(hulls):
        raise ProofError(f"cell {i}: {key} has {len(raw) if isinstance(raw, list) else 'no'} entries, not "
                         f"{len(hulls)}")
    out = []
    for k, (pieces, hull) in enumerate(zip(raw, hulls, strict=True)):
        boxes = [_qbox(p, len(hull), f"cell {i}: {key} {k}") for p in pieces]
        if not boxes or not all(_contains(hull, b) for b in boxes):
            raise ProofError(f"cell {i}: {key} {k} is empty or not inside its box")
        out.append(boxes)
    return out


def check_proof(data: dict[str, Any], problem: Problem, continuous: bool) -> int:
    """Prove the verdict ``verified`` of a ``--json`` file from its ``cell_sets`` alone (module docstring); returns
    the number of cells. ``continuous``: the plant evolves between samples (the periods' boxes are then needed).

    Raises:
        ProofError: the file does not prove it.
    """
    if data.get("verdict") != "verified":
        raise ProofError(f"the verdict is {data.get('verdict')!r}, not 'verified'")
    cells = data.get("cell_sets")
    if not isinstance(cells, list) or not cells:
        raise ProofError("no cell_sets")
    x0s = [_check_cell(i, cell, problem, continuous) for i, cell in enumerate(cells)]
    if not covers(problem.x0, x0s):
        raise ProofError("the cells' x0 boxes do not cover X_0")
    return len(x0s)


# ------------------------------------------------------------------------------------------------ the tests
CONTINUOUS = {"nav-robust": True, "single-pendulum": True, "acc": True, "vcas-middle-19.5": False,
              "double-pendulum-less-robust": True}
"""The instances re-proved, and whether their plant is continuous-time (the benchmark's definition)."""


def _problem_path(name: str) -> Path:
    from reachopt.workflows.arch_comp import INSTANCES

    return Path(INSTANCES[name])


@cache
def _run(name: str, tmp: Path) -> dict[str, Any]:
    """The ``--json`` file of one run (``reachopt verify FILE.toml`` for acc, ``reachopt arch-comp run`` else)."""
    from reachopt.cli.main import main

    out = tmp / f"{name}.json"
    args = ["verify", str(_problem_path(name))] if name == "acc" else ["arch-comp", "run", name]
    limit = "300" if name == "nav-standard" else "120"
    assert main([*args, "--json", str(out), "--time-limit", limit]) == 0
    return json.loads(out.read_text())


@pytest.fixture(scope="module")
def proof(tmp_path_factory) -> Callable[[str], dict[str, Any]]:
    """``proof(name)``: a deep copy of the instance's JSON (each instance runs once per module)."""
    tmp = tmp_path_factory.mktemp("proofs")
    return lambda name: copy.deepcopy(_run(name, tmp))


@pytest.mark.parametrize("name", list(CONTINUOUS))
def test_a_verified_verdict_is_re_proved_from_the_json_alone(name: str, proof) -> None:
    data = proof(name)
    problem = read_problem(_problem_path(name))
    assert data["settings"]["method"].get("continuous_time", False) is CONTINUOUS[name]
    cells = check_proof(data, problem, CONTINUOUS[name])
    assert cells == len(data["cells"]) and data["partial_sets"] == []


@pytest.mark.slow
def test_nav_standard_verified_with_taylor_models_is_re_proved_from_its_json(proof) -> None:
    """nav-standard, which boxes cannot verify, is verified with Taylor-model sets (about 3 minutes, 2366 cells);
    its file proves it, with the time pieces of the periods that pass the obstacle's corner."""
    data = proof("nav-standard")
    problem = read_problem(_problem_path("nav-standard"))
    assert check_proof(data, problem, True) == len(data["cells"])
    assert any("enclosure_pieces" in cell for cell in data["cell_sets"])


def test_nav_robust_hulls_over_all_cells_do_not_prove_it_but_the_cells_do(proof) -> None:
    """The hull of all cells' sets crosses the obstacle: only the per-cell sets carry the proof."""
    data = proof("nav-robust")
    problem = read_problem(_problem_path("nav-robust"))
    assert len(data["cell_sets"]) > 1
    hull = {**data, "cell_sets": [{"x0": [[float(lo) for lo, _ in problem.x0], [float(hi) for _, hi in problem.x0]],
                                   "boxes": data["boxes"], "enclosures": data["enclosures"]}]}
    with pytest.raises(ProofError, match="clause 2 fails"):
        check_proof(hull, problem, True)


def test_substep_pieces_carry_the_proof_and_a_tampered_piece_is_rejected(proof) -> None:
    """nav-robust's periods are written as their substep pieces too; the checker uses them, so one piece moved into
    the obstacle, or out of its period's box, breaks the proof."""
    data = proof("nav-robust")
    problem = read_problem(_problem_path("nav-robust"))
    c, cell = next((i, s) for i, s in enumerate(data["cell_sets"]) if "enclosure_pieces" in s)
    assert len(cell["enclosure_pieces"]) == len(cell["enclosures"])
    k = next(k for k, p in enumerate(cell["enclosure_pieces"]) if len(p) > 1)  # the period's box alone fails
    single = copy.deepcopy(data)
    single["cell_sets"][c]["enclosure_pieces"][k] = [single["cell_sets"][c]["enclosures"][k]]
    with pytest.raises(ProofError, match=f"clause 2 fails on the enclosure of period {k}"):
        check_proof(single, problem, True)
    inside = copy.deepcopy(data)
    piece = inside["cell_sets"][c]["enclosure_pieces"][k][0]
    hull = inside["cell_sets"][c]["enclosures"][k]
    piece[0][:2], piece[1][:2] = [1.5, 1.5], [1.5, 1.5]  # a point of the obstacle [1, 2]^2
    hull[0][:2] = [min(hull[0][0], 1.5), min(hull[0][1], 1.5)]
    hull[1][:2] = [max(hull[1][0], 1.5), max(hull[1][1], 1.5)]
    with pytest.raises(ProofError, match=f"clause 2 fails on the enclosure of period {k}"):
        check_proof(inside, problem, True)
    outside = copy.deepcopy(data)
    outside["cell_sets"][c]["enclosure_pieces"][k][0][1][0] = hull[1][0] + 1.0
    with pytest.raises(ProofError, match="not inside its box"):
        check_proof(outside, problem, True)


def test_a_missing_cell_leaves_x0_uncovered(proof) -> None:
    data = proof("nav-robust")
    problem = read_problem(_problem_path("nav-robust"))
    for i in range(len(data["cell_sets"])):
        short = {**data, "cell_sets": data["cell_sets"][:i] + data["cell_sets"][i + 1 :]}
        with pytest.raises(ProofError, match="do not cover X_0"):
            check_proof(short, problem, True)


def test_a_box_one_ulp_outside_the_property_is_rejected_exactly(proof) -> None:
    """single-pendulum: theta in [0, 1] for t in [0.5, 1]; period 0.05, so samples 10 .. 20 and periods 10 .. 19."""
    problem = read_problem(_problem_path("single-pendulum"))
    data = proof("single-pendulum")
    data["cell_sets"][-1]["boxes"][9][1][0] = 5.0  # t = 0.45, before the window: not part of the proof
    data["cell_sets"][-1]["enclosures"][9][1][0] = 5.0  # period [0.45, 0.5] only touches the window
    check_proof(data, problem, True)
    for where, k in (("boxes", 20), ("enclosures", 10)):
        bad = proof("single-pendulum")
        bad["cell_sets"][0][where][k][1][0] = math.nextafter(1.0, 2.0)
        with pytest.raises(ProofError, match=f"clause 1 fails on the {'box' if where == 'boxes' else 'enc'}"):
            check_proof(bad, problem, True)


def test_tampered_constraint_avoid_and_structure_are_rejected(proof) -> None:
    acc, vcas = read_problem(_problem_path("acc")), read_problem(_problem_path("vcas-middle-19.5"))
    bad = proof("acc")
    bad["cell_sets"][0]["enclosures"][25][1][3] = bad["cell_sets"][0]["enclosures"][25][0][0]  # x4 reaches x1
    with pytest.raises(ProofError, match="clause 1 fails on the enclosure of period 25"):
        check_proof(bad, acc, True)
    bad = proof("acc")
    bad["cell_sets"][0]["enclosures"] = []
    with pytest.raises(ProofError, match="0 enclosures"):
        check_proof(bad, acc, True)
    bad = proof("vcas-middle-19.5")
    bad["cell_sets"][0]["boxes"][4][1][0] = -100.0  # touching the NMAC zone |h| <= 100 is not avoiding it
    with pytest.raises(ProofError, match="clause 1 fails on the box at sample 4"):
        check_proof(bad, vcas, False)
    bad = proof("vcas-middle-19.5")
    bad["cell_sets"][0]["x0"][1][0] = -128.0  # a cell larger than its box at time 0
    with pytest.raises(ProofError, match="does not contain its x0"):
        check_proof(bad, vcas, False)
    with pytest.raises(ProofError, match="not 'verified'"):
        check_proof({**proof("acc"), "verdict": "unknown"}, acc, True)


def test_the_cover_check_is_exact() -> None:
    q = Fraction
    square = [(q(0), q(1)), (q(0), q(1))]
    halves = [[(q(0), q(1, 2)), (q(0), q(1))], [(q(1, 2), q(1)), (q(0), q(1))]]
    assert covers(square, halves)
    assert not covers(square, [halves[0], [(q(1, 2) + q(1, 10**30), q(1)), (q(0), q(1))]])  # a thin gap
    quarters = [[(a, a + q(1, 2)), (b, b + q(1, 2))] for a in (q(0), q(1, 2)) for b in (q(0), q(1, 2))]
    assert covers(square, quarters) and not covers(square, quarters[:3])
    assert covers([(q(0), q(1)), (q(3), q(3))], [[(q(0), q(1)), (q(2), q(4))]])  # a point coordinate
    assert not covers([(q(0), q(1)), (q(3), q(3))], [[(q(0), q(1)), (q(4), q(5))]])


def test_the_checker_uses_no_reachopt_code() -> None:
    tree = ast.parse(Path(__file__).read_text())
    checker = [node for node in tree.body if not (isinstance(node, ast.FunctionDef) and node.name.startswith(
        ("test_", "_run", "_problem_path", "proof")))]
    names = {n.module or "" for n in ast.walk(ast.Module(checker, [])) if isinstance(n, ast.ImportFrom)}
    names |= {a.name for n in ast.walk(ast.Module(checker, [])) if isinstance(n, ast.Import) for a in n.names}
    assert not any(name.startswith("reachopt") for name in names), names


def test_the_checkers_square_root_bounds_hold_exactly() -> None:
    """The square-root bounds of the checker (docking's property) enclose the true root, in rationals."""
    for v in (Fraction(0), Fraction(1, 3), Fraction(2), Fraction(10**6 + 1, 7), Fraction(1, 10**30)):
        lo, hi = _sqrt((v, v))
        assert lo >= 0 and lo * lo <= v <= hi * hi and hi - lo <= Fraction(2, 2**_SQRT_BITS)
    with pytest.raises(ProofError, match="below 0"):
        _sqrt((Fraction(-1), Fraction(1)))

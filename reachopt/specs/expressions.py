"""Arithmetic expressions of the state, written as text in problem files, and evaluated three ways.

An expression such as ``"x1 - x4 - 1.4 * x5"`` or ``"sqrt(x3**2 + x4**2)"`` names the state coordinates
``x1 .. xn`` (1-based, as the ARCH-COMP specifications do) and may use ``+ - * /``, ``**`` with a constant
exponent (``sqrt``-like fractional ones too), the functions ``sin cos tan exp sqrt abs tanh`` and ``min`` /
``max`` of several arguments, and numbers (``pi`` too). It is parsed once, with Python's ``ast`` (nothing is
executed), into an [Expression][reachopt.specs.expressions.Expression] that can be:

- evaluated on **points** (torch tensors ``[..., n]``; differentiable, used for trajectories and falsification);
- evaluated on **boxes** by interval arithmetic (float64, every operation rounded outward by a few units in the
  last place, so the interval contains the exact value of the expression over the box);
- read as an **affine map** ``a . x + b`` when it is one (controller input and output maps).

Constraints ``lhs >= rhs``, ``lhs <= rhs``, ``lhs > rhs``, ``lhs < rhs`` become ``g(x) = lhs - rhs`` (or
``rhs - lhs``) with the property ``g >= 0`` (``> 0`` when strict): see
[parse_constraint][reachopt.specs.expressions.parse_constraint].
"""

from __future__ import annotations

import ast
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from ..errors import ConfigError

__all__ = ["Constraint", "Expression", "parse_constraint", "parse_expression"]

_FUNCTIONS = ("sin", "cos", "tan", "exp", "sqrt", "abs", "tanh", "min", "max")
_ULPS = 4  # outward rounding per operation (IEEE + - * / are within 1 ulp; libm functions within a few)


def _fail(text: str, why: str) -> ConfigError:
    return ConfigError(f"cannot read the expression {text!r}: {why}")


@dataclass(frozen=True)
class Expression:
    """A parsed expression of the state coordinates ``x1 .. xn`` (see the module docstring).

    Attributes:
        text: the expression as written.
        tree: its parsed ``ast`` node.
        variables: the names of the coordinates, in order (``x1 .. xn`` unless given).
    """

    text: str
    tree: ast.AST
    variables: tuple[str, ...]

    def points(self, x: torch.Tensor) -> torch.Tensor:
        """The value at points ``x [..., n]`` (torch, differentiable), shape ``[...]``."""
        return _Points(self, x).visit(self.tree)

    def interval(self, lower, upper) -> tuple[np.ndarray, np.ndarray]:
        """An enclosure ``(lo, hi)`` of the value over boxes ``[lower, upper]`` (``[..., n]``, float64).

        Sound: outward rounding after every operation. Functions are restricted to their domain (``sqrt`` and
        fractional powers to ``x >= 0``, as interval extensions are); a division by an interval containing 0, a
        base that is negative everywhere, or a ``tan`` over a pole give ``(-inf, inf)``.
        """
        lo = np.asarray(_numpy(lower), dtype=np.float64)
        hi = np.asarray(_numpy(upper), dtype=np.float64)
        return _Intervals(self, lo, hi).visit(self.tree)

    def affine(self) -> tuple[np.ndarray, float]:
        """``(a, b)`` with ``value(x) = a . x + b`` exactly, for an affine expression.

        Raises:
            ConfigError: the expression is not affine in the state (a product of two coordinates, a function of
                one, a division by one).
        """
        coeffs, const = _Affine(self).visit(self.tree)
        return coeffs, float(const)

    def __str__(self) -> str:
        return self.text


@dataclass(frozen=True)
class Constraint:
    """``g(x) >= 0`` (or ``> 0`` when ``strict``), read from ``lhs >= rhs`` style text."""

    text: str
    g: Expression
    strict: bool

    def points(self, x: torch.Tensor) -> torch.Tensor:
        """``g`` at points (positive where the constraint holds with room to spare)."""
        return self.g.points(x)

    def interval(self, lower, upper) -> tuple[np.ndarray, np.ndarray]:
        """An enclosure of ``g`` over boxes."""
        return self.g.interval(lower, upper)


def _default_names(n: int) -> tuple[str, ...]:
    return tuple(f"x{i}" for i in range(1, n + 1))


def parse_expression(text: str, n: int, variables: Sequence[str] | None = None) -> Expression:
    """Parse ``text`` as an expression of ``n`` coordinates (named ``x1 .. xn`` unless ``variables`` is given).

    Raises:
        ConfigError: a syntax error, an unknown name or function, or an operation outside the supported ones.
    """
    names = tuple(variables) if variables is not None else _default_names(n)
    if not isinstance(text, str | int | float) or isinstance(text, bool):
        raise _fail(str(text), "expected a string or a number")
    src = str(text).strip()
    try:
        tree = ast.parse(src, mode="eval").body
    except SyntaxError as exc:
        raise _fail(src, f"syntax error ({exc.msg})") from None
    _check(tree, src, names)
    return Expression(src, tree, names)


_COMPARE = {ast.GtE: (1, False), ast.Gt: (1, True), ast.LtE: (-1, False), ast.Lt: (-1, True)}


def parse_constraint(text: str, n: int, variables: Sequence[str] | None = None) -> Constraint:
    """Parse ``"lhs >= rhs"`` (or ``<=``, ``>``, ``<``) into ``g = lhs - rhs >= 0`` (sign flipped for ``<=``).

    Raises:
        ConfigError: not exactly one comparison, or a bad expression on either side.
    """
    src = str(text).strip()
    try:
        tree = ast.parse(src, mode="eval").body
    except SyntaxError as exc:
        raise _fail(src, f"syntax error ({exc.msg})") from None
    if not isinstance(tree, ast.Compare) or len(tree.ops) != 1 or type(tree.ops[0]) not in _COMPARE:
        raise _fail(src, "a constraint is one comparison 'lhs >= rhs', 'lhs <= rhs', 'lhs > rhs' or 'lhs < rhs'")
    sign, strict = _COMPARE[type(tree.ops[0])]
    lhs, rhs = tree.left, tree.comparators[0]
    diff = ast.BinOp(left=lhs, op=ast.Sub(), right=rhs) if sign > 0 else ast.BinOp(left=rhs, op=ast.Sub(), right=lhs)
    names = tuple(variables) if variables is not None else _default_names(n)
    _check(diff, src, names)
    return Constraint(src, Expression(src, diff, names), strict)


_ALLOWED = (ast.Name, ast.Call, ast.Constant, ast.BinOp, ast.UnaryOp, ast.Load, ast.Add, ast.Sub, ast.Mult, ast.Div,
            ast.Pow, ast.USub, ast.UAdd)


def _check(node: ast.AST, src: str, names: tuple[str, ...]) -> None:
    """Reject anything outside the small arithmetic language (nothing is ever executed)."""
    for sub in ast.walk(node):
        if not isinstance(sub, _ALLOWED):
            raise _fail(src, f"unsupported syntax ({type(sub).__name__}); use numbers, {names[0]} .. {names[-1]}, "
                             f"+ - * / **, and {', '.join(_FUNCTIONS)}")
        if isinstance(sub, ast.Name) and sub.id not in names and sub.id not in _FUNCTIONS and sub.id != "pi":
            raise _fail(src, f"unknown name {sub.id!r} (coordinates are {names[0]} .. {names[-1]})")
        if isinstance(sub, ast.Call):
            if not isinstance(sub.func, ast.Name) or sub.func.id not in _FUNCTIONS or sub.keywords:
                raise _fail(src, f"unsupported call; functions are {', '.join(_FUNCTIONS)}")
            want = None if sub.func.id in ("min", "max") else 1
            if (want is not None and len(sub.args) != want) or not sub.args:
                raise _fail(src, f"{sub.func.id} takes {want or 'one or more'} argument(s)")
        if isinstance(sub, ast.Name) and sub.id in _FUNCTIONS and not _is_callee(node, sub):
            raise _fail(src, f"{sub.id} is a function; call it as {sub.id}(...)")
        if isinstance(sub, ast.Constant) and (not isinstance(sub.value, int | float) or isinstance(sub.value, bool)):
            raise _fail(src, f"unsupported constant {sub.value!r}")
        if isinstance(sub, ast.BinOp) and isinstance(sub.op, ast.Pow) and _constant(sub.right) is None:
            raise _fail(src, "the exponent of ** must be a number")


def _is_callee(root: ast.AST, name: ast.Name) -> bool:
    return any(isinstance(c, ast.Call) and c.func is name for c in ast.walk(root))


def _constant(node: ast.AST) -> float | None:
    """The value of a numeric constant node (``-2`` and ``pi`` included), else ``None``."""
    if isinstance(node, ast.Constant) and isinstance(node.value, int | float) and not isinstance(node.value, bool):
        return float(node.value)
    if isinstance(node, ast.Name) and node.id == "pi":
        return math.pi
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub | ast.UAdd):
        v = _constant(node.operand)
        return None if v is None else (-v if isinstance(node.op, ast.USub) else v)
    return None


def _numpy(v) -> np.ndarray:
    if isinstance(v, torch.Tensor):
        return v.detach().to(torch.float64).cpu().numpy()
    return np.asarray(v, dtype=np.float64)


class _Points(ast.NodeVisitor):
    def __init__(self, expr: Expression, x: torch.Tensor) -> None:
        self.expr, self.x = expr, x

    def visit_Name(self, node):
        if node.id == "pi":
            return torch.full(self.x.shape[:-1], math.pi, dtype=self.x.dtype, device=self.x.device)
        return self.x[..., self.expr.variables.index(node.id)]

    def visit_Constant(self, node):
        return torch.full(self.x.shape[:-1], float(node.value), dtype=self.x.dtype, device=self.x.device)

    def visit_UnaryOp(self, node):
        v = self.visit(node.operand)
        return -v if isinstance(node.op, ast.USub) else v

    def visit_BinOp(self, node):
        a = self.visit(node.left)
        if isinstance(node.op, ast.Pow):
            return a ** _constant(node.right)
        b = self.visit(node.right)
        ops = {ast.Add: torch.add, ast.Sub: torch.sub, ast.Mult: torch.mul, ast.Div: torch.div}
        return ops[type(node.op)](a, b)

    def visit_Call(self, node):
        args = [self.visit(a) for a in node.args]
        name = node.func.id
        if name in ("min", "max"):
            out = args[0]
            for a in args[1:]:
                out = torch.minimum(out, a) if name == "min" else torch.maximum(out, a)
            return out
        return getattr(torch, name)(args[0])


def _down(v: np.ndarray, ulps: int = _ULPS) -> np.ndarray:
    for _ in range(ulps):
        v = np.nextafter(v, -np.inf)
    return v


def _up(v: np.ndarray, ulps: int = _ULPS) -> np.ndarray:
    for _ in range(ulps):
        v = np.nextafter(v, np.inf)
    return v


def _outward(lo, hi, ulps: int = _ULPS) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    bad = np.isnan(lo) | np.isnan(hi)
    lo, hi = np.where(bad, -np.inf, _down(lo, ulps)), np.where(bad, np.inf, _up(hi, ulps))
    return lo, hi


def _mul(a, b):
    prods = np.stack([a[0] * b[0], a[0] * b[1], a[1] * b[0], a[1] * b[1]])
    prods = np.where(np.isnan(prods), 0.0, prods)  # 0 * inf: the product of a zero bound with an unbounded one
    return _outward(prods.min(0), prods.max(0))


def _div(a, b):
    straddles = (b[0] <= 0) & (b[1] >= 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.stack([a[0] / b[0], a[0] / b[1], a[1] / b[0], a[1] / b[1]])
    lo, hi = _outward(np.nanmin(q, 0) if q.size else q, np.nanmax(q, 0) if q.size else q)
    return np.where(straddles, -np.inf, lo), np.where(straddles, np.inf, hi)


def _pow(a, p: float):
    lo, hi = a
    if float(p).is_integer() and p >= 0:
        k = int(p)
        if k == 0:
            return np.ones_like(lo), np.ones_like(hi)
        cands = np.stack([lo**k, hi**k])
        if k % 2 == 0:
            low = np.where((lo <= 0) & (hi >= 0), 0.0, cands.min(0))
            low, high = _outward(low, cands.max(0), _ULPS * k)
            return np.maximum(low, 0.0), high
        return _outward(lo**k, hi**k, _ULPS * k)
    with np.errstate(invalid="ignore", divide="ignore"):
        if p > 0:  # monotone increasing on [0, inf); restricted to the domain x >= 0
            out = _outward(np.maximum(lo, 0.0) ** p, np.maximum(hi, 0.0) ** p)
            low = np.maximum(out[0], 0.0)
            return np.where(hi < 0, -np.inf, low), np.where(hi < 0, np.inf, out[1])
        out = _outward(hi**p, lo**p)  # decreasing on (0, inf)
        return np.where(lo <= 0, -np.inf, out[0]), np.where(lo <= 0, np.inf, out[1])


def _sin(a):
    lo, hi = a
    s = np.stack([np.sin(lo), np.sin(hi)])
    low, high = s.min(0), s.max(0)
    # a maximum pi/2 + 2 k pi, or a minimum -pi/2 + 2 k pi, inside [lo, hi]
    has_max = np.floor((hi - math.pi / 2) / (2 * math.pi)) >= np.ceil((lo - math.pi / 2) / (2 * math.pi))
    has_min = np.floor((hi + math.pi / 2) / (2 * math.pi)) >= np.ceil((lo + math.pi / 2) / (2 * math.pi))
    wide = ~np.isfinite(lo) | ~np.isfinite(hi) | (hi - lo >= 2 * math.pi)
    high = np.where(has_max | wide, 1.0, high)
    low = np.where(has_min | wide, -1.0, low)
    lo2, hi2 = _outward(low, high)
    return np.maximum(lo2, -1.0), np.minimum(hi2, 1.0)


def _monotone(fn, a, increasing: bool = True):
    lo, hi = a
    return _outward(fn(lo), fn(hi)) if increasing else _outward(fn(hi), fn(lo))


def _shift(a):
    """``a + pi/2`` rounded outward (``cos x = sin(x + pi/2)``; the float ``pi/2`` is off by < 1e-16)."""
    return _outward(a[0] + math.pi / 2, a[1] + math.pi / 2)


class _Intervals(ast.NodeVisitor):
    def __init__(self, expr: Expression, lo: np.ndarray, hi: np.ndarray) -> None:
        self.expr, self.lo, self.hi = expr, lo, hi
        self.shape = lo.shape[:-1]

    def _const(self, v: float):
        c = np.full(self.shape, v)
        return (_down(c), _up(c)) if not float(v).is_integer() else (c, c.copy())

    def visit_Name(self, node):
        if node.id == "pi":
            return self._const(math.pi)
        i = self.expr.variables.index(node.id)
        return self.lo[..., i], self.hi[..., i]

    def visit_Constant(self, node):
        return self._const(float(node.value))

    def visit_UnaryOp(self, node):
        lo, hi = self.visit(node.operand)
        return (-hi, -lo) if isinstance(node.op, ast.USub) else (lo, hi)

    def visit_BinOp(self, node):
        a = self.visit(node.left)
        if isinstance(node.op, ast.Pow):
            return _pow(a, _constant(node.right))
        b = self.visit(node.right)
        if isinstance(node.op, ast.Add):
            return _outward(a[0] + b[0], a[1] + b[1], 1)
        if isinstance(node.op, ast.Sub):
            return _outward(a[0] - b[1], a[1] - b[0], 1)
        return _mul(a, b) if isinstance(node.op, ast.Mult) else _div(a, b)

    def visit_Call(self, node):
        args = [self.visit(a) for a in node.args]
        name, a = node.func.id, args[0]
        if name in ("min", "max"):
            pick = np.minimum if name == "min" else np.maximum
            lo, hi = a
            for b in args[1:]:
                lo, hi = pick(lo, b[0]), pick(hi, b[1])
            return lo, hi
        if name == "sin":
            return _sin(a)
        if name == "cos":
            return _sin(_shift(a))
        if name == "tan":
            return _div(_sin(a), _sin(_shift(a)))
        if name == "abs":
            lo, hi = a
            low = np.where((lo <= 0) & (hi >= 0), 0.0, np.minimum(np.abs(lo), np.abs(hi)))
            return low, np.maximum(np.abs(lo), np.abs(hi))
        if name == "sqrt":
            return _pow(a, 0.5)
        return _monotone(np.exp if name == "exp" else np.tanh, a)


class _Affine(ast.NodeVisitor):
    """``(coefficients [n], constant)`` of an affine expression, or a ConfigError naming why it is not."""

    def __init__(self, expr: Expression) -> None:
        self.expr, self.n = expr, len(expr.variables)

    def _not_affine(self, why: str) -> ConfigError:
        return _fail(self.expr.text, f"expected an affine expression of the coordinates; {why}")

    def visit_Name(self, node):
        if node.id == "pi":
            return np.zeros(self.n), math.pi
        a = np.zeros(self.n)
        a[self.expr.variables.index(node.id)] = 1.0
        return a, 0.0

    def visit_Constant(self, node):
        return np.zeros(self.n), float(node.value)

    def visit_UnaryOp(self, node):
        a, b = self.visit(node.operand)
        return (-a, -b) if isinstance(node.op, ast.USub) else (a, b)

    def visit_BinOp(self, node):
        (a1, b1), (a2, b2) = self.visit(node.left), self.visit(node.right)
        if isinstance(node.op, ast.Add):
            return a1 + a2, b1 + b2
        if isinstance(node.op, ast.Sub):
            return a1 - a2, b1 - b2
        if isinstance(node.op, ast.Mult):
            if np.any(a1) and np.any(a2):
                raise self._not_affine("it multiplies two coordinates")
            return (a1 * b2 + a2 * b1), b1 * b2
        if isinstance(node.op, ast.Div):
            if np.any(a2):
                raise self._not_affine("it divides by a coordinate")
            if b2 == 0:
                raise self._not_affine("it divides by zero")
            return a1 / b2, b1 / b2
        if np.any(a1):
            raise self._not_affine("it raises a coordinate to a power")
        return a1, b1 ** _constant(node.right)

    def visit_Call(self, node):
        raise self._not_affine(f"it calls {node.func.id}")

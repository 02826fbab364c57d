"""The package's layering: imports go only downward through the stages, with no cycles, and modules stay small.

The allowed order is written once, here, as :data:`STAGES` (``docs/architecture.md`` explains it). Every ``import``
statement in the package, at module level or inside a function, is an edge; a module may import modules of its own
stage or of a lower one. Registries name their backends as ``"module:Class"`` strings and import them on lookup; those
strings are edges too (a string constant ``"reachopt.x.y:Name"`` or ``"reachopt.x.y"`` naming a module of the
package), so a registry must sit at or above the stage of the backends it names.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "reachopt"

STAGES: tuple[tuple[str, ...], ...] = (
    ("errors", "_version", "names"),
    ("sets",),
    ("systems",),
    ("policies", "io"),
    ("primitives",),
    ("graph", "integration"),
    ("bounds",),
    ("taylor",),
    ("reach",),
    ("solvers",),
    ("verifiers",),
    ("engine",),
    ("specs",),
    ("parallel",),
    ("certify",),
    ("training",),
    ("plotting",),
    ("workflows",),
    ("cli", "__main__"),
)
"""Stages from the bottom up: the first entry of a dotted module name below ``reachopt`` picks its stage."""

IMPORT_STRING = re.compile(r"reachopt(\.[a-z_][a-z0-9_]*)+(:[A-Za-z_][A-Za-z0-9_]*)?")
"""A string constant that names a module of the package, as registries' ``"module:Class"`` entries do."""

MAX_MODULE_LINES = 500
MAX_FUNCTION_LINES = 60


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _resolve(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    parts = module.split(".")
    if not is_package:
        parts = parts[:-1]
    parts = parts[: len(parts) - (node.level - 1)]
    return ".".join(parts + ([node.module] if node.module else []))


def _edges() -> dict[str, set[str]]:
    """``module -> {imported reachopt modules}``, names resolved to the deepest existing module."""
    mods = _modules()
    out: dict[str, set[str]] = {}
    for name, path in mods.items():
        targets: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                cands = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = _resolve(name, path.name == "__init__.py", node)
                cands = [f"{base}.{a.name}" for a in node.names]
                cands = [c if c in mods else base for c in cands]
            elif isinstance(node, ast.Constant) and isinstance(node.value, str) and IMPORT_STRING.fullmatch(node.value):
                cands = [node.value.partition(":")[0]]
            else:
                continue
            for c in cands:
                while c and c not in mods and "." in c:
                    c = c.rsplit(".", 1)[0]
                if c in mods and c.startswith("reachopt"):
                    targets.add(c)
        targets.discard(name)
        out[name] = targets
    return out


def _stage(module: str) -> int | None:
    parts = module.split(".")
    if len(parts) < 2:
        return None  # the top-level facade
    for i, names in enumerate(STAGES):
        if parts[1] in names:
            return i
    raise AssertionError(f"module {module} belongs to no stage; add its package to STAGES in {__file__}")


def test_every_module_has_a_stage() -> None:
    """Each module of the package is placed in exactly one stage."""
    for name in _modules():
        _stage(name)


def test_imports_only_go_down() -> None:
    """No module imports a module of a higher stage, and none imports the top-level facade ``reachopt``."""
    bad = []
    for src, targets in _edges().items():
        s = _stage(src)
        for dst in targets:
            if dst == "reachopt":
                if src != "reachopt":
                    bad.append(f"{src} imports the package facade 'reachopt' (import the defining module)")
                continue
            d = _stage(dst)
            if s is not None and d is not None and d > s:
                bad.append(f"{src} (stage {STAGES[s][0]}) imports {dst} (stage {STAGES[d][0]})")
    assert not bad, "upward imports:\n" + "\n".join(sorted(bad))


def test_no_import_cycles() -> None:
    """The module import graph (module-level and function-level imports alike) is acyclic."""
    edges = _edges()
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[str] = []

    def visit(node: str) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(edges.get(node, ())):
            if state.get(nxt) == 1:
                cycles.append(" -> ".join([*stack[stack.index(nxt):], nxt]))
            elif nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 2

    for n in sorted(edges):
        if n not in state:
            visit(n)
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


def test_the_check_sees_a_cycle_and_an_upward_import(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The walker is not vacuous: a planted cycle and a planted upward import are both found."""
    pkg = tmp_path / "reachopt"
    (pkg / "sets").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "errors.py").write_text("from .sets import a\n")
    (pkg / "sets" / "__init__.py").write_text("")
    (pkg / "sets" / "a.py").write_text("def f():\n    from ..errors import x\n")
    (pkg / "names.py").write_text("TABLE = {'a': 'reachopt.sets.a:f'}\n")
    monkeypatch.setattr(__import__(__name__), "PACKAGE", pkg)
    edges = _edges()
    assert edges["reachopt.errors"] == {"reachopt.sets.a"}
    assert edges["reachopt.sets.a"] == {"reachopt.errors"}
    assert edges["reachopt.names"] == {"reachopt.sets.a"}  # an import string is an edge
    with pytest.raises(AssertionError, match="import cycles"):
        test_no_import_cycles()
    with pytest.raises(AssertionError, match="upward imports"):
        test_imports_only_go_down()


def test_modules_and_functions_stay_small() -> None:
    """Modules under ~500 lines, functions under ~60 (docstring included): each readable at once."""
    long = []
    for name, path in _modules().items():
        src = path.read_text()
        n = len(src.splitlines())
        if n > MAX_MODULE_LINES:
            long.append(f"module {name}: {n} lines")
        for node in ast.walk(ast.parse(src)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                length = node.end_lineno - node.lineno + 1
                if length > MAX_FUNCTION_LINES:
                    long.append(f"function {name}.{node.name} (line {node.lineno}): {length} lines")
    assert not long, "too long:\n" + "\n".join(long)


def test_library_never_picks_a_matplotlib_backend() -> None:
    """Only the command line may call ``matplotlib.use`` (a library call would switch a Jupyter kernel to Agg)."""
    offenders = [name for name, path in _modules().items()
                 if "matplotlib.use(" in path.read_text() and not name.startswith("reachopt.cli")]
    assert not offenders, f"modules outside the CLI that pick a matplotlib backend: {offenders}"

"""The library writes nothing to the terminal: no ``print`` or ``sys.stdout`` / ``sys.stderr`` outside
``reachopt/cli``, and HiGHS-backed verifiers stay silent without touching file descriptor 1."""

from __future__ import annotations

import ast
import os
from pathlib import Path

import pytest
import torch

import reachopt as ro

PACKAGE = Path(ro.__file__).resolve().parent


def _terminal_writes(source: str, module: str) -> list[str]:
    """``print(...)`` calls and ``sys.stdout`` / ``sys.stderr`` uses in ``source``."""
    hits = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "print":
            hits.append(f"{module}:{node.lineno}: print(...)")
        elif (isinstance(node, ast.Attribute) and node.attr in ("stdout", "stderr")
              and isinstance(node.value, ast.Name) and node.value.id == "sys"):
            hits.append(f"{module}:{node.lineno}: sys.{node.attr}")
    return hits


def test_only_the_command_line_prints() -> None:
    """Outside ``reachopt/cli`` (the one voice of the command line) no module prints or writes to ``sys.stdout`` /
    ``sys.stderr``: the library returns text, logs or reports progress through hooks."""
    cli = PACKAGE / "cli"
    bad = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if cli not in path.parents and path.name != "__main__.py":
            bad += _terminal_writes(path.read_text(), str(path.relative_to(PACKAGE)))
    assert not bad, "the library must not print (return the text, or use logging):\n" + "\n".join(bad)
    planted = "import sys\nprint('x')\nsys.stderr.write('y')\nlog.print = 1\n"
    assert len(_terminal_writes(planted, "planted")) == 2  # the walker is not vacuous


def test_highs_verifiers_are_silent_without_redirecting_stdout(capfd: pytest.CaptureFixture[str],
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    """MILP and LP (HiGHS) bounds, from a fresh HiGHS set-up, print nothing at the file-descriptor level, and
    ``os.dup2`` is never called; an unmuted HiGHS instance is seen by the same capture (the check has teeth)."""
    highspy = pytest.importorskip("highspy")
    pytest.importorskip("cvxpy")
    import numpy as np

    from reachopt.solvers import highs_setup

    monkeypatch.setattr(highs_setup, "_done", False)  # the process-wide set-up runs again, under the checks
    gen = torch.Generator().manual_seed(1)
    policy = ro.policies.MLP(2, [6], 1, init="glorot", output_limits=(-0.5, 0.5), generator=gen)
    loop = ro.ClosedLoop(ro.systems.DoubleIntegrator(), policy).to(torch.float64)
    box = ro.Box([-1.0, -0.5], [1.0, 0.5], dtype=torch.float64)
    capfd.readouterr()
    real_dup2, dup2_calls = os.dup2, []
    os.dup2 = lambda fd, fd2, *rest: dup2_calls.append((fd, fd2)) or real_dup2(fd, fd2, *rest)
    try:  # (set by hand, not by monkeypatch: capfd itself restores the descriptors with os.dup2 at teardown)
        ro.reach(loop, box, 1, method="milp")
        ro.reach(loop, box, 1, method="lp", solver="highs")
    finally:
        os.dup2 = real_dup2
    assert not dup2_calls, f"file descriptors redirected: {dup2_calls}"
    out, err = capfd.readouterr()
    assert (out, err) == ("", ""), f"solver output leaked: {(out + err)[:300]!r}"
    loud = highspy.Highs()  # output_flag left on: HiGHS logs from C++ onto fd 1
    loud.addVars(1, np.array([0.0]), np.array([1.0]))
    loud.run()
    assert "HiGHS" in capfd.readouterr().out

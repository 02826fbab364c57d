"""Every tutorial in ``notebooks/`` runs top to bottom on a fresh kernel, with its own asserts passing.

Each notebook is one test, executed with nbclient in the notebook's directory with the kernel's own (inline)
matplotlib backend, as a user's Jupyter runs it: every cell meant to draw a figure must show an image (a library
call that switched the backend to Agg would leave it empty). Skipped when nbclient (the ``notebooks`` extra) is not
installed.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

NOTEBOOK_DIR = Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
CELL_TIMEOUT_S = 300
"""Per-cell limit; a notebook is meant to finish in well under this on 2 cores."""
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_DRAWS = re.compile(r"plt\.show\(\)|plt\.subplots\(|plt\.figure\(|\bplot_(reach|widths|loss)\(")
"""A code cell matching this is meant to draw a figure."""


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The notebook executes without error (its asserts are the checks)."""
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    monkeypatch.delenv("MPLBACKEND", raising=False)  # the kernel picks its inline backend, as in Jupyter
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name="python3",
                                     resources={"metadata": {"path": str(path.parent)}})
    error = None
    try:
        client.execute(env=dict(os.environ))
    except nbclient.exceptions.CellExecutionError as exc:
        error = _ANSI.sub("", str(exc))  # the kernel's traceback, without terminal colours
    if error is not None:
        pytest.fail(f"{path.name} failed:\n{error}", pytrace=False)
    blank = [i for i, c in enumerate(nb.cells) if c.cell_type == "code" and _DRAWS.search(c.source)
             and not any("image/png" in o.get("data", {}) for o in c.get("outputs", []))]
    assert not blank, f"{path.name}: code cells {blank} are meant to draw a figure but show no image"


def test_notebooks_are_stored_without_outputs() -> None:
    """Notebooks are committed clean: no outputs or execution counts (they are produced by running them)."""
    nbformat = pytest.importorskip("nbformat")
    assert NOTEBOOKS, f"no notebooks found in {NOTEBOOK_DIR}"
    for path in NOTEBOOKS:
        nb = nbformat.read(path, as_version=4)
        dirty = [i for i, c in enumerate(nb.cells)
                 if c.cell_type == "code" and (c.get("outputs") or c.get("execution_count") is not None)]
        assert not dirty, f"{path.name}: code cells {dirty} have stored outputs; clear them before committing"

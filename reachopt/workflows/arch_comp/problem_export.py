"""Problem files for an exported controller: the same problem, its ``[controller]`` only the exported network.

[write_problem][reachopt.workflows.arch_comp.problem_export.write_problem] pairs a network written by
[export_onnx][reachopt.io.onnx_export.export_onnx] (or [export_nnet][reachopt.io.onnx_export.export_nnet]) with the
problem it was trained or verified on. The exported network maps the plant's state to its control with the input /
output maps and the control limits folded in, so the new ``[controller]`` table is ``{ file = ... }`` alone; a
``[train]`` table is dropped, everything else is kept. A plant given as ``rhs`` / ``step = "module:function"`` names
a Python module next to the source file: when the new file lives in another folder, that module's ``.py`` file is
copied next to it. The new file is checked by loading it; if anything fails, nothing written is left behind.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path
from typing import Any

from ...errors import ConfigError
from ...io.toml_text import dumps
from ...training.files import atomic_write, atomic_write_text
from .problem import load_problem, read_problem

__all__ = ["write_problem"]


def _relative(target: Path, folder: Path) -> str:
    """``target`` relative to ``folder`` (posix), or absolute when no relative path exists (another drive)."""
    try:
        return Path(os.path.relpath(target.resolve(), folder.resolve())).as_posix()
    except ValueError:
        return target.resolve().as_posix()


def _plant_module(plant: Any, source: Path, out: Path) -> tuple[Path, Path] | None:
    """``(module file next to source, its copy next to out)`` when the plant's code must travel with the file.

    Raises:
        ConfigError: the module is neither a file next to ``source`` nor importable, or is a package folder.
    """
    if not isinstance(plant, dict):
        return None
    key = "rhs" if "rhs" in plant else "step"
    spec = plant.get(key)
    if not isinstance(spec, str) or ":" not in spec or source.parent.resolve() == out.parent.resolve():
        return None  # no user code, a malformed entry (load_problem names it), or the same folder
    module = spec.split(":", 1)[0]
    top = module.split(".")[0]
    file = source.parent / f"{module}.py"
    if "." not in module and file.is_file():
        return file, out.parent / file.name
    if (source.parent / top).is_dir():
        raise ConfigError(f"[plant] {key} = {spec!r}: {top} is a package folder next to {source.name}; copy it next "
                          f"to {out.name} yourself (only single-file modules are copied)")
    if importlib.util.find_spec(top) is None:
        raise ConfigError(f"[plant] {key} = {spec!r}: no module {module}.py next to {source.name} and none on the "
                          "Python path, so the plant's code cannot be carried to the new problem file")
    return None  # an installed module: found from anywhere


def _problem(data: dict[str, Any], out: Path, controller: Path, name: str | None,
             description: str | None, verify: dict[str, Any] | None = None) -> dict[str, Any]:
    """The new problem's tables: ``[controller]`` is the exported file, ``[train]`` dropped, names replaced, the
    ``verify`` keys set in ``[verify]``."""
    new = {k: v for k, v in data.items() if k != "train"}
    new["controller"] = {"file": _relative(controller, out.parent)}
    if verify:
        new["verify"] = {**new.get("verify", {}), **verify}
    if name is not None:
        new["name"] = str(name)
    if description is not None:
        new["description"] = str(description)
    return new


def write_problem(source: str | Path, out: str | Path, controller_file: str | Path, name: str | None = None,
                  description: str | None = None, verify: dict[str, Any] | None = None) -> Path:
    """Write the problem file ``out``: the problem of ``source`` with the exported network ``controller_file``
    (and the ``[verify]`` keys ``verify``, e.g. the ``split`` of ``X_0`` a trained controller was verified from).

    ``controller_file`` is a path as usual (absolute, or relative to the working directory); the new file names it
    relative to ``out``'s folder. ``name`` / ``description`` replace the source's when given. The plant's module is
    copied next to ``out`` when needed (module docstring). The file is written atomically and then loaded with
    [load_problem][reachopt.workflows.arch_comp.problem.load_problem]; if that fails, what was written is removed
    (a file ``out`` that existed before is restored) and the error is raised.

    Raises:
        ConfigError: a VCAS problem (nine networks, no single controller), a missing controller file, plant code
            that cannot be found, or a new file that does not load (the message names the entry).
        ReachoptError: the source cannot be read, or the new file does not load.
    """
    source, out, controller = Path(source), Path(out), Path(controller_file)
    data = read_problem(source)
    if data.get("type") == "vcas":
        raise ConfigError(f"{source.name}: a VCAS problem has nine networks (one per previous advisory) and no single "
                          "controller to export")
    if not controller.is_file():
        raise ConfigError(f"controller file not found: {controller}")
    text = dumps(_problem(data, out, controller, name, description, verify))
    module = _plant_module(data.get("plant"), source, out)
    if module is not None and module[1].is_file() and module[1].read_bytes() != module[0].read_bytes():
        raise ConfigError(f"{module[1]} exists and differs from {module[0]}; not overwritten")
    copied = module is not None and not module[1].is_file()
    previous = out.read_bytes() if out.is_file() else None
    written = False
    try:
        if copied:
            atomic_write(module[1], module[0].read_bytes())
        atomic_write_text(out, text)
        written = True
        load_problem(out)
    except BaseException:
        if written and previous is not None:
            atomic_write(out, previous)
        elif written:
            out.unlink(missing_ok=True)
        if copied:
            module[1].unlink(missing_ok=True)
        raise
    return out

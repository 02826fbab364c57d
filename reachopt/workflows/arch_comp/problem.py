"""Problem files: a verification problem in TOML, read with the standard library's ``tomllib``.

A sampled-data problem (every ARCH-COMP instance but VCAS)::

    name = "tora-remain"
    description = "TORA stays in [-2, 2]^4 for 20 s"

    [plant]
    preset = "arch-tora"                   # a name of reachopt.systems.PRESETS, with optional parameters
    parameters = { eps = 0.1 }
    # or your own torch code: rhs = "my_module:rhs" (x' = rhs(x, u)), state_dim = 4, control_dim = 1
    # or a discrete-time map:  step = "my_module:step" (x+ = step(x, u)), state_dim = 4, control_dim = 1

    [controller]
    file = "controllerTora.onnx"           # relative to this file; .onnx, .mat or .nnet
    output = ["y1 - 10"]                   # affine maps around the network (reachopt.workflows.arch_comp.controller)

    [initial]                              # X_0: every coordinate, an interval or a number
    x1 = [0.6, 0.7]
    x2 = [-0.7, -0.6]
    x3 = [-0.4, -0.3]
    x4 = [0.5, 0.6]

    [time]
    period = 1.0                           # seconds between control updates (the control is held in between)
    steps = 20                             # the horizon is steps * period

    [[property]]                           # one table per clause; all must hold (reachopt.specs.temporal)
    kind = "inside"                        # "inside" | "avoid" | "constraint"
    box = { x1 = [-2, 2], x2 = [-2, 2], x3 = [-2, 2], x4 = [-2, 2] }
    at = "all"                             # "final" | "all" | [t0, t1] (seconds)

    [verify]                               # optional: bound method and its options, initial grid of X_0, limits
    method = "crown"
    sets = "box"                           # "box" | "taylor" (Taylor models: order = 2, symbols = 2 n)
    split = [1, 1, 1, 1]
    max_cells = 4096

    [falsify]                              # optional: screening samples, RK4 substeps per period, gradient steps
    samples = 2000

    [plot]                                 # optional: projections, each a pair of axis expressions ("t" = time)
    projections = [["x1", "x2"]]

    [train]                                # optional: reachopt train --problem / repair (a new controller's
    hidden = [32, 32]                      # architecture, the training settings; see problem_training.settings)

The VCAS problems use ``type = "vcas"`` and a ``[vcas]`` table (networks, input normalisation, acceleration mode,
compliance convention; see [reachopt.workflows.arch_comp.vcas][]). A file for training a new controller may leave out
``[controller]`` (``load_problem(path, need_controller=False)``). File names, module names of user code and
``preset`` resolve relative to the problem file's folder.

Loading checks the file up front, each failure one line naming the file, the table and the key: an unknown key (with
the closest valid one), a plant whose code does not match its ``state_dim`` / ``control_dim`` (the loop is evaluated
once at the centre of ``X_0``), an unknown ``[verify]`` option, and an operation that sound reachability cannot
bound: a continuous-time plant's right-hand side is captured and each of its operations must have a Taylor-series
rule of the validated integrator; a discrete-time loop is captured once (the reach computations reuse that graph).
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import math
import sys
import tomllib
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ...errors import ConfigError, ReachoptError, UnsupportedOperationError
from ...names import unknown_name
from ...sets import Box
from ...specs.expressions import parse_expression
from ...specs.temporal import TemporalProperty
from ...systems import PRESETS
from ...systems.base import System, TaylorIntegration
from .controller import CONTROLLER_KEYS as _CONTROLLER_KEYS
from .controller import affine_layer, build_controller, load_network
from .instance import AbstractInstance
from .sampled import SampledDataInstance
from .vcas import VCASInstance

__all__ = ["load_problem", "override_verify", "read_problem"]

_TOP = {"name", "description", "type", "plant", "controller", "vcas", "initial", "time", "property", "verify",
        "falsify", "plot", "train"}


def read_problem(path: str | Path) -> dict[str, Any]:
    """The parsed TOML of a problem file.

    Raises:
        ReachoptError: the file is missing or unreadable; ConfigError: it is not valid TOML.
    """
    path = Path(path)
    if not path.is_file():
        raise ReachoptError(f"problem file not found: {path}")
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path} is not valid TOML: {exc}") from None
    except OSError as exc:
        raise ReachoptError(f"could not read {path}: {exc}") from exc


def load_problem(path: str | Path, check: bool = True, need_controller: bool = True) -> AbstractInstance:
    """Build the instance a problem file describes (see the module docstring). ``check``: also evaluate the plant
    once and check that sound reachability can bound the loop (off, e.g., to list problems without capturing them).
    ``need_controller=False`` (training a new controller) accepts a file without ``[controller]``: the instance then
    holds a zero controller and ``has_controller`` is false.

    Raises:
        ConfigError: a missing or malformed entry (the message names it and the file).
        ReachoptError: a missing or malformed network file.
    """
    path = Path(path)
    data = read_problem(path)
    try:
        return _build(data, path, check, need_controller)
    except ReachoptError as exc:
        raise type(exc)(f"{path.name}: {exc}") from exc


def _keys(table: Any, allowed: Iterable[str], where: str) -> None:
    """Reject the first key of ``table`` (if a table) outside ``allowed`` (ConfigError), naming the closest valid
    key."""
    if isinstance(table, dict):
        for key in sorted(set(table) - set(allowed)):
            raise ConfigError(str(unknown_name(f"key {where}", key, allowed)))


def _build(data: dict[str, Any], path: Path, check: bool, need_controller: bool = True) -> AbstractInstance:
    _keys(data, _TOP, "(top level)")
    name = str(data.get("name") or path.stem)
    kind = data.get("type", "sampled-data")
    period, steps = _time(data.get("time"))
    if kind == "vcas":
        if period != 1.0:
            raise ConfigError(f"VCAS updates once a second: [time] period must be 1, got {period:g}")
        return _vcas(data, path, name, steps)
    if kind != "sampled-data":
        raise ConfigError(f"type must be 'sampled-data' (the default) or 'vcas', got {kind!r}")
    plant = _plant(data.get("plant"), path.parent, period)
    n, m = plant.state_dim, plant.control_dim
    _keys(data.get("controller"), _CONTROLLER_KEYS, "[controller]")
    given = need_controller or data.get("controller") is not None
    controller = build_controller(data.get("controller"), path.parent, n, m) if given else _zero_controller(n, m)
    _freeze(controller)
    initial = _initial(data.get("initial"), n)
    prop = TemporalProperty.from_config(data.get("property"), n, steps * period)
    inst = SampledDataInstance(name, str(data.get("description", "")), plant, controller, initial, period, steps,
                               prop, _settings(data), _plot(data.get("plot"), n))
    inst.has_controller = given
    inst.source = path
    if check:
        _probe(inst)
        _capture(inst)
    return inst


def _zero_controller(n: int, m: int) -> nn.Sequential:
    """The placeholder of a problem without a controller (to be trained): ``u = 0``."""
    layer = nn.Linear(n, m, dtype=torch.float64)
    with torch.no_grad():
        layer.weight.zero_()
        layer.bias.zero_()
    return nn.Sequential(layer)


def _freeze(module: nn.Module) -> None:
    for p in module.parameters():
        p.requires_grad_(False)


def _number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _time(table: Any) -> tuple[float, int]:
    _keys(table, ("period", "steps"), "[time]")
    if not isinstance(table, dict) or "period" not in table or "steps" not in table:
        raise ConfigError("the problem needs [time] with period = <seconds> and steps = <number of periods>")
    period, steps = table["period"], table["steps"]
    if not _number(period) or period <= 0:
        raise ConfigError(f"[time] period must be a positive number of seconds, got {period!r}")
    if not isinstance(steps, int) or isinstance(steps, bool) or steps < 1:
        raise ConfigError(f"[time] steps must be a positive integer, got {steps!r}")
    return float(period), int(steps)


def _initial(table: Any, n: int) -> Box:
    if not isinstance(table, dict):
        raise ConfigError(f"the problem needs [initial] with x1 .. x{n}, each [lo, hi] or a number")
    keys = [f"x{i}" for i in range(1, n + 1)]
    extra = sorted(set(table) - set(keys))
    missing = [k for k in keys if k not in table]
    if extra or missing:
        raise ConfigError(f"[initial] must give exactly x1 .. x{n}" + (f"; missing {missing}" if missing else "")
                          + (f"; unknown {extra}" if extra else ""))
    lo, hi = [], []
    for k in keys:
        v = table[k]
        pair = [v, v] if _number(v) else v
        if not (isinstance(pair, list) and len(pair) == 2 and all(_number(b) for b in pair) and pair[0] <= pair[1]):
            raise ConfigError(f"[initial] {k} must be a number or [lo, hi] with lo <= hi, got {v!r}")
        lo.append(float(pair[0]))
        hi.append(float(pair[1]))
    return Box(lo, hi, dtype=torch.float64)


def _import(spec: str, base: Path, what: str):
    if not isinstance(spec, str) or ":" not in spec:
        raise ConfigError(f"[plant] {what} must be 'module:function', got {spec!r}")
    mod_name, fn_name = spec.split(":", 1)
    added = str(base) not in sys.path
    if added:
        sys.path.insert(0, str(base))
    try:
        mod = importlib.import_module(mod_name)
    except ImportError as exc:
        raise ConfigError(f"[plant] cannot import {mod_name!r} (looked next to the problem file too): {exc}") from exc
    finally:
        if added:
            sys.path.remove(str(base))
    fn = getattr(mod, fn_name, None)
    if not callable(fn):
        raise ConfigError(f"[plant] {mod_name} has no function {fn_name!r}")
    return fn


def _plant(table: Any, base: Path, period: float) -> System:
    if not isinstance(table, dict):
        raise ConfigError("the problem needs a [plant] table: preset = \"name\", or rhs / step = \"module:function\"")
    _keys(table, ("preset", "parameters", "rhs", "step", "state_dim", "control_dim"), "[plant]")
    if sum(k in table for k in ("preset", "rhs", "step")) != 1:
        raise ConfigError("[plant] needs exactly one of preset, rhs (continuous time) or step (discrete time)")
    if "preset" in table:
        params = table.get("parameters", {})
        if not isinstance(params, dict):
            raise ConfigError("[plant] parameters must be a table of keyword arguments")
        cls = PRESETS[str(table["preset"])]
        try:
            return cls(**params)
        except TypeError as exc:
            raise ConfigError(f"[plant] bad parameters for preset {table['preset']!r}: {exc}") from None
    dims = [table.get("state_dim"), table.get("control_dim")]
    if not all(isinstance(d, int) and not isinstance(d, bool) and d >= 1 for d in dims):
        raise ConfigError("[plant] with rhs or step needs positive integers state_dim and control_dim")
    if "rhs" in table:
        fn = _import(table["rhs"], base, "rhs")
        return System.from_ode(fn, state_dim=dims[0], control_dim=dims[1], period=period)
    fn = _import(table["step"], base, "step")
    return System.from_function(fn, state_dim=dims[0], control_dim=dims[1])


def _probe(inst: SampledDataInstance) -> None:
    """Evaluate the plant once at the centre of ``X_0`` under the controller's control: code that does not match
    ``state_dim`` / ``control_dim`` fails here, in one line, rather than deep inside the analysis."""
    n, m = inst.plant.state_dim, inst.plant.control_dim
    what, dims = ("rhs(x, u)" if inst.continuous else "step(x, u)"), f"state_dim = {n}, control_dim = {m}"
    x = inst.initial.center.to(torch.float64).reshape(1, n)
    with torch.no_grad():
        try:
            out = (inst.plant.rhs if inst.continuous else inst.plant.step)(x, inst.controller(x))
        except Exception as exc:  # a user's code fails in many ways (IndexError, RuntimeError, ...)
            raise ConfigError(f"[plant] {what} failed on x of shape [1, {n}] and u of shape [1, {m}] ({dims}): "
                              f"{type(exc).__name__}: {exc}; make state_dim and control_dim match the plant's "
                              "equations") from None
    if not isinstance(out, torch.Tensor) or tuple(out.shape) != (1, n):
        got = list(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
        raise ConfigError(f"[plant] {what} returns {got} for x of shape [1, {n}] ({dims}), not [1, {n}]: make "
                          "state_dim the number of state equations the plant returns")


def _capture(inst: SampledDataInstance) -> None:
    """Fail now if sound reachability cannot bound the loop (module docstring), naming the operation."""
    try:
        if not inst.continuous:
            inst.loop.graph  # noqa: B018 - captured once, cached on the loop for the reach computations
            return
    except UnsupportedOperationError as exc:
        raise ConfigError(f"[plant] the bound methods cannot capture the closed loop, so no sound reachable set can "
                          f"be computed: {exc}") from None
    from ...integration.sampled_data import capture_rhs
    from ...integration.series import constant_nodes
    from ...primitives import PRIMITIVES, supports

    ops = [op for op in PRIMITIVES if op not in ("input", "affine") and supports(op, "series")]
    smooth = [op for op in ops if PRIMITIVES[op].smooth]
    rules = (f"it has rules for affine maps, {', '.join(smooth)}, and {', '.join(o for o in ops if o not in smooth)} "
             "of the held control only")
    try:
        rhs = capture_rhs(inst.plant)
        missing = next((node for node in rhs.nodes if not supports(node.op, "series")), None)
        if missing is not None:
            raise UnsupportedOperationError(f"primitive {missing.op} -- {missing.origin}")
    except UnsupportedOperationError as exc:
        raise ConfigError(f"[plant] the validated integrator has no Taylor-series rule for an operation of the "
                          f"right-hand side ({exc}), so no sound reachable set can be computed; {rules}") from None
    try:
        constant_nodes(rhs.materialize(torch.float64), inst.plant.state_dim)
    except UnsupportedOperationError as exc:
        raise ConfigError(f"[plant] {exc}, so no sound reachable set can be computed; {rules}") from None


_SETTINGS = {"verify": {"method", "options", "split", "max_cells", "batch", "integration", "unroll",
                        "intermediate", "sets", "order", "symbols"},
             "falsify": {"samples", "substeps", "seed", "gradient_steps", "starts", "budget"}}


def _settings(data: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, allowed in _SETTINGS.items():
        table = data.get(key, {})
        if not isinstance(table, dict):
            raise ConfigError(f"[{key}] must be a table")
        _keys(table, allowed, f"[{key}]")
        out[key] = dict(table)
    integration = out["verify"].get("integration")
    if integration is not None and not isinstance(integration, dict):
        raise ConfigError("[verify] integration must be a table such as { order = 4, substeps = 5 }")
    _keys(integration, [f.name for f in dataclasses.fields(TaylorIntegration)], "[verify.integration]")
    _method(out["verify"])
    from ..problem_training.settings import TrainTable

    TrainTable.from_table(data.get("train"))  # checked now: a typo fails at load time, not after training
    if data.get("train"):
        out["train"] = dict(data["train"])
    return out


def override_verify(instance: AbstractInstance, **settings: Any) -> AbstractInstance:
    """``instance`` with keys of its ``[verify]`` table replaced (``None`` values are ignored), checked as the file's
    own keys are (e.g. ``reachopt verify FILE --sets taylor --order 3``).

    Raises:
        ConfigError: an unknown key or a bad value.
    """
    cfg = dict(instance.settings.get("verify", {}))
    cfg.update({k: v for k, v in settings.items() if v is not None})
    _keys(cfg, _SETTINGS["verify"], "[verify]")
    _method(cfg)
    instance.settings["verify"] = cfg
    return instance


def _method(cfg: dict[str, Any]) -> None:
    """Build the ``[verify]`` bound method once, so that an unknown method or option fails at load time."""
    from ...engine.registry import get_verifier, verifier_class

    method, options = cfg.get("method", "crown"), cfg.get("options", {})
    if not isinstance(method, str) or not isinstance(options, dict):
        raise ConfigError("[verify] method must be a bound method's name and options a table of its options")
    sets = cfg.get("sets", "box")
    if sets not in ("box", "taylor"):
        raise ConfigError(f"[verify] sets must be \"box\" or \"taylor\", got {sets!r}")
    if sets == "taylor" and (method != "crown" or int(cfg.get("unroll", 1)) != 1):
        raise ConfigError("[verify] sets = \"taylor\" composes the controller through CROWN: use method = "
                          "\"crown\" and no unroll")
    for key in ("order", "symbols"):
        value = cfg.get(key, 2)
        if isinstance(value, bool) or not isinstance(value, int) or value < (1 if key == "order" else 0):
            raise ConfigError(f"[verify] {key} must be an integer >= {1 if key == 'order' else 0}, got {value!r}")
    try:
        get_verifier(method, **options)
    except ReachoptError:
        raise
    except (TypeError, ValueError) as exc:  # an unknown keyword argument, or a bad value, of its constructor
        params = inspect.signature(verifier_class(method)).parameters
        _keys(options, [p for p in params if p != "self"], "[verify.options]")
        raise ConfigError(f"[verify] options of method {method!r}: {exc}") from None


def _plot(table: Any, n: int) -> list[tuple[str, str]]:
    if table is None:
        return [("x1", "x2")] if n > 1 else [("t", "x1")]
    _keys(table, ("projections",), "[plot]")
    projections = table.get("projections") if isinstance(table, dict) else None
    if not isinstance(projections, list) or not projections:
        raise ConfigError("[plot] projections must be a list of [x_axis, y_axis] pairs such as [[\"t\", \"x1\"]]")
    out = []
    for pair in projections:
        if not (isinstance(pair, list) and len(pair) == 2 and all(isinstance(a, str) for a in pair)):
            raise ConfigError(f"[plot] each projection is a pair of axis expressions, got {pair!r}")
        for axis in pair:
            if axis != "t":
                parse_expression(axis, n)
        out.append((pair[0], pair[1]))
    return out


def _vcas(data: dict[str, Any], path: Path, name: str, steps: int) -> VCASInstance:
    table = data.get("vcas")
    if not isinstance(table, dict):
        raise ConfigError("a problem of type 'vcas' needs a [vcas] table")
    _keys(table, ("networks", "input", "acceleration", "compliance", "initial_advisory"), "[vcas]")
    files = table.get("networks")
    if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
        raise ConfigError("[vcas] networks must be the list of the nine network files, by previous advisory")
    norm = table.get("input", ["x1", "x2", "x3"])
    nets = []
    for f in files:
        net = nn.Sequential(affine_layer([str(t) for t in norm], 3, "x"), load_network(path.parent / f))
        _freeze(net)
        nets.append(net)
    initial = _initial(data.get("initial"), 3)
    prop = TemporalProperty.from_config(data.get("property"), 3, float(steps))
    return VCASInstance(name, str(data.get("description", "")), nets, str(table.get("acceleration", "middle")),
                        str(table.get("compliance", "juliareach")), str(table.get("initial_advisory", "COC")),
                        initial, steps, prop, _settings(data), _plot(data.get("plot"), 3))

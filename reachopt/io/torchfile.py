"""reachopt's own controller file (``.pt``): the layer list as data and the weights, read without unpickling code.

A controller file is a ``torch.save`` of a dictionary

```python
{"format": "reachopt-controller", "version": 1,
 "controller": {"type": "sequential", "layers": [{"type": "linear", "bias": True}, {"type": "relu"}, ...]},
 "policy": {"0.weight": tensor, "0.bias": tensor, ...}}        # the module's state_dict
```

The description names each layer's type and the settings that are not tensors (``hardtanh``'s limits); the tensors
come from ``policy``, and the module rebuilt from the description must take that state dict exactly (same keys and
shapes), so the two cannot disagree. Files are read with ``torch.load(weights_only=True)``: nothing in them is
executed. A training checkpoint written with a ``controller`` field
([`save_checkpoint`][reachopt.training.checkpoint.save_checkpoint]) is the same kind of file, and a run directory
stands for its ``checkpoint.pt``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn

from ..errors import ReachoptError, UnsupportedOperationError
from ..policies.layers import Clamp, Deadzone

__all__ = ["CONTROLLER_FORMAT", "RUN_CHECKPOINT", "describe_controller", "load_pt", "save_controller"]

CONTROLLER_FORMAT = "reachopt-controller"
"""The ``format`` entry of a controller file written by [save_controller][reachopt.io.torchfile.save_controller]."""
RUN_CHECKPOINT = "checkpoint.pt"
"""The checkpoint file of a run directory; ``load_controller(RUN_DIR)`` reads it."""
_VERSION = 1
_PLAIN: dict[str, type[nn.Module]] = {"relu": nn.ReLU, "tanh": nn.Tanh, "sigmoid": nn.Sigmoid, "identity": nn.Identity}


def describe_controller(module: nn.Module) -> dict[str, Any]:
    """The architecture of ``module`` as data: a nested dict of layer types (no tensors).

    Raises:
        UnsupportedOperationError: a layer other than ``Sequential``, ``Linear``, ``ReLU``, ``Tanh``, ``Sigmoid``,
            ``Identity``, ``Hardtanh``, [Clamp][reachopt.policies.layers.Clamp] or
            [Deadzone][reachopt.policies.layers.Deadzone].
    """
    if isinstance(module, nn.Sequential):
        return {"type": "sequential", "layers": [describe_controller(m) for m in module]}
    if isinstance(module, nn.Linear):
        return {"type": "linear", "bias": module.bias is not None}
    if isinstance(module, nn.Hardtanh):
        return {"type": "hardtanh", "min": float(module.min_val), "max": float(module.max_val)}
    if isinstance(module, Clamp | Deadzone):
        return {"type": type(module).__name__.lower()}
    for name, cls in _PLAIN.items():
        if type(module) is cls:
            return {"type": name}
    raise UnsupportedOperationError(f"cannot describe layer {type(module).__name__} in a controller file; "
                                    f"supported: Sequential, Linear, Hardtanh, Clamp, Deadzone, {sorted(_PLAIN)}")


def save_controller(controller: nn.Module, path: str | Path) -> Path:
    """Write ``controller`` to ``path`` (``.pt``) as a self-describing file that
    [load_controller][reachopt.io.controller.load_controller] reads back."""
    path = Path(path)
    state = {k: v.detach().cpu().clone() for k, v in controller.state_dict().items()}
    torch.save({"format": CONTROLLER_FORMAT, "version": _VERSION, "controller": describe_controller(controller),
                "policy": state}, path)
    return path


def _build(desc: Any, sd: dict[str, torch.Tensor], prefix: str) -> nn.Module:
    """The module of one description entry, its tensors taken from ``sd`` under ``prefix``."""
    kind = desc.get("type") if isinstance(desc, dict) else None
    if kind == "sequential":
        return nn.Sequential(*(_build(d, sd, f"{prefix}{i}.") for i, d in enumerate(desc.get("layers", []))))
    if kind in _PLAIN:
        return _PLAIN[kind]()
    if kind == "hardtanh":
        return nn.Hardtanh(float(desc["min"]), float(desc["max"]))
    if kind == "clamp":
        return Clamp(sd[prefix + "lower"], sd[prefix + "upper"])
    if kind == "deadzone":
        return Deadzone(sd[prefix + "width"])
    if kind == "linear":
        out, n_in = sd[prefix + "weight"].shape
        return nn.Linear(n_in, out, bias=bool(desc.get("bias", True)))
    raise ReachoptError(f"unknown layer description {desc!r}")


def _rebuild(desc: Any, sd: dict[str, torch.Tensor]) -> nn.Module:
    """The module described by ``desc`` holding exactly the tensors of ``sd`` (in their own dtype)."""
    model = _build(desc, sd, "")
    dtypes = {v.dtype for v in sd.values() if v.is_floating_point()}
    if len(dtypes) == 1:
        model = model.to(dtypes.pop())
    try:
        model.load_state_dict(sd, strict=True)
    except RuntimeError as exc:
        detail = " ".join(str(exc).split())[:300]
        raise ReachoptError(f"the weights do not fit the described layers ({detail})") from exc
    return model


def load_pt(path: str | Path, dtype: torch.dtype = torch.float32) -> nn.Module:
    """The controller of a reachopt controller file, a training checkpoint that describes its controller, or a
    run directory (its ``checkpoint.pt``).

    Raises:
        ReachoptError: not a torch file, or a file (such as a checkpoint of an older reachopt) without a controller
            description; the message says what to do.
    """
    path = Path(path)
    if path.is_dir():
        path = path / RUN_CHECKPOINT
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # the unpickler of arbitrary bytes raises many types
        raise ReachoptError(f"could not read {path} as a torch file: {type(exc).__name__}") from exc
    if not isinstance(data, dict) or not isinstance(data.get("policy"), dict):
        raise ReachoptError(f"{path} holds no controller (neither a reachopt controller file nor a checkpoint)")
    if "controller" not in data:
        raise ReachoptError(f"{path} is a checkpoint without a controller description (written by an older "
                            "reachopt); load its run with reachopt.load_run(RUN_DIR).loop.controller")
    try:
        model = _rebuild(data["controller"], data["policy"])
    except KeyError as exc:
        raise ReachoptError(f"{path}: the weights lack the tensor {exc} of a described layer") from exc
    except (ReachoptError, TypeError, ValueError, AttributeError) as exc:
        raise ReachoptError(f"{path}: the controller cannot be rebuilt ({exc})") from exc
    return model.to(dtype)

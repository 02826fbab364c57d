"""Controllers from files: one loader, [`load_controller`][reachopt.io.controller.load_controller], for ONNX
([`onnx`][reachopt.io.onnx]), ``.nnet`` ([`nnet`][reachopt.io.nnet]), the ``.mat`` weight layout
([`mat`][reachopt.io.mat]) and reachopt's own ``.pt`` controller files and run directories
([`torchfile`][reachopt.io.torchfile]), which [`save_controller`][reachopt.io.torchfile.save_controller] writes.

Each format gives a ``torch.nn.Sequential`` of ``Linear`` / ``ReLU`` / ``Tanh`` / ``Sigmoid`` (and
[`reachopt.policies.Clamp`][reachopt.policies.layers.Clamp]) layers, which
[`reachopt.ClosedLoop`][reachopt.graph.closed_loop.ClosedLoop] captures like any policy. The file
readers (``onnx``, ``scipy``) are imported only when a loader runs. Everything in the package that reads a
controller file goes through ``load_controller``.
"""

from __future__ import annotations

from .controller import FORMATS as FORMATS
from .controller import format_options as format_options
from .controller import load_controller as load_controller
from .torchfile import describe_controller as describe_controller
from .torchfile import save_controller as save_controller

__all__ = ["FORMATS", "describe_controller", "format_options", "load_controller", "save_controller"]

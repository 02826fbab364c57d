"""Controllers from files: ONNX ([`onnx`][reachopt.io.onnx]), ``.nnet`` ([`nnet`][reachopt.io.nnet]) and the ``.mat``
weight layout ([`mat`][reachopt.io.mat]).

Each loader returns a ``torch.nn.Sequential`` of ``Linear`` / ``ReLU`` / ``Tanh`` / ``Sigmoid`` (and
[`reachopt.policies.Clamp`][reachopt.policies.layers.Clamp]) layers, which
[`reachopt.ClosedLoop`][reachopt.graph.closed_loop.ClosedLoop] captures like any policy. The file
readers (``onnx``, ``scipy``) are imported only when a loader runs.
"""

from __future__ import annotations

from .layers import sequential_from_layers as sequential_from_layers
from .mat import load_mat as load_mat
from .nnet import load_nnet as load_nnet
from .nnet import read_nnet as read_nnet
from .onnx import load_onnx as load_onnx

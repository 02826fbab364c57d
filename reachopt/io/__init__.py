"""Controllers from files: ONNX (:mod:`.onnx`), ``.nnet`` (:mod:`.nnet`) and the ``.mat`` weight layout (:mod:`.mat`).

Each loader returns a ``torch.nn.Sequential`` of ``Linear`` / ``ReLU`` / ``Tanh`` / ``Sigmoid`` (and
:class:`reachopt.policies.Clamp`) layers, which :class:`reachopt.ClosedLoop` captures like any policy. The file
readers (``onnx``, ``scipy``) are imported only when a loader runs.
"""

from __future__ import annotations

from .layers import sequential_from_layers as sequential_from_layers
from .mat import load_mat as load_mat
from .nnet import load_nnet as load_nnet
from .nnet import read_nnet as read_nnet
from .onnx import load_onnx as load_onnx

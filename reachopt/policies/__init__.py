"""Control policies: the paper's MLP, an affine policy, output clamps and an output dead zone.

Any ``torch.nn.Sequential`` of Linear / ReLU / Tanh / Sigmoid / Hardtanh / [Clamp][reachopt.policies.Clamp] /
[Deadzone][reachopt.policies.Deadzone] layers works as a controller; these classes add the paper's initialisation,
control limits and a dead zone. Controllers stored in files (ONNX, ``.nnet``, ``.mat``, reachopt's ``.pt``) load
with [load_controller][reachopt.io.controller.load_controller] (here as ``ro.policies.load_controller``), and
[save_controller][reachopt.io.torchfile.save_controller] writes one to a ``.pt`` file.
"""

from ..io.controller import load_controller as load_controller
from ..io.torchfile import save_controller as save_controller
from .layers import Clamp as Clamp
from .layers import Deadzone as Deadzone
from .networks import MLP as MLP
from .networks import Affine as Affine

__all__ = ["MLP", "Affine", "Clamp", "Deadzone", "load_controller", "save_controller"]

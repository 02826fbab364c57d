"""Systems: the :class:`System` interface and the preset dynamics."""

from .base import FunctionSystem as FunctionSystem
from .base import System as System
from .presets import CruiseControl as CruiseControl
from .presets import DoubleIntegrator as DoubleIntegrator
from .presets import Pendulum as Pendulum
from .presets import Quadrotor6D as Quadrotor6D
from .presets import Unicycle as Unicycle
from .presets import VanDerPol as VanDerPol

PRESETS: dict[str, type[System]] = {
    "unicycle": Unicycle,
    "quadrotor6d": Quadrotor6D,
    "double_integrator": DoubleIntegrator,
    "van_der_pol": VanDerPol,
    "pendulum": Pendulum,
    "cruise_control": CruiseControl,
}
"""Preset systems by name (as used by the command line)."""

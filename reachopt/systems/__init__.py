"""Systems: the [`System`][reachopt.systems.base.System] interface and the preset dynamics."""

from ..names import NameTable
from . import arch_comp as arch_comp
from .base import FunctionODESystem as FunctionODESystem
from .base import FunctionSystem as FunctionSystem
from .base import ODESystem as ODESystem
from .base import System as System
from .base import TaylorIntegration as TaylorIntegration
from .presets import CruiseControl as CruiseControl
from .presets import DoubleIntegrator as DoubleIntegrator
from .presets import Pendulum as Pendulum
from .presets import Quadrotor6D as Quadrotor6D
from .presets import Unicycle as Unicycle
from .presets import VanDerPol as VanDerPol
from .sampled import UnicycleCT as UnicycleCT

PRESETS: NameTable[type[System]] = NameTable("system", {
    "unicycle": Unicycle,
    "quadrotor6d": Quadrotor6D,
    "double-integrator": DoubleIntegrator,
    "van-der-pol": VanDerPol,
    "pendulum": Pendulum,
    "cruise-control": CruiseControl,
    "arch-acc": arch_comp.ACC,
    "arch-tora": arch_comp.TORA,
    "arch-unicycle": arch_comp.UnicycleCar,
    "arch-single-pendulum": arch_comp.SinglePendulum,
    "arch-double-pendulum": arch_comp.DoublePendulum,
    "arch-airplane": arch_comp.Airplane,
    "arch-attitude-control": arch_comp.AttitudeControl,
    "arch-quad": arch_comp.Quadrotor,
    "arch-docking": arch_comp.Docking,
    "arch-cartpole": arch_comp.CartPole,
    "arch-nav": arch_comp.NAV,
    "unicycle-ct": UnicycleCT,
})
"""Preset systems by name (as used by experiments and the command line; ``double_integrator`` works too).

The ``arch-*`` entries are the continuous-time ARCH-COMP AINNCS plants ([reachopt.systems.arch_comp][]).
"""

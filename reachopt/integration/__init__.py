"""Validated integration of continuous-time plants under sample-and-hold control.

A loop whose plant is an [ODESystem][reachopt.systems.base.ODESystem] is captured as one graph: the controller,
then ``S`` Taylor substeps of the plant ([reachopt.integration.sampled_data][]). The polynomial part of each substep
is made of ordinary primitives ([reachopt.integration.series][]); its Lagrange remainder, bounded over an a-priori
enclosure found by interval Picard iteration ([reachopt.integration.intervals][]), is a ``flow-remainder`` node
([reachopt.primitives.flow][]) whose bounds are intervals ([reachopt.integration.flow][]). Every bound method then
applies unchanged.
"""

from .flow import TaylorFlow as TaylorFlow
from .intervals import PicardSettings as PicardSettings
from .sampled_data import capture_rhs as capture_rhs
from .sampled_data import capture_sampled_data as capture_sampled_data
from .sampled_data import taylor_flow as taylor_flow

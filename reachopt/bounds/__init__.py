"""Bound propagation on captured graphs.

Modules: :mod:`~reachopt.bounds.primitives` (the primitive records), :mod:`~reachopt.bounds.ibp`,
:mod:`~reachopt.bounds.crown`, :mod:`~reachopt.bounds.alpha_crown`.
"""

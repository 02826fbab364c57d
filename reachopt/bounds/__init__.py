"""Bound propagation on captured graphs.

Modules: [`primitives`][reachopt.primitives] (the primitive records), [`ibp`][reachopt.bounds.ibp],
[`crown`][reachopt.bounds.crown], [`alpha_crown`][reachopt.bounds.alpha_crown].
"""

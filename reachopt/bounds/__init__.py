"""Bound propagation on captured graphs.

Modules: [`ibp`][reachopt.bounds.ibp], [`crown`][reachopt.bounds.crown] (the reference CROWN, rigorous in float64
with [`rounding_ledger`][reachopt.bounds.rounding_ledger]), [`alpha_crown`][reachopt.bounds.alpha_crown]; the fast
CROWN path: [`plan`][reachopt.bounds.plan] (the planned step), [`fast`][reachopt.bounds.fast] (steps outside
autograd, whole-reach gradients), [`jacobian`][reachopt.bounds.jacobian] (a step's state Jacobian from one backward
sweep), [`leaves`][reachopt.bounds.leaves] (weights as one flat vector), [`compiled`][reachopt.bounds.compiled]
(compiled kernels, cached on disk) and [`compile_worker`][reachopt.bounds.compile_worker] (the second process that
compiles a step's forward kernel); the fast path is for training and does not round outward. The primitive records
live in [`reachopt.primitives`][reachopt.primitives].
"""

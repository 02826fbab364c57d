"""What the verifier backends share: solver encodings, solver set-up, safe dual bounds, bound provenance.

* [encode_cvxpy][reachopt.solvers.encode_cvxpy] and [encode_casadi][reachopt.solvers.encode_casadi]: the captured
  graph as cvxpy constraints (LP, MILP) and as a CasADi expression (NLP), each primitive's rule read from its record;
* [dual_solve][reachopt.solvers.dual_solve], [safe_bounds][reachopt.solvers.safe_bounds],
  [safe_milp][reachopt.solvers.safe_milp], [safe_psd][reachopt.solvers.safe_psd]: bounds that hold whatever the
  solver returned (a dual point evaluated in exact-error arithmetic);
* [highs_setup][reachopt.solvers.highs_setup]: HiGHS muted through its own options;
* [provenance][reachopt.solvers.provenance]: which computation gave each side of a box.

This stage sits between the reach vocabulary and the backends ([reachopt.verifiers][]); solvers (cvxpy, CasADi,
highspy) are imported inside functions.
"""

"""Taylor-model sets: polynomials in the normalised coordinates of ``X_0`` with rigorous remainders.

A state set is ``x = p(z) + G e + [-r, r]``: ``p`` a polynomial of order ``<= k`` in ``z`` in ``[-1, 1]^m`` (the
cell of ``X_0`` scaled to the unit cube), ``G e`` the symbolic remainder of earlier periods (``e`` in ``[-1,
1]^q``), ``r`` an interval radius. Unlike a box, the set remembers which initial state each point came from, so a
contracting closed loop, or a rotation, does not inflate it (the wrapping effect of boxes).

* [reachopt.taylor.basis][]: the monomials and their product table;
* [reachopt.taylor.model][]: the models and their arithmetic, rounded outward in float64;
* [reachopt.taylor.functions][]: elementary functions with validated remainders;
* [reachopt.taylor.graph_eval][]: captured graphs evaluated on models, and CROWN's linear bounds substituted for
  a controller;
* [reachopt.taylor.loop_step][]: one period of a closed loop (discrete-time plants, and continuous-time plants
  through the validated integrator's Taylor polynomial and remainders).

The tube loop's chain of these sets is [reachopt.engine.taylor_chain][]; users ask for it with
``ro.reach(loop, X0, T, method="crown", sets="taylor", order=k)`` or ``sets = "taylor"`` in a problem file's
``[verify]`` table. Concept page: ``docs/concepts/taylor-models.md``.
"""

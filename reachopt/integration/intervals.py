"""Interval evaluation of a captured graph, and the a-priori enclosure of a flow by interval Picard iteration.

The interval rule of every node is its primitive record's (the same rules IBP uses); this small evaluator lives
here, beside the graph stage, because the integration nodes of a loop's graph need it while the loop is captured.
"""

from __future__ import annotations

import torch

from ..errors import IntegrationError
from ..graph.graph import ConcreteGraph
from ..graph.interval_rule import interval_node
from ..primitives.rounding import is_rigorous, outward_rounding, round_down, round_up

__all__ = ["PicardSettings", "a_priori_enclosure", "graph_interval"]

Bounds = tuple[torch.Tensor, torch.Tensor]


def graph_interval(graph: ConcreteGraph, lower: torch.Tensor, upper: torch.Tensor) -> Bounds:
    """Interval bounds of the graph's output over the input box ``[B, input size]`` (interval arithmetic, rounded
    outward in float64)."""
    bounds: list[Bounds | None] = [None] * len(graph.nodes)
    bounds[0] = (lower, upper)
    for node in graph.nodes[1 : graph.output + 1]:
        bounds[node.index] = interval_node(node, bounds)
    return bounds[graph.output]


class PicardSettings:
    """Settings of the a-priori enclosure search.

    Attributes:
        iterations: Picard iterations per attempt before the step is split.
        splits: how many times a step may be halved (``2**splits`` pieces at most) before giving up.
        inflation: relative widening of a candidate that is not yet an enclosure.
        contractions: images ``E <- N(E) ∩ E`` taken after an enclosure ``E`` is found (see
            [`a_priori_enclosure`][reachopt.integration.intervals.a_priori_enclosure]).
    """

    def __init__(self, iterations: int = 30, splits: int = 5, inflation: float = 0.1, contractions: int = 4) -> None:
        self.iterations, self.splits, self.inflation = int(iterations), int(splits), float(inflation)
        self.contractions = int(contractions)


def _rhs(rhs: ConcreteGraph, xl, xh, ul, uh) -> Bounds:
    fl, fh = graph_interval(rhs, torch.cat([xl, ul], -1), torch.cat([xh, uh], -1))
    return fl, fh


def _picard_image(rhs, xl, xh, ul, uh, el, eh, tau: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``X + [0, tau] F(E x U)`` and whether ``F`` was finite (per row)."""
    fl, fh = _rhs(rhs, el, eh, ul, uh)
    finite = torch.isfinite(fl).all(-1) & torch.isfinite(fh).all(-1)
    return (*_advance(xl, xh, fl.clamp(max=0), fh.clamp(min=0), tau), finite)


def _advance(xl, xh, fl, fh, tau: float) -> Bounds:
    """``[xl + tau fl, xh + tau fh]``, rounded outward in float64 (each product and sum rounds once)."""
    if not is_rigorous(xl):
        return xl + tau * fl, xh + tau * fh
    return round_down(xl + round_down(tau * fl)), round_up(xh + round_up(tau * fh))


def _attempt(rhs, xl, xh, ul, uh, tau: float, settings: PicardSettings, pad: torch.Tensor):
    """One Picard search over ``[0, tau]``: ``(E_lo, E_hi, ok, finite, image)`` per row; ``finite`` says whether
    the rhs is finite over the start box itself (a candidate that grows until the rhs overflows just fails), and
    ``image`` is ``(N(E)_lo, N(E)_hi, finite)`` of the returned ``E`` where ``ok`` (the contraction's first image)."""
    nl, nh, finite = _picard_image(rhs, xl, xh, ul, uh, xl, xh, tau)
    grow = settings.inflation * (nh - nl) + pad
    el, eh = nl - grow, nh + grow
    ok = torch.zeros(xl.shape[0], dtype=torch.bool, device=xl.device)
    alive = finite.clone()
    image = (nl, nh, finite)
    for _ in range(settings.iterations):
        nl, nh, fin = _picard_image(rhs, xl, xh, ul, uh, el, eh, tau)
        alive = alive & fin
        inside = ~ok & alive & (nl >= el).all(-1) & (nh <= eh).all(-1)
        fresh = ~ok  # rows whose E the last iteration inflated: their image is this one
        image = tuple(torch.where(fresh.view(-1, *([1] * (a.dim() - 1))), a, b)
                      for a, b in zip((nl, nh, fin), image, strict=True))
        if bool(inside.any()):
            # E is an enclosure, so is its image N(E) (inclusion monotonicity), tighter: keep it where it verifies
            ml, mh, mfin = _picard_image(rhs, xl, xh, ul, uh, nl, nh, tau)
            tighter = inside & (ml >= nl).all(-1) & (mh <= nh).all(-1)
            el = torch.where(tighter[:, None], nl, el)
            eh = torch.where(tighter[:, None], nh, eh)
            image = (torch.where(tighter[:, None], ml, image[0]), torch.where(tighter[:, None], mh, image[1]),
                     torch.where(tighter, mfin, image[2]))
        ok = ok | inside
        if bool((ok | ~alive).all()):
            break
        grow = settings.inflation * (nh - nl) + pad
        busy = (~ok & alive)[:, None]
        el = torch.where(busy, torch.minimum(el, nl - grow), el)
        eh = torch.where(busy, torch.maximum(eh, nh + grow), eh)
    return el, eh, ok, finite, image


def _contract(rhs, xl, xh, ul, uh, el, eh, tau: float, times: int, pad: torch.Tensor, image=None) -> Bounds:
    """``E <- (N(E) + pad) ∩ E`` up to ``times`` times, for enclosures ``E`` (stops early once nothing shrinks);
    ``image``: ``N(E)`` of the given ``E`` where the search computed it already.

    Sound: every solution from ``X`` stays in ``E`` on ``[0, tau]``, so ``x(t) = x(0) + int_0^t f(x, u)`` lies in
    ``X + [0, tau] F(E x U) = N(E)`` too. A candidate that is inflated past what it needs (chains such as
    ``x3' = x4, x4' = u`` converge one coordinate per iteration) shrinks to about its fixed point.
    """
    for _ in range(times):
        nl, nh, finite = image if image is not None else _picard_image(rhs, xl, xh, ul, uh, el, eh, tau)
        image = None
        nl, nh = torch.where(finite[:, None], nl - pad, el), torch.where(finite[:, None], nh + pad, eh)
        tl, th = torch.maximum(el, nl), torch.minimum(eh, nh)
        if not bool(((tl > el) | (th < eh)).any()):
            break
        el, eh = tl, th
    return el, eh


def a_priori_enclosure(rhs: ConcreteGraph, x: Bounds, u: Bounds, tau: float, settings: PicardSettings,
                       pad: torch.Tensor, depth: int = 0) -> Bounds:
    """A box ``E`` with ``X + [0, tau] F(E x U) ⊆ E`` (rows ``[N, n]``): it contains every solution from ``X``
    under every held control in ``U`` on ``[0, tau]`` (Picard-Lindelöf). Where no such box is found the step is
    halved (the second half starts from ``X + (tau/2) F(E_1 x U)``) up to ``settings.splits`` times.

    Raises:
        IntegrationError: the right-hand side is not finite over a box met, or no enclosure exists at the
            finest split (the solution may blow up within the step).
    """
    (xl, xh), (ul, uh) = x, u
    with outward_rounding(False):  # the search; its result is verified with outward rounding below
        el, eh, ok, finite, image = _attempt(rhs, xl, xh, ul, uh, tau, settings, pad)
    if not bool(finite.all()):
        i = int((~finite).nonzero()[0])
        raise IntegrationError(
            f"the right-hand side is not finite over the box x in {_fmt(xl[i], xh[i])}, u in {_fmt(ul[i], uh[i])} "
            f"(met while enclosing the flow over a step of {tau:g} s); no sound enclosure exists")
    if bool(ok.all()):
        with outward_rounding(False):
            el, eh = _contract(rhs, xl, xh, ul, uh, el, eh, tau, settings.contractions, pad, image)
        if not is_rigorous(xl):  # the search's own check is in this arithmetic already
            return el, eh
        enclosure = _verified(rhs, xl, xh, ul, uh, el, eh, tau, pad)
        if enclosure is not None:
            return enclosure
        ok = torch.zeros_like(ok)  # not an enclosure in exact arithmetic (a few ulp short): split the step
    if depth >= settings.splits:
        i = int((~ok).nonzero()[0])
        raise IntegrationError(
            f"no a-priori enclosure of the flow over an integration substep from x in {_fmt(xl[i], xh[i])} under u "
            f"in {_fmt(ul[i], uh[i])}: interval Picard iteration did not converge even on pieces of {tau:g} s (the "
            f"substep halved {depth} times). The solution may blow up within the substep, or the box is too wide "
            "for it; use more substeps, a higher graph degree or a smaller set (a partition of X_0)")
    half = tau / 2
    e1 = a_priori_enclosure(rhs, x, u, half, settings, pad, depth + 1)
    fl, fh = _rhs(rhs, e1[0], e1[1], ul, uh)
    mid = _advance(xl, xh, fl, fh, half)
    e2 = a_priori_enclosure(rhs, mid, u, half, settings, pad, depth + 1)
    return torch.minimum(e1[0], e2[0]), torch.maximum(e1[1], e2[1])


def _verified(rhs, xl, xh, ul, uh, el, eh, tau: float, pad: torch.Tensor) -> Bounds | None:
    """The candidate ``E`` (or ``E`` widened by ``pad``) when ``X + [0, tau] F(E x U) ⊆ E`` holds with the interval
    evaluation rounded outward (in float64: then it holds in exact arithmetic, and ``E`` encloses the flow whatever
    arithmetic found it); ``None`` when neither does."""
    for grow in (0.0, 1.0):
        cl, ch = el - grow * pad, eh + grow * pad
        nl, nh, finite = _picard_image(rhs, xl, xh, ul, uh, cl, ch, tau)
        if bool(finite.all()) and bool((nl >= cl).all()) and bool((nh <= ch).all()):
            return cl, ch
    return None


def _fmt(lo: torch.Tensor, hi: torch.Tensor) -> str:
    pairs = ", ".join(f"[{a:.6g}, {b:.6g}]" for a, b in zip(lo.tolist(), hi.tolist(), strict=True))
    return f"({pairs})"

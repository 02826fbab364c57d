"""Loss terms on reachable boxes (the paper's terms), their registry, and their weighted sum.

A term of the objective is one [`LossTerm`][reachopt.training.losses.LossTerm] record in
[`TERMS`][reachopt.training.losses.TERMS]: its name (the key of its weight in a loss config and of its value in the
logged metrics), its function of the tube, the loss options it reads with their defaults, what it needs, and its row
of the docs table. The settings ([`check_loss_config`][reachopt.training.losses.check_loss_config]), the
[`Objective`][reachopt.training.losses.Objective], the trainer's metrics and the docs
([`terms_table`][reachopt.training.losses.terms_table]) all read that registry, so adding a term is one record and
one [`register_term`][reachopt.training.losses.register_term] call. The formulas themselves (``overlap``,
``volume``, ...: functions of stacked corners ``[K, n]``, differentiable) live in
`reachopt.training.formulas` and are re-exported here.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import torch

from ..errors import ConfigError, UnknownNameError
from ..names import unknown_name
from ..specs import Invariance, ReachAvoid
from .formulas import (
    goal_distance,
    invariance,
    invariance_violation,
    obstacle_entry,
    obstacle_proximity,
    overlap,
    rest,
    velocity,
    volume,
)

__all__ = ["TERMS", "LossTerm", "Objective", "TermInput", "UnknownLossTermError", "check_loss_config",
           "goal_distance", "invariance", "invariance_violation", "obstacle_entry", "obstacle_proximity", "overlap",
           "register_term", "rest", "terms_table", "unregister_term", "velocity", "volume"]


class UnknownLossTermError(UnknownNameError, ConfigError):
    """A loss config names a term or an option that no registered term has; the message names the closest ones."""


@dataclass(frozen=True)
class TermInput:
    """What a term's function reads: the tube ``R_0..R_T`` and the objective that scores it.

    Attributes:
        lower, upper: corners ``[T+1, n]`` of ``R_0..R_T`` (row 0 is ``X_0``).
        objective: the [`Objective`][reachopt.training.losses.Objective] (its spec, options, ``X_0``).
        loop: the closed loop (``None`` unless the caller passed it; a term with ``loop=True`` always has it).
    """

    lower: torch.Tensor
    upper: torch.Tensor
    objective: Objective
    loop: Any = None

    @property
    def steps(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The corners of ``R_1..R_T`` (most terms sum over these)."""
        return self.lower[1:], self.upper[1:]

    @property
    def late(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The corners of ``R_{t_inv}..R_T``."""
        t = _t_inv(self.objective)
        return self.lower[t:], self.upper[t:]

    @property
    def spec(self) -> ReachAvoid | Invariance:
        """The objective's spec (goal, obstacles)."""
        return self.objective.spec

    def option(self, key: str) -> Any:
        """The objective's value of a loss option (``vol_dims``, ...)."""
        return self.objective.options[key]

    def obstacle_sum(self, term: Callable[[Any], torch.Tensor]) -> torch.Tensor:
        """``sum_j term(o_j)`` over the spec's obstacles (``0`` without any)."""
        return sum((term(o) for o in self.spec.obstacles), self.lower[1:].sum() * 0)


@dataclass(frozen=True)
class LossTerm:
    """One term of the objective: all that the settings, the objective, the metrics and the docs know of it.

    Attributes:
        name: the key of the term's weight in a loss config (``weights``) and of its value in the logged metrics
            (``terms`` of each ``metrics.jsonl`` line, the progress bar, ``loss.png``).
        compute: the term's unweighted value on a [`TermInput`][reachopt.training.losses.TermInput] (a
            differentiable scalar).
        formula: what it sums over the steps, for the docs table (Markdown).
        doc: one line: what the term is for.
        options: the loss options (config keys beside ``weights``) it reads, with their defaults; a key that
            several terms read has one default.
        needs: ``needs(objective)`` is ``None`` when the term can be computed, else what it lacks, as the end of a
            sentence (``"need a goal but the spec has none"``).
        loop: the term also needs the closed loop (``objective(lower, upper, loop=loop)``).
        weight: its weight when a config's ``weights`` does not name it (``0``: off).
    """

    name: str
    compute: Callable[[TermInput], torch.Tensor]
    formula: str
    doc: str
    options: Mapping[str, Any] = field(default_factory=dict)
    needs: Callable[[Objective], str | None] | None = None
    loop: bool = False
    weight: float = 0.0


TERMS: dict[str, LossTerm] = {}
"""The registered loss terms by name, in the order the objective computes and logs them.
``loss = sum_k weight_k * term_k``: a reward has a negative weight. Add one with
[`register_term`][reachopt.training.losses.register_term]."""

_RESERVED = frozenset({"weights", "spec", "options", "reference_volume", "initial_set"})


def register_term(term: LossTerm) -> LossTerm:
    """Add ``term`` to [`TERMS`][reachopt.training.losses.TERMS] (computed and logged after those already there).

    Raises:
        ConfigError: the name is taken or not an identifier, or an option is reserved or has another default than
            the same option of a registered term.
    """
    if not term.name.isidentifier() or term.name in TERMS:
        raise ConfigError(f"loss term name {term.name!r} is {'taken' if term.name in TERMS else 'not an identifier'}")
    for key, default in term.options.items():
        if key in _RESERVED or hasattr(Objective, key):
            raise ConfigError(f"loss option {key!r} of term {term.name!r} is a reserved name")
        for other in TERMS.values():
            if key in other.options and other.options[key] != default:
                raise ConfigError(f"loss option {key!r} of term {term.name!r} defaults to {default!r}, but term "
                                  f"{other.name!r} gives it the default {other.options[key]!r}")
    TERMS[term.name] = term
    return term


def unregister_term(name: str) -> LossTerm:
    """Remove a registered term and return it (for a plug-in or a test that adds one for a while)."""
    if name not in TERMS:
        raise unknown_name("loss term", name, TERMS, UnknownLossTermError)
    return TERMS.pop(name)


def _options() -> dict[str, Any]:
    """Every registered loss option with its default."""
    return {k: v for t in TERMS.values() for k, v in t.options.items()}


def check_loss_config(config: Mapping[str, Any]) -> None:
    """Check a loss config's keys: ``weights`` (term name -> number) and the options of the registered terms.

    Raises:
        UnknownLossTermError: a key or a weighted term that no registered term has (the closest ones named).
        ConfigError: not a dict, or a weight that is not a number.
    """
    if not isinstance(config, Mapping):
        raise ConfigError(f"a loss config is a dict of 'weights' and options, got {type(config).__name__}")
    options, weights = _options(), config.get("weights", {})
    for key, value in config.items():
        if key != "weights" and key not in options:
            raise unknown_name("loss option", key, ["weights", *options], UnknownLossTermError)
        if isinstance(options.get(key), float) and not _is_number(value):
            raise ConfigError(f"loss option {key!r} must be a number, got {value!r}")
    if not isinstance(weights, Mapping):
        raise ConfigError(f"loss 'weights' is a dict of term name -> weight, got {type(weights).__name__}")
    for name, weight in weights.items():
        if name not in TERMS:
            raise unknown_name("loss term", name, TERMS, UnknownLossTermError)
        if not _is_number(weight):
            raise ConfigError(f"the weight of loss term {name!r} must be a number, got {weight!r}")


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def terms_table() -> str:
    """The Markdown table of the registered terms (``docs/concepts/method.md`` holds it; a test keeps it current)."""
    rows = ["| term | value on the boxes, summed over the steps | options (default) | purpose |", "|---|---|---|---|"]
    for t in TERMS.values():
        options = ", ".join(f"`{k}` (`{v!r}`)" for k, v in t.options.items()) or "–"
        weight = f" (weight {t.weight:g} unless set)" if t.weight else ""
        rows.append(f"| {t.name}{weight} | {t.formula} | {options} | {t.doc}{' (needs the loop)' * t.loop} |")
    return "\n".join(rows) + "\n"


class Objective:
    """The weighted sum of the registered loss terms for one spec.

    Args:
        weights: term name -> weight ([`TERMS`][reachopt.training.losses.TERMS]); a term it does not name has its
            default weight (``0``: off). A reward (the goal overlap) has a negative weight.
        spec: the spec whose goal, obstacles and ``t_inv`` the terms use.
        reference_volume: vol(X_0) over ``vol_dims`` for the normalised volume modes (default: from
            ``initial_set``).
        initial_set: ``X_0`` (float64), for the reference volume.
        **options: the terms' loss options (``vol_dims``, ``t_inv``, ...; the table in the docs' method page lists
            them with their defaults). They read and write as attributes too (``objective.t_inv = 2``).
    """

    def __init__(self, weights: Mapping[str, float], spec: ReachAvoid | Invariance,
                 reference_volume: float | None = None, initial_set: Any = None, **options: Any) -> None:
        check_loss_config({"weights": weights, **options})
        self.options = {**_options(), **options}
        self.weights = {**{t.name: t.weight for t in TERMS.values() if t.weight}, **weights}
        self.spec, self.reference_volume, self.initial_set = spec, reference_volume, initial_set
        self._checked = False

    def __getattr__(self, name: str) -> Any:
        options = self.__dict__.get("options", {})
        if name in options:
            return options[name]
        raise AttributeError(f"'Objective' object has no attribute {name!r}")

    def __setattr__(self, name: str, value: Any) -> None:
        if name in self.__dict__.get("options", {}):
            self.options[name], self._checked = value, False
        else:
            super().__setattr__(name, value)

    def _active(self) -> list[LossTerm]:
        return [t for t in TERMS.values() if self.weights.get(t.name)]

    def _check(self) -> None:
        lacking: dict[str, list[str]] = {}
        for term in self._active():
            need = term.needs(self) if term.needs is not None else None
            if need:
                lacking.setdefault(need, []).append(term.name)
        if lacking:
            raise ConfigError("; ".join(f"loss term(s) {names} {need}" for need, names in lacking.items()))
        self._checked = True

    def terms(self, lower: torch.Tensor, upper: torch.Tensor, loop: Any = None) -> dict[str, torch.Tensor]:
        """Every weighted term's unweighted value on the tube ``[T+1, n]`` (most on rows ``1..T``), in
        registry order. Terms with ``loop=True`` (rest, cert) also need the closed ``loop``."""
        if not self._checked:
            self._check()
        tube, out = TermInput(lower, upper, self, loop), {}
        for term in self._active():
            if term.loop and loop is None:
                raise ConfigError(f"the {term.name} term needs the closed loop: call objective(lower, upper, "
                                  "loop=loop)")
            out[term.name] = term.compute(tube)
        return out

    def __call__(self, lower: torch.Tensor, upper: torch.Tensor,
                 loop: Any = None) -> tuple[torch.Tensor, dict[str, float]]:
        """``(loss, {term: value})`` with ``loss = sum_k weight_k * term_k`` (``loop``: for the rest term)."""
        terms = self.terms(lower, upper, loop)
        loss = sum((float(self.weights[k]) * v for k, v in terms.items()), lower.sum() * 0)
        return loss, {k: float(v.detach()) for k, v in terms.items()}

    @classmethod
    def from_config(cls, config: Mapping[str, Any], spec: ReachAvoid | Invariance,
                    reference_volume: float | None = None, initial_set: Any = None) -> Objective:
        """Build from a loss config (``weights`` and any options; an unknown key is an error naming the closest)
        and check that every weighted term can be computed for ``spec``."""
        check_loss_config(config)
        options = {k: v for k, v in config.items() if k != "weights"}
        obj = cls(dict(config.get("weights", {})), spec, reference_volume, initial_set, **options)
        obj._check()
        return obj


def _t_inv(objective: Objective) -> int | None:
    """The first step of the late terms: the ``t_inv`` option, else the spec's."""
    t = objective.options.get("t_inv")
    return t if t is not None else getattr(objective.spec, "t_inv", None)


def _needing(ok: Callable[[Objective], bool], what: str) -> Callable[[Objective], str | None]:
    return lambda objective: None if ok(objective) else what


def _need_balls(objective: Objective) -> str | None:
    boxes = [o for o in objective.spec.obstacles if not o.is_ball]
    return (f"need ball obstacles (the box point nearest the ball centre); these obstacles are boxes: {boxes}"
            if boxes else None)


_NEED_GOAL = _needing(lambda o: o.spec.goal is not None, "need a goal but the spec has none")
_NEED_T_INV = _needing(lambda o: _t_inv(o) is not None, "need t_inv (from an Invariance spec or the objective)")


def _vol(tube: TermInput) -> torch.Tensor:
    dims, ref, x0 = tube.option("vol_dims"), tube.objective.reference_volume, tube.objective.initial_set
    if ref is None and x0 is not None:
        ref = float(x0.volume(dims))
    return volume(*tube.steps, dims, ref, tube.option("vol_mode"))


def _rest(tube: TermInput) -> torch.Tensor:
    from ..certify.rest import deadzone_input_bounds

    res = deadzone_input_bounds(tube.loop, *tube.late)
    if isinstance(res, str):
        raise ConfigError(f"the rest term needs a policy that can rest: {res}")
    (z_lo, z_up), widths = res
    return rest(z_lo, z_up, widths, tube.option("rest_margin"))


def _cert(tube: TermInput) -> torch.Tensor:
    """The invariance check of
    [`reachopt.certify.check_invariant_boxes`][reachopt.certify.invariant.check_invariant_boxes] on ``R_T``, relaxed
    into a loss."""
    from ..certify.rest import deadzone_input_bounds, tighten_by_step_signs
    from ..certify.rules import CERT_ABS_PAD
    from ..engine.registry import get_verifier
    from ..sets import Box

    loop, lower, upper = tube.loop, tube.lower[-1], tube.upper[-1]
    n = lower.shape[-1]
    pad = tube.option("cert_pad") * (upper - lower) / 2 + CERT_ABS_PAD  # a candidate of find_invariant_set
    s_lo, s_up = lower - pad, upper + pad
    parts = tube.option("cert_partition")
    if parts is None:
        dims = set(loop.system.positional_dims)
        parts = [4 if i in dims else 1 for i in range(n)]
    cells = Box(s_lo, s_up, validate=False).split(tuple(parts))
    image = get_verifier("crown").stepper(loop, lower.dtype, lower.device)(cells).box
    i_lo, i_up = image.lower, image.upper
    res = deadzone_input_bounds(loop, cells.lower, cells.upper)
    costs = None
    if not isinstance(res, str):
        (z_lo, z_up), widths = res
        i_lo, i_up = tighten_by_step_signs(loop, cells.lower, cells.upper, i_lo, i_up, z_lo, z_up, widths)
        m = (widths - torch.maximum(z_up, -z_lo)) / widths.clamp(min=1e-12)  # [P, m], >= 0: at rest
        need = torch.clamp(tube.option("rest_margin") - m, min=0)
        every = need.amax(-1)  # every control at rest: all coordinates frozen
        channels = loop.system.rest_channels()
        cols = []
        for i in range(n):
            col = every
            for j, coords in channels.items():
                if i in coords:
                    col = torch.minimum(col, need[:, j])
            cols.append(col)
        costs = torch.stack(cols, -1)
    return invariance_violation(cells.lower, cells.upper, i_lo, i_up, s_lo, s_up, costs)


_NEAREST = "`n` the box point nearest the obstacle centre `o`"
for _term in (
    LossTerm("goal", lambda b: goal_distance(*b.steps, b.spec.goal.center, b.spec.goal.dims),
             "`|| (ub + lb) / 2 - x_g ||_2` over the goal's dims", "box centres move to the goal", needs=_NEED_GOAL),
    LossTerm("goal_overlap", lambda b: overlap(*b.steps, b.spec.goal),
             "`prod_i max(min(ub_i, c_i + r_i) - max(lb_i, c_i - r_i), 0)` with the goal's box `c +- r` (a ball: its "
             "bounding box)", "a reward (negative weight): boxes inside the goal", needs=_NEED_GOAL),
    LossTerm("obstacle_overlap", lambda b: b.obstacle_sum(lambda o: overlap(*b.steps, o)),
             "the same overlap with each obstacle, summed", "a penalty: boxes off the obstacles"),
    LossTerm("vol", _vol, "`prod_i (ub_i - lb_i)` over `vol_dims` (`None`: all); `vol_mode` `'normalized'` divides "
             "by `vol(X_0)`, `'bias'` takes `|vol - vol(X_0)| / vol(X_0)`", "keep the boxes tight",
             {"vol_dims": None, "vol_mode": "raw"}),
    LossTerm("inv", lambda b: invariance(*b.late), "`||ub_{t+1} - ub_t||_2 + ||lb_{t+1} - lb_t||_2` for "
             "`t >= t_inv` (`None`: the spec's)", "boxes stop moving: invariance", {"t_inv": None}, _NEED_T_INV),
    LossTerm("vel", lambda b: velocity(*b.steps, b.option("vel_dims")), "`|ub_v| + |lb_v|` over `vel_dims`",
             "bounded velocities (quadrotor)", {"vel_dims": ()},
             _needing(lambda o: bool(o.options["vel_dims"]), "need vel_dims (the velocity coordinates)")),
    LossTerm("obs_entry", lambda b: b.obstacle_sum(
        lambda o: obstacle_entry(*b.steps, o.center, o.shape.radius, o.dims)),
             f"`max(r - ||n - o||, 0)^2` per ball obstacle, {_NEAREST}", "stay out of ball obstacles",
             needs=_need_balls),
    LossTerm("obs_prox", lambda b: b.obstacle_sum(
        lambda o: obstacle_proximity(*b.steps, o.center, o.shape.radius, o.dims, b.option("prox_margin"))),
             f"`max(r + m - ||n - o||, 0)^2` per ball obstacle, margin `m` = `prox_margin`, {_NEAREST}",
             "keep a distance from them", {"prox_margin": 1.0}, _need_balls),
    LossTerm("rest", _rest, "`sum_i max(max(ub(z_i), -lb(z_i)) - (1 - m) w_i, 0) / w_i` for `t >= t_inv`, `z` the "
             "input of the policy's dead zone of widths `w` (CROWN bounds on `R_t`), `m` = `rest_margin`",
             "(ours) the policy provably outputs 0 on the late boxes: the robot comes to rest",
             {"t_inv": None, "rest_margin": 0.1}, _NEED_T_INV, loop=True),
    LossTerm("cert", _cert, "on the `cert_partition` cells of `R_T` enlarged by `cert_pad` into a candidate `S`: per "
             "cell and coordinate, the smaller of the one-step CROWN image's overshoot of `S` (in units of `S`'s "
             "width) and the rest cost of freezing that coordinate", "(ours) the invariance check itself, as a "
             "hinge loss", {"rest_margin": 0.1, "cert_partition": None, "cert_pad": 0.1}, loop=True),
):
    register_term(_term)

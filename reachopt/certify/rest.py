"""Proving that a policy holds the system at rest on a box (the rest rule of invariance certificates).

When a controller ends in a [`Deadzone`][reachopt.policies.layers.Deadzone] of widths ``w`` and the system has a
rest input ``u_r = 0`` (``step(x, 0) == x``, see
[`reachopt.systems.System.rest_input`][reachopt.systems.base.System.rest_input]), then on
any box where the dead zone's input ``z`` provably satisfies ``|z_i| <= w_i - tolerance`` the policy
outputs exactly 0 and every state is a fixed point: the closed loop maps that box onto itself. The
bound on ``z`` is CROWN over the controller's layers before the dead zone, in the box's dtype.

Per control channel the same holds for the coordinates that channel alone moves
([`reachopt.systems.System.rest_channels`][reachopt.systems.base.System.rest_channels]): for the unicycle ``v = 0``
freezes the position and
``omega = 0`` the heading.

This matters for systems such as the unicycle, where no box is forward invariant *with a margin*: at
two corners of any box (for headings in an open quadrant) both driving directions leave the box, so
``v`` must be exactly 0 there, and the true image of the box touches its boundary. A containment check
with a tolerance then fails for every policy; the rest rule moves the margin to ``z`` instead.
"""

from __future__ import annotations

import torch
from torch import nn

from ..policies.layers import Clamp, Deadzone

__all__ = ["deadzone_input_bounds", "frozen_coordinates", "rest_margins", "rest_split", "tighten_by_step_signs"]


def _keeps_zero(module: nn.Module) -> bool:
    if isinstance(module, nn.Identity):
        return True
    if isinstance(module, Clamp):
        return bool((module.lower <= 0).all() and (module.upper >= 0).all())
    if isinstance(module, nn.Hardtanh):
        return module.min_val <= 0 <= module.max_val
    return False


def rest_split(loop) -> tuple[nn.Module | None, torch.Tensor] | str:
    """``(body, widths)`` when the rest rule applies to ``loop``, else a sentence saying why not.

    ``body`` is the controller before its last dead zone (``None`` when the dead zone comes first);
    everything after the dead zone must map 0 to 0 (clamps whose limits contain 0).
    """
    rest = loop.system.rest_input()
    if rest is None:
        return f"{type(loop.system).__name__} declares no rest input (a control that leaves every state unchanged)"
    if any(r != 0.0 for r in rest):
        return f"the rest input {rest} is not 0, which is what a dead zone outputs"
    ctrl = loop.controller
    if not isinstance(ctrl, nn.Sequential):
        return "the controller is not an nn.Sequential ending in a Deadzone"
    layers = list(ctrl)
    idx = [i for i, m in enumerate(layers) if isinstance(m, Deadzone)]
    if not idx:
        return "the controller has no Deadzone layer, so it never outputs exactly 0 on a region"
    last = idx[-1]
    tail = layers[last + 1 :]
    if not all(_keeps_zero(m) for m in tail):
        return "a layer after the controller's Deadzone does not map 0 to 0"
    widths = layers[last].width
    if widths.numel() not in (1, loop.system.control_dim):
        return f"the Deadzone has {widths.numel()} widths for {loop.system.control_dim} controls"
    body = nn.Sequential(*layers[:last]) if last > 0 else None
    return body, widths


def deadzone_input_bounds(loop, lower: torch.Tensor, upper: torch.Tensor
                          ) -> tuple[tuple[torch.Tensor, torch.Tensor], torch.Tensor] | str:
    """CROWN bounds ``(z_lo, z_up)`` ``[B, m]`` of the dead zone's input over boxes ``[B, n]``, and the widths.

    Differentiable in the policy parameters (the rest loss term uses it). The captured graph of the
    layers before the dead zone is kept on the loop (recaptured after
    [`ClosedLoop.recapture`][reachopt.graph.closed_loop.ClosedLoop.recapture]).
    Returns the reason as a string when the rest rule does not apply (see
    [`rest_split`][reachopt.certify.rest.rest_split]).
    """
    from ..bounds.crown import crown_bounds
    from ..graph.capture import capture

    split = rest_split(loop)
    if isinstance(split, str):
        return split
    body, widths = split
    lower, upper = lower.reshape(-1, lower.shape[-1]), upper.reshape(-1, upper.shape[-1])
    if body is None:
        return (lower, upper), widths.to(lower)
    cache = loop.graph.cache
    if cache.get("deadzone_body") is None:
        cache["deadzone_body"] = capture(body, loop.state_dim)
    graph = cache["deadzone_body"].materialize(lower.dtype, lower.device)
    return crown_bounds(graph, lower, upper), widths.to(lower)


def rest_margins(loop, lower: torch.Tensor, upper: torch.Tensor, per_control: bool = False) -> torch.Tensor | str:
    """Per box ``[B]`` (``[B, m]`` with ``per_control``): ``w_i - max |z_i|`` with ``z`` bounded by CROWN.

    A box with margin ``>= tolerance`` is provably at rest (the policy outputs exactly 0 on it); per
    control, that channel is. Returns the reason as a string when the rule does not apply (see
    [`rest_split`][reachopt.certify.rest.rest_split]).
    """
    with torch.no_grad():
        res = deadzone_input_bounds(loop, lower, upper)
    if isinstance(res, str):
        return res
    (z_lo, z_up), widths = res
    margins = widths - torch.maximum(z_up, -z_lo)
    return margins if per_control else margins.amin(-1)


def tighten_by_step_signs(loop, cell_lower: torch.Tensor, cell_upper: torch.Tensor, image_lower: torch.Tensor,
                          image_upper: torch.Tensor, z_lower: torch.Tensor, z_upper: torch.Tensor,
                          widths: torch.Tensor, tolerance: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Image bounds of cells ``[K, n]`` tightened by the proven direction of motion.

    A dead zone's output is ``>= 0`` where its input is ``>= -w`` (and ``<= 0`` where it is ``<= w``);
    given those control signs, [`System.step_signs`][reachopt.systems.base.System.step_signs] says which coordinates
    only grow (then the
    image's lower side is the cell's own lower face, exactly) or only shrink. ``tolerance`` is the margin
    required on ``z``. Returns the image bounds unchanged where the system declares nothing.
    """
    nonneg = (z_lower >= -widths + tolerance).detach()
    nonpos = (z_upper <= widths - tolerance).detach()
    signs = nonneg.long() - (nonpos & ~nonneg).long()
    moves = loop.system.step_signs(cell_lower.detach(), cell_upper.detach(), signs)
    if moves is None:
        return image_lower, image_upper
    return (torch.where(moves > 0, torch.maximum(image_lower, cell_lower), image_lower),
            torch.where(moves < 0, torch.minimum(image_upper, cell_upper), image_upper))


def frozen_coordinates(loop, controls_at_rest: torch.Tensor) -> torch.Tensor:
    """``[B, n]`` bool: the state coordinates that provably stay unchanged, given ``[B, m]`` controls at rest.

    All coordinates when every control is at rest ([`System.rest_input`][reachopt.systems.base.System.rest_input]), plus
    those of
    [`System.rest_channels`][reachopt.systems.base.System.rest_channels] for each control at rest.
    """
    n = loop.state_dim
    frozen = controls_at_rest.all(-1, keepdim=True).expand(-1, n).clone()
    for j, coords in loop.system.rest_channels().items():
        for i in coords:
            frozen[:, i] |= controls_at_rest[:, j]
    return frozen

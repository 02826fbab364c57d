"""Output layers of controllers: a clamp (control limits) and a dead zone (exact rest on a region)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

__all__ = ["Clamp", "Deadzone"]


class Clamp(nn.Module):
    """Clamp each output to ``[lower_i, upper_i]`` (control limits)."""

    def __init__(self, lower: Sequence[float] | float, upper: Sequence[float] | float) -> None:
        super().__init__()
        lo = torch.as_tensor(lower, dtype=torch.get_default_dtype()).reshape(-1)
        up = torch.as_tensor(upper, dtype=torch.get_default_dtype()).reshape(-1)
        if lo.shape != up.shape and lo.numel() != 1 and up.numel() != 1:
            raise ValueError(f"clamp limits have different sizes: {lo.numel()} vs {up.numel()}")
        if bool((lo > up).any()):
            raise ValueError(f"clamp needs lower <= upper, got {lo.tolist()} > {up.tolist()}")
        self.register_buffer("lower", lo)
        self.register_buffer("upper", up)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Clamped input."""
        return torch.clamp(x, self.lower, self.upper)


class Deadzone(nn.Module):
    """Dead zone (soft threshold) per output: ``z - clamp(z, -w, w)``, exactly 0 where ``|z| <= w``.

    Written with one clamp rather than as ``relu(z - w) - relu(-z - w)``: CROWN relaxes the clamp as one
    nonlinearity, which on the trained unicycle loop keeps the 40-step tube about 4x tighter than two
    independently relaxed ReLUs.

    A policy ending in a dead zone can output exactly zero on a whole region, which lets a verifier prove
    that states there stay put (see
    [`reachopt.certify.find_invariant_set`][reachopt.certify.invariant.find_invariant_set]); without one, no box can be
    proven invariant for the unicycle (``docs/concepts/invariance.md`` gives the argument).
    """

    def __init__(self, width: Sequence[float] | float) -> None:
        super().__init__()
        w = torch.as_tensor(width, dtype=torch.get_default_dtype()).reshape(-1)
        if not bool(torch.isfinite(w).all()) or bool((w < 0).any()):
            raise ValueError(f"dead-zone widths must be finite and >= 0, got {w.tolist()}")
        self.register_buffer("width", w)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """Soft-thresholded input."""
        return z - torch.clamp(z, -self.width, self.width)

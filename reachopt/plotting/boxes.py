"""Plots of reachable boxes over sampled trajectories (matplotlib imported lazily)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch

from ..sets import Ball, Box

__all__ = ["plot_boxes"]


def plot_boxes(
    boxes: Sequence[Box],
    trajectories: torch.Tensor | None = None,
    dims: tuple[int, int] = (0, 1),
    regions: Sequence[tuple[Box | Ball, str]] = (),
    ax=None,
    title: str | None = None,
    path: str | Path | None = None,
):
    """Draw boxes ``R_t`` projected on ``dims`` over trajectories ``[T+1, N, n]``.

    ``regions`` are ``(set, color)`` pairs (goal, obstacles). Saves to ``path`` when given (a figure made here for
    a file is closed after saving); returns the matplotlib axes.
    """
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle

    own = ax is None
    if own:
        _, ax = plt.subplots(figsize=(6, 5))
    i, j = dims
    if trajectories is not None:
        tr = trajectories.detach().cpu()
        ax.plot(tr[:, :, i].numpy(), tr[:, :, j].numpy(), color="0.6", lw=0.3, alpha=0.4, zorder=1)
        ax.scatter(tr[-1, :, i].numpy(), tr[-1, :, j].numpy(), s=1, color="0.3", zorder=2)
    for t, box in enumerate(boxes):
        lo, up = box.lower.detach().cpu(), box.upper.detach().cpu()
        color = "tab:blue" if t else "tab:green"
        ax.add_patch(Rectangle((lo[i].item(), lo[j].item()), (up[i] - lo[i]).item(), (up[j] - lo[j]).item(),
                               fill=False, edgecolor=color, lw=0.8, zorder=3))
    for region, color in regions:
        if isinstance(region, Ball):
            c = region.center
            ax.add_patch(Circle((c[0].item(), c[1].item()), region.radius, color=color, alpha=0.4))
        else:
            lo, up = region.lower.detach().cpu(), region.upper.detach().cpu()
            ax.add_patch(Rectangle((lo[i].item(), lo[j].item()), (up[i] - lo[i]).item(), (up[j] - lo[j]).item(),
                                   color=color, alpha=0.4))
    ax.autoscale_view()
    ax.set_xlabel(f"x[{i}]")
    ax.set_ylabel(f"x[{j}]")
    if title:
        ax.set_title(title)
    if path is not None:
        ax.figure.savefig(path, dpi=120, bbox_inches="tight")
        if own:
            plt.close(ax.figure)
    return ax

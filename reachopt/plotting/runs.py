"""Paper-style figures of a run: xy boxes over sampled trajectories with goal and obstacles, a 3D view
for the quadrotor, and loss curves (matplotlib imported lazily)."""

from __future__ import annotations

from pathlib import Path

import torch

from ..engine.tube import reach
from ..reach.tube import simulate
from ..specs import Region
from ..training.runs import LOSS_PLOT, REACH_PLOT, Run, load_run

__all__ = ["plot_loss", "plot_reach", "plot_run"]


def _plt():
    import matplotlib.pyplot as plt

    return plt


def _draw_region_2d(ax, region: Region, dims, color: str) -> None:
    from matplotlib.patches import Circle, Rectangle

    if not set(dims) <= set(region.dims):
        return
    i, j = (region.dims.index(d) for d in dims)
    c, r = region.center, region.half_widths
    if region.is_ball:
        ax.add_patch(Circle((float(c[i]), float(c[j])), region.shape.radius, color=color, alpha=0.35, zorder=0))
    else:
        ax.add_patch(Rectangle((float(c[i] - r[i]), float(c[j] - r[j])), float(2 * r[i]), float(2 * r[j]),
                               color=color, alpha=0.35, zorder=0))


def plot_reach(run: Run, path: str | Path | None = None, samples: int = 300, boxes=None):
    """Boxes ``R_t`` (float64 CROWN, or ``boxes``) over sampled trajectories, goal green, obstacles red.

    A certified invariant box from the run's certificate is drawn in orange.
    """
    plt = _plt()
    if boxes is None:
        with torch.no_grad():
            boxes = list(reach(run.loop, run.initial_set, run.horizon, "crown",
                               partition=run.experiment.train.partition))
    traj = simulate(run.loop, run.initial_set, run.horizon, samples, generator=torch.Generator().manual_seed(1))
    dims = list(run.loop.system.positional_dims)
    spec = run.spec
    if len(dims) >= 3:
        return _plot_3d(plt, run, boxes, traj, dims[:3], path)
    from matplotlib.patches import Rectangle

    fig, ax = plt.subplots(figsize=(6, 5))
    i, j = (dims[0], dims[1]) if len(dims) > 1 else (dims[0], 1)
    ax.plot(traj[:, :, i].numpy(), traj[:, :, j].numpy(), color="0.6", lw=0.3, alpha=0.5, zorder=1)
    for t, b in enumerate(boxes):
        lo, up = b.lower.detach(), b.upper.detach()
        ax.add_patch(Rectangle((float(lo[i]), float(lo[j])), float(up[i] - lo[i]), float(up[j] - lo[j]), fill=False,
                               edgecolor="tab:green" if t == 0 else "tab:blue", lw=0.8, zorder=3))
    if spec.goal is not None:
        _draw_region_2d(ax, spec.goal, (i, j), "tab:green")
    for o in spec.obstacles:
        _draw_region_2d(ax, o, (i, j), "tab:red")
    cert = run.certificate() or {}
    inv = cert.get("invariant_set") if cert.get("verified") else None
    if inv:
        lo, up = inv["lower"], inv["upper"]
        ax.add_patch(Rectangle((lo[i], lo[j]), up[i] - lo[i], up[j] - lo[j], color="tab:orange", alpha=0.35, zorder=0,
                               label=f"certified invariant box (entered at t = {inv['t']})"))
        ax.legend(loc="best", fontsize=8)
    names = run.loop.system.state_names
    ax.set_xlabel(names[i] if names else f"x[{i}]")
    ax.set_ylabel(names[j] if names else f"x[{j}]")
    ax.set_title(f"{run.experiment.name}: CROWN boxes R_0..R_{run.horizon}")
    ax.autoscale_view()
    ax.set_aspect("equal", adjustable="datalim")
    if path is not None:
        _save_figure(fig, path)
        plt.close(fig)
    return fig


def _box_edges(lo, up):
    import itertools

    corners = list(itertools.product(*zip(lo, up, strict=True)))
    for a, b in itertools.combinations(corners, 2):
        if sum(x != y for x, y in zip(a, b, strict=True)) == 1:
            yield a, b


def _plot_3d(plt, run, boxes, traj, dims, path):
    import numpy as np

    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    tr = traj[:, :, dims].numpy()
    for k in range(0, tr.shape[1], max(1, tr.shape[1] // 60)):
        ax.plot(tr[:, k, 0], tr[:, k, 1], tr[:, k, 2], color="0.6", lw=0.4, alpha=0.6)
    for t, b in enumerate(boxes):
        lo, up = b.lower.detach()[dims].tolist(), b.upper.detach()[dims].tolist()
        for a, c in _box_edges(lo, up):
            ax.plot(*zip(a, c, strict=True), color="tab:green" if t == 0 else "tab:blue", lw=0.5)
    u, v = np.mgrid[0 : 2 * np.pi : 16j, 0 : np.pi : 8j]
    for region, color in [*((o, "tab:red") for o in run.spec.obstacles),
                          *(((run.spec.goal, "tab:green"),) if run.spec.goal is not None else ())]:
        c = region.center.numpy()
        r = region.half_widths.numpy()
        ax.plot_surface(c[0] + r[0] * np.cos(u) * np.sin(v), c[1] + r[1] * np.sin(u) * np.sin(v),
                        c[2] + r[2] * np.cos(v), color=color, alpha=0.3)
    ax.set_title(f"{run.experiment.name}: CROWN boxes")
    if path is not None:
        _save_figure(fig, path)
        plt.close(fig)
    return fig


def plot_loss(run: Run, path: str | Path | None = None):
    """Total loss and each term per epoch (log scale where positive)."""
    plt = _plt()
    rows = run.metrics()
    fig, ax = plt.subplots(figsize=(6, 4))
    if rows:
        epochs = [r["epoch"] for r in rows]
        ax.plot(epochs, [r["loss"] for r in rows], color="k", lw=1.2, label="loss")
        for term in rows[-1]["terms"]:
            ax.plot(epochs, [r["terms"].get(term, float("nan")) for r in rows], lw=0.8, label=term)
        ax.legend(fontsize=7)
    ax.set_xlabel("epoch")
    ax.set_title(f"{run.experiment.name}: loss and terms (unweighted)")
    if path is not None:
        _save_figure(fig, path)
        plt.close(fig)
    return fig


def plot_run(run: Run | str | Path) -> list[Path]:
    """Write ``reach.png`` and ``loss.png`` into the run directory; returns their paths."""
    run = run if isinstance(run, Run) else load_run(run)
    reach_path, loss_path = run.path / REACH_PLOT, run.path / LOSS_PLOT
    cert = run.certificate()
    boxes = None
    if cert is not None and cert.get("verifier") == "crown":
        from ..sets import Box

        boxes = [Box(lo, up, dtype=torch.float64) for lo, up in cert["boxes"]]
    plot_reach(run, reach_path, boxes=boxes)
    plot_loss(run, loss_path)
    return [reach_path, loss_path]


def _save_figure(fig, path) -> None:
    """Write a figure atomically (a full disk leaves the previous figure and names the file)."""
    from ..training.files import atomic_write

    fmt = Path(path).suffix.lstrip(".").lower() or "png"
    atomic_write(path, lambda fh: fig.savefig(fh, format=fmt, dpi=120, bbox_inches="tight"))

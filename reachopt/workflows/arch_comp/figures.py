"""Figures of an outcome: reachable boxes and enclosures over simulated trajectories, in the instance's projections.

Each projection is a pair of axis expressions (``"t"`` is time). Sets are drawn by interval evaluation of the axis
expressions over each box (sound projections), trajectories by evaluating them at points. Sample-time boxes are
outlined, between-sample enclosures shaded; the property's boxes are drawn where both axes are coordinates of
them (green: inside, red: avoid); a counterexample is the red trajectory. matplotlib is imported inside the
function, and no backend is chosen here.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ...specs.expressions import parse_expression
from .falsify import screen_starts
from .runner import Outcome

__all__ = ["plot_outcome"]

_COLORS = {"verified": "tab:blue", "falsified": "tab:red", "unknown": "tab:gray"}


def _axis(text: str, n: int):
    return None if text == "t" else parse_expression(text, n)


def _trajectories(outcome: Outcome, count: int) -> tuple[np.ndarray, np.ndarray]:
    """``(times [T], states [T, N, n])`` of ``count`` simulated starts (corners and samples), time-sorted."""
    inst = outcome.instance
    x0 = screen_starts(inst, count, seed=7)[: count + 1]
    with torch.no_grad():
        sim = inst.simulate(x0)
    times = torch.cat([torch.arange(sim.samples.shape[0], dtype=torch.float64) * inst.period, sim.dense_times])
    states = torch.cat([sim.samples, sim.dense])
    order = torch.argsort(times)
    return times[order].numpy(), states[order].numpy()


def _values(axis, times: np.ndarray, states: np.ndarray) -> np.ndarray:
    if axis is None:
        return np.broadcast_to(times[:, None], states.shape[:2])
    return axis.points(torch.as_tensor(states)).numpy()


def _spans(kind: str, k: int, pieces: int, period: float) -> np.ndarray:
    """Time spans ``[P, 2]`` of the pieces of a set: a sample time, or the substeps that split period ``k``."""
    if kind != "enc":
        return np.full((pieces, 2), k * period)
    edges = k * period + period * np.arange(pieces + 1) / pieces
    return np.stack([edges[:-1], edges[1:]], -1)


def _draw_sets(ax, outcome: Outcome, xa, ya, period: float) -> None:
    """Every cell's boxes and enclosures, as three collections built from arrays (millions of boxes draw in
    seconds)."""
    from matplotlib.collections import LineCollection, PolyCollection

    ver = outcome.verification
    if ver is None:
        return
    spans: dict[str, list[np.ndarray]] = {"box": [], "enc": []}
    for _, tube, _ in ver.cells:
        if tube is None:
            continue
        layers = [("box", k, lo, hi) for k, (lo, hi) in enumerate(tube.boxes)]
        layers += [("enc", k, lo, hi) for k, (lo, hi) in enumerate(tube.enclosures or [])]
        for kind, k, lo, hi in layers:
            t = _spans(kind, k, lo.shape[0], period)
            xs = t if xa is None else np.stack(xa.interval(lo, hi), -1)
            ys = t if ya is None else np.stack(ya.interval(lo, hi), -1)
            spans[kind].append(np.concatenate([np.asarray(xs, dtype=float), np.asarray(ys, dtype=float)], -1))
    boxes = np.concatenate(spans["box"]) if spans["box"] else np.zeros((0, 4))
    encs = np.concatenate(spans["enc"]) if spans["enc"] else np.zeros((0, 4))
    boxes, encs = boxes[np.isfinite(boxes).all(1)], encs[np.isfinite(encs).all(1)]
    flat = (boxes[:, 0] == boxes[:, 1]) | (boxes[:, 2] == boxes[:, 3])  # a sample-time box on a time axis: a segment
    if len(encs):
        ax.add_collection(PolyCollection(_corners(encs), zorder=2, facecolors="tab:blue", edgecolors="none",
                                         alpha=0.25))
    if (~flat).any():
        ax.add_collection(PolyCollection(_corners(boxes[~flat]), zorder=2, facecolors="none",
                                         edgecolors="tab:blue", linewidths=0.6, alpha=0.9))
    if flat.any():
        seg = boxes[flat]
        ax.add_collection(LineCollection(np.stack([seg[:, [0, 2]], seg[:, [1, 3]]], 1), colors="tab:blue",
                                         linewidths=2.0, zorder=4, capstyle="butt"))
    ax.autoscale_view()


def _corners(b: np.ndarray) -> np.ndarray:
    """``[N, 4]`` spans ``(x0, x1, y0, y1)`` as rectangles' vertices ``[N, 4, 2]``."""
    return np.stack([b[:, [0, 2]], b[:, [1, 2]], b[:, [1, 3]], b[:, [0, 3]]], 1)


def _draw_regions(ax, outcome: Outcome, x_text: str, y_text: str) -> None:
    from matplotlib.patches import Rectangle

    inst = outcome.instance
    for clause in inst.prop.clauses:
        if clause.kind == "constraint":
            continue
        spans = {f"x{d + 1}": (lo, up) for d, lo, up in zip(clause.dims, clause.lower, clause.upper, strict=True)}
        t_span = (inst.horizon, inst.horizon) if clause.window is None else (
            clause.window[0], min(clause.window[1], inst.horizon))
        spans["t"] = t_span
        if x_text in spans and y_text in spans and not (x_text == y_text == "t"):
            (x0, x1), (y0, y1) = spans[x_text], spans[y_text]
            color = "tab:green" if clause.kind == "inside" else "tab:red"
            width = max(x1 - x0, 0.01 * max(inst.horizon, 1e-9)) if x_text == "t" else x1 - x0
            ax.add_patch(Rectangle((x0, y0), width, y1 - y0, color=color, alpha=0.2, zorder=0))


def _label(text: str, names: tuple[str, ...]) -> str:
    if text.startswith("x") and text[1:].isdigit() and int(text[1:]) <= len(names):
        name = names[int(text[1:]) - 1]
        return text if name == text else f"{text} ({name})"
    return text


def plot_outcome(outcome: Outcome, path: str | Path | None = None, trajectories: int = 40):
    """One panel per projection of the instance; saved to ``path`` when given (then closed). Returns the figure."""
    import matplotlib.pyplot as plt

    inst = outcome.instance
    n = inst.initial.dim
    projections = inst.plot
    fig, axes = plt.subplots(1, len(projections), figsize=(4.6 * len(projections), 3.8), squeeze=False)
    times, states = _trajectories(outcome, trajectories)
    cex = outcome.counterexample if outcome.verdict == "falsified" else None
    for ax, (x_text, y_text) in zip(axes[0], projections, strict=True):
        xa, ya = _axis(x_text, n), _axis(y_text, n)
        _draw_regions(ax, outcome, x_text, y_text)
        _draw_sets(ax, outcome, xa, ya, inst.period)
        ax.plot(_values(xa, times, states), _values(ya, times, states), color="0.35", lw=0.5, alpha=0.6, zorder=3)
        if cex is not None:
            ks = np.arange(cex.samples.shape[0]) * inst.period
            pts = cex.samples.numpy()[:, None, :]
            ax.plot(_values(xa, ks, pts), _values(ya, ks, pts), color="tab:red", lw=1.2, marker=".", ms=3, zorder=4)
        ax.set_xlabel(_label(x_text, inst.state_names))
        ax.set_ylabel(_label(y_text, inst.state_names))
        ax.autoscale_view()
    fig.suptitle(f"{inst.name}: {outcome.verdict} ({outcome.seconds:.2f} s)", color=_COLORS[outcome.verdict])
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=90)
        plt.close(fig)
    return fig

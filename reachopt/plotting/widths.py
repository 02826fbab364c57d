"""Box widths per step of several verifiers on one problem (the figure of ``reachopt compare --plot``)."""

from __future__ import annotations

from pathlib import Path

__all__ = ["plot_widths"]


def plot_widths(result, path: str | Path | None = None, log: bool = True):
    """Box width per step and state coordinate, one line per verifier; returns the figure.

    ``result`` is a [CompareResult][reachopt.workflows.compare.CompareResult].
    """
    import matplotlib.pyplot as plt

    n = result.problem["state_dim"]
    names = result.problem.get("state_names") or [f"x{i}" for i in range(n)]
    fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 3.0), squeeze=False)
    for v in result.verifiers():
        w = result.widths(v)
        style = "--" if not any(r.sound for r in result.rows if r.verifier == v) else "-"
        for i in range(n):
            axes[0, i].plot(range(w.shape[0]), w[:, i].numpy(), style, marker=".", label=v)
    for i in range(n):
        ax = axes[0, i]
        ax.set_title(f"width of {names[i]}")
        ax.set_xlabel("step")
        if log:
            ax.set_yscale("log")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(f"{result.problem.get('name')}: box widths per step (dashed: inner bounds)")
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=120)
        plt.close(fig)
    return fig

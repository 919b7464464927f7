"""The noise fit of ``jaxsam tune``: fitted sigma / true over the optimiser's iterations."""

from __future__ import annotations

import numpy as np

__all__ = ["plot_sigma_history"]


def plot_sigma_history(ax, history, names, tol: float, title: str) -> None:
    """Each column of ``history`` (``(iterations, len(names))``, sigma / true) against the
    iteration, on a log axis, with the ``1 +- tol`` target band."""
    history = np.asarray(history)
    for i, n in enumerate(names):
        ax.plot(history[:, i], marker=".", label=n)
    ax.axhline(1.0, color="k", lw=0.8)
    ax.axhspan(1.0 - tol, 1.0 + tol, color="0.85", zorder=0, label=f"±{tol:.0%}")
    ax.set_yscale("log")
    ax.set_xlabel("BFGS iteration")
    ax.set_ylabel("sigma / true")
    ax.set_title(title)
    ax.legend(fontsize=8)

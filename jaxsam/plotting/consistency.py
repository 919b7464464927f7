"""Figures of ``jaxsam consistency``: ANEES over time with its chi-square bounds, reported
heading sigma against the RMS heading error, and the scenario's truth."""

from __future__ import annotations

import numpy as np

__all__ = ["COLORS", "LABELS", "plot_anees", "plot_heading", "plot_scenario"]

COLORS = dict(ekf="tab:red", fej="tab:blue", sam="tab:green")
LABELS = dict(ekf="EKF", fej="FEJ-EKF", sam="SAM (data up to k)")


def plot_anees(ax, results: dict, times: dict, kind: str, dof: int, title: str) -> None:
    """ANEES of ``kind`` (``"pose"`` or ``"landmarks"``) per estimator on a log axis, with the
    95% bounds of each distinct number of runs. ``results``: estimator -> ``(res, summary)``
    (:func:`jaxsam.montecarlo.metrics.consistency_summary`); ``times``: estimator -> times (s)."""
    for est, (_, s) in results.items():
        t, label = times[est], f"{LABELS[est]}, {s['num_runs']} runs"
        if est == "sam":
            ax.plot(t, s[f"anees_{kind}"], "o-" if len(t) < 80 else "-", color=COLORS[est], label=label, ms=5)
        else:
            ax.plot(t, s[f"anees_{kind}"], "-", color=COLORS[est], label=label, lw=1.2)
    shown = set()
    for est, (_, s) in results.items():
        n = s["num_runs"]
        if n in shown:
            continue
        shown.add(n)
        lo, hi = s[f"bounds_{kind}"]
        ls = "--" if est != "sam" else ":"
        ax.axhline(hi, color="k", ls=ls, lw=0.8, label=f"95% bounds, {n} runs")
        ax.axhline(lo, color="k", ls=ls, lw=0.8)
    ax.axhline(dof, color="0.5", lw=0.6)
    ax.set_yscale("log")
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"ANEES {kind} ({dof} dof)")
    ax.set_title(title)
    ax.legend(fontsize=8, loc="upper left")
    ax.grid(alpha=0.3, which="both")


def plot_heading(ax, results: dict, times: dict, title: str) -> None:
    """Mean reported heading sigma and RMS heading error (deg) over time, per estimator."""
    for est, (res, _) in results.items():
        t = times[est]
        sig = np.rad2deg(np.mean(res["sigma_heading"], 0))
        err = np.rad2deg(np.sqrt(np.mean(res["heading_err"] ** 2, 0)))
        mk = "o" if est == "sam" and len(t) < 80 else None
        ax.plot(t, sig, "-", color=COLORS[est], marker=mk, label=f"{LABELS[est]}: reported sigma")
        ax.plot(t, err, ":", color=COLORS[est], marker=mk, label=f"{LABELS[est]}: RMS error")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("heading (deg)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)


def plot_scenario(ax, truth, landmarks, title: str) -> None:
    """The true path and the landmarks, equal axes."""
    tr, lm = np.asarray(truth), np.asarray(landmarks)
    ax.plot(tr[:, 0], tr[:, 1], "k-", lw=1, label="true path")
    ax.plot(lm[:, 0], lm[:, 1], "b^", ms=5, label="landmarks (observed)")
    ax.set_aspect("equal")
    ax.legend(fontsize=8)
    ax.set_title(title)

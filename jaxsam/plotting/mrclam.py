"""Figures of the MR.CLAM experiment (matplotlib, outside jit); the functions return figures."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..geometry import transform_point

__all__ = ["mrclam_figures"]


def mrclam_figures(ds, P, results, gt_kf, csam_world, csam_lms, T_joint) -> dict:
    """``{file name: figure}``: the joint C-SAM map, per-robot trajectories, ATE bars.

    ``results[name]`` holds per-robot ``poses``, ``align`` (SE(2) alignment or ``None``) and
    ``ate`` for ``dead_reckoning``, ``single_sam``, ``ekf``, ``csam``; ``gt_kf`` the ground
    truth at the keyframes; ``T_joint`` the team's one alignment. The caller saves and closes.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs = {}

    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    truth = ds.landmark_truth
    # 1: C-SAM in the common frame (one alignment) against ground truth
    fig, ax = plt.subplots(figsize=(7.5, 7))
    for i, s in enumerate(P["robots"]):
        c = colors[i % len(colors)]
        g = gt_kf[i]
        ax.plot(g[:, 0], g[:, 1], "-", color=c, lw=0.8, alpha=0.45)
        e = csam_world[i][:, :2]
        if T_joint is not None:
            e = np.asarray(transform_point(jnp.asarray(T_joint), jnp.asarray(e)))
        ax.plot(e[:, 0], e[:, 1], "--", color=c, lw=1.0, label=f"robot {s}")
    ax.plot(truth[:, 0], truth[:, 1], "k*", ms=10, label="landmarks (truth)")
    lm = csam_lms
    if T_joint is not None:
        ok = np.isfinite(lm[:, 0])
        lm = lm.copy()
        lm[ok] = np.asarray(transform_point(jnp.asarray(T_joint), jnp.asarray(lm[ok])))
    ax.plot(lm[:, 0], lm[:, 1], "o", mfc="none", mec="r", ms=9, label="landmarks (C-SAM)")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{ds.path.name}: joint C-SAM (dashed) vs Vicon (solid), one SE(2) alignment")
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    figs["mrclam_csam_map.png"] = fig

    # 2: per robot, the four estimators (each aligned to that robot's ground truth)
    n = len(P["robots"])
    cols = min(n, 3)
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 4.4 * rows), squeeze=False)
    styles = {"dead_reckoning": ("0.6", ":"), "single_sam": ("tab:blue", "-"),
              "ekf": ("tab:orange", "-"), "csam": ("tab:green", "-")}
    for i, s in enumerate(P["robots"]):
        ax = axes[i // cols][i % cols]
        g = gt_kf[i]
        ax.plot(g[:, 0], g[:, 1], "k-", lw=1.6, alpha=0.35, label="Vicon")
        for name, (c, ls) in styles.items():
            e = results[name]["poses"][i][:, :2]
            Tf = results[name]["align"][i]
            if Tf is not None:
                e = np.asarray(transform_point(jnp.asarray(Tf), jnp.asarray(e)))
            a = results[name]["ate"][i]
            lab = f"{name} ({a:.2f} m)" if a is not None else f"{name} (no ATE)"
            ax.plot(e[:, 0], e[:, 1], ls, color=c, lw=0.9, label=lab)
        ax.plot(truth[:, 0], truth[:, 1], "k*", ms=6)
        ax.set_aspect("equal")
        ax.set_title(f"robot {s}" + ("" if np.isfinite(g[:, 0]).any() else " (no ground truth)"))
        ax.legend(fontsize=6)
    for j in range(n, rows * cols):
        axes[j // cols][j % cols].axis("off")
    fig.tight_layout()
    figs["mrclam_trajectories.png"] = fig

    # 3: ATE bars
    fig, ax = plt.subplots(figsize=(7, 3.8))
    w = 0.2
    for k, name in enumerate(styles):
        vals = [results[name]["ate"][i] for i in range(n)]
        ax.bar(np.arange(n) + (k - 1.5) * w, [v if v is not None else 0 for v in vals], w,
               color=styles[name][0], label=name)
    ax.set_xticks(np.arange(n))
    ax.set_xticklabels([f"robot {s}" for s in P["robots"]])
    ax.set_ylabel("ATE [m]")
    ax.set_yscale("log")
    ax.legend(fontsize=8)
    ax.set_title("ATE per robot after SE(2) alignment")
    fig.tight_layout()
    figs["mrclam_ate.png"] = fig
    return figs

"""Map figures: trajectories, landmarks and covariance ellipses (paper Fig. 5, 7, 8)."""

from __future__ import annotations

import numpy as np


def covariance_ellipse(mean, cov, nsigma: float = 2.0, n: int = 48):
    """Points ``(n, 2)`` of the ``nsigma`` ellipse of a 2x2 covariance around ``mean``."""
    cov = np.asarray(cov, dtype=float)[:2, :2]
    w, V = np.linalg.eigh(0.5 * (cov + cov.T))
    w = np.sqrt(np.clip(w, 0.0, None))
    t = np.linspace(0.0, 2.0 * np.pi, n)
    circle = np.stack([np.cos(t), np.sin(t)], 1)
    return np.asarray(mean)[:2] + nsigma * (circle * w) @ V.T


def plot_map(ax, trajectories=(), landmarks=None, landmark_covs=None, pose_covs=(),
             truth_trajectories=(), truth_landmarks=None, labels=(), colors=None,
             title: str = "", nsigma: float = 2.0, cov_every: int = 10):
    """Draw estimated trajectories and landmarks, with ``nsigma`` ellipses, over the truth.

    Args:
        trajectories: list of ``(T, 3)`` pose arrays.
        landmarks: ``(M, 2)``; landmark_covs ``(M, 2, 2)``.
        pose_covs: list (per trajectory) of ``(T, 3, 3)`` or None; every ``cov_every``-th
            ellipse is drawn.
        truth_trajectories, truth_landmarks: ground truth in the same frame.
    """
    colors = colors or ["tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange"]
    for k, tr in enumerate(truth_trajectories):
        tr = np.asarray(tr)
        ax.plot(tr[:, 0], tr[:, 1], color="0.6", lw=1.0, ls="--",
                label="truth" if k == 0 else None)
    if truth_landmarks is not None:
        tl = np.asarray(truth_landmarks)
        ax.plot(tl[:, 0], tl[:, 1], "x", color="0.4", ms=6, label="true landmarks")
    for k, tr in enumerate(trajectories):
        tr = np.asarray(tr)
        c = colors[k % len(colors)]
        ax.plot(tr[:, 0], tr[:, 1], color=c, lw=1.5, label=labels[k] if k < len(labels) else None)
        ax.plot(tr[0, 0], tr[0, 1], "o", color=c, ms=5)
        if k < len(pose_covs) and pose_covs[k] is not None:
            pc = np.asarray(pose_covs[k])
            for i in range(0, len(tr), cov_every):
                e = covariance_ellipse(tr[i], pc[i], nsigma)
                ax.plot(e[:, 0], e[:, 1], color=c, lw=0.6, alpha=0.8)
    if landmarks is not None:
        lm = np.asarray(landmarks)
        ax.plot(lm[:, 0], lm[:, 1], "+", color="k", ms=7, label="landmarks")
        if landmark_covs is not None:
            for m, c in zip(lm, np.asarray(landmark_covs)):
                e = covariance_ellipse(m, c, nsigma)
                ax.plot(e[:, 0], e[:, 1], color="k", lw=0.6)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    if title:
        ax.set_title(title, fontsize=10)
    ax.grid(True, lw=0.3)
    ax.legend(fontsize=7, loc="best")

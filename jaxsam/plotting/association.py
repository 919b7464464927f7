"""Figures of ``jaxsam association``: the sweep over the spurious-rendezvous share and the
joint map of one trial with its accepted and rejected rendezvous candidates."""

from __future__ import annotations

import numpy as np

__all__ = ["plot_association_sweep", "plot_joint_map"]


def plot_association_sweep(axes, sweep: list) -> None:
    """``axes[0]``: rendezvous precision / recall, landmark and cross-map F1 against the
    spurious share; ``axes[1]``: joint-map RMSE, estimated and oracle association.
    ``sweep``: the ``metrics.json`` entries (one dict per rate)."""
    rates = [e["outlier_rate"] for e in sweep]
    for k, lab in (("rendezvous_precision", "rendezvous precision"), ("rendezvous_recall", "rendezvous recall"),
                   ("landmark_association_f1", "landmark association F1"), ("cross_map_f1", "cross-map merge F1")):
        axes[0].plot(rates, [e[k] for e in sweep], "o-", label=lab)
    axes[0].axhline(0.95, color="gray", lw=0.8, ls="--")
    axes[0].set_xlabel("spurious rendezvous share")
    axes[0].set_ylim(0, 1.05)
    axes[0].legend(loc="lower left", fontsize=8)
    axes[0].set_title("association quality")
    axes[1].plot(rates, [e["joint_map_rmse"] for e in sweep], "o-", label="estimated association")
    axes[1].plot(rates, [e["joint_map_rmse_oracle"] for e in sweep], "s--", label="true association (oracle)")
    top = np.nanmax([e["joint_map_rmse"] for e in sweep] + [e["joint_map_rmse_oracle"] for e in sweep])
    if np.isfinite(top):
        axes[1].set_ylim(0, 1.3 * top)
    axes[1].set_xlabel("spurious rendezvous share")
    axes[1].set_ylabel("joint map landmark RMSE (m)")
    axes[1].legend(fontsize=8)
    axes[1].set_title("joint map accuracy")


def plot_joint_map(ax, res, data, landmarks, num_steps: int, title: str) -> None:
    """The joint map of :func:`jaxsam.association.pipeline.associate_two_vehicles`'s result
    ``res`` in P's frame: true landmarks and paths, P's and Q's (via the anchor) estimated
    paths, P-only, merged and Q-only landmarks, accepted (green) and rejected (red dotted)
    rendezvous candidates of ``data``; only the truth when the sub-maps were not aligned."""
    from ..geometry import compose

    L = np.asarray(landmarks)
    ax.plot(L[:, 0], L[:, 1], "k+", ms=10, label="true landmarks")
    tw = np.asarray(data.base.truth_world)
    ax.plot(tw[0, :, 0], tw[0, :, 1], color="C0", lw=0.6, alpha=0.4)
    ax.plot(tw[1, :, 0], tw[1, :, 1], color="C1", lw=0.6, alpha=0.4)
    if res.aligned:
        T = num_steps
        Ms = res.submaps[0].in_use.size
        poses, pts = np.asarray(res.values.poses), np.asarray(res.values.points)
        xq = np.asarray(compose(res.values.poses[2 * T + 1][None], res.values.poses[T:2 * T]))
        ax.plot(poses[:T, 0], poses[:T, 1], color="C0", label="P (joint)")
        ax.plot(xq[:, 0], xq[:, 1], color="C1", label="Q (joint, via anchor)")
        usedP = res.submaps[0].in_use
        merged_into = set(res.merge[res.merge >= 0].tolist())
        mP = np.array([s in merged_into for s in range(Ms)])
        ax.plot(pts[:Ms][usedP & ~mP, 0], pts[:Ms][usedP & ~mP, 1], "o", mfc="none", color="C0", label="P landmarks")
        ax.plot(pts[:Ms][mP, 0], pts[:Ms][mP, 1], "o", color="C2", label="merged P+Q landmarks")
        qs = res.submaps[1].in_use & (res.merge < 0)
        ax.plot(pts[Ms:][qs, 0], pts[Ms:][qs, 1], "s", mfc="none", color="C1", label="Q-only landmarks")
        o = np.asarray(data.cand_vehicle)
        tt = np.clip(np.asarray(data.cand_time), 0, T - 1)
        for c in range(o.size):
            if not bool(data.cand_valid[c]):
                continue
            a = poses[tt[c]] if o[c] == 0 else xq[tt[c]]
            b = xq[tt[c]] if o[c] == 0 else poses[tt[c]]
            ax.plot([a[0], b[0]], [a[1], b[1]], color="g" if res.accepted[c] else "r",
                    lw=0.8, ls="-" if res.accepted[c] else ":")
        ax.plot([], [], "g-", lw=0.8, label="accepted rendezvous")
        ax.plot([], [], "r:", lw=0.8, label="rejected candidates")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m), P's frame")
    ax.set_ylabel("y (m)")
    ax.set_title(title)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))

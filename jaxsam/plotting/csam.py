"""Figures of ``jaxsam demo``: each vehicle's own map, the joint C-SAM map (paper Fig. 5, 7,
8) and the aligned position error over time."""

from __future__ import annotations

import numpy as np

__all__ = ["plot_csam_maps", "plot_pose_errors"]


def plot_csam_maps(axes, layout, data, alone, cp, sol, titles, joint_covs=None) -> None:
    """``axes[0]``, ``axes[1]``: P's and Q's own maps in their frames, from ``alone`` (per
    vehicle ``(CsamProblem, Solution)`` of its own SAM); ``axes[2]``: the joint map ``(cp,
    sol)`` in P's frame, Q through its anchor, with the rendezvous as green lines. Ellipses:
    2-sigma marginals; ``joint_covs``: the joint solve's ``(pose, point)`` marginal
    covariances when already computed. ``titles``: the three titles."""
    from ..geometry import compose, inverse, transform_point
    from ..horizontal import marginal_covariances
    from .maps import plot_map

    T = int(np.asarray(data.truth_local).shape[1])
    lm_truth = np.asarray(layout.landmarks)
    for v, ax in enumerate(axes[:2]):
        cpv, sv = alone[v]
        pcv, lcv = marginal_covariances(cpv.problem, sv.values, poses=np.arange(T),
                                        points=np.arange(cpv.problem.num_points))
        lm_local = np.asarray(transform_point(inverse(data.truth_world[v][0]), lm_truth[cpv.landmark_ids]))
        plot_map(ax, [sv.values.poses], sv.values.points, lcv, [pcv],
                 truth_trajectories=[data.truth_local[v]], truth_landmarks=lm_local,
                 labels=[f"{'PQ'[v]} alone"], colors=["tab:blue" if v == 0 else "tab:red"], title=titles[v])
    poses = np.asarray(sol.values.poses)
    xq_world = np.asarray(compose(poses[cp.anchors[1]][None], poses[T:2 * T]))
    pc, lc = joint_covs if joint_covs is not None else marginal_covariances(
        cp.problem, sol.values, poses=np.arange(2 * T + 2), points=np.arange(cp.problem.num_points))
    truth = np.asarray(data.truth_world)
    plot_map(axes[2], [poses[:T], xq_world], sol.values.points, lc, [np.asarray(pc[:T]), None],
             truth_trajectories=[truth[0], truth[1]], truth_landmarks=lm_truth,
             labels=["P (joint)", "Q (joint, via anchor)"], title=titles[2])
    for t in layout.rdv_time:
        axes[2].plot([poses[t, 0], xq_world[t, 0]], [poses[t, 1], xq_world[t, 1]], "g-", lw=0.8)


def plot_pose_errors(ax, sc, data, alone, sol, title: str) -> None:
    """Position error (m) over time of each vehicle in its own frame after the best-fit
    SE(2) alignment, alone (dashed) and joint (solid), with the slip window shaded."""
    from ..montecarlo.metrics import align_se2

    T = sc.num_steps
    poses = np.asarray(sol.values.poses)
    tt = np.arange(T) * sc.dt
    for v, name in enumerate("PQ"):
        tl = np.asarray(data.truth_local[v])
        for lab, xs, ls in (("alone", np.asarray(alone[v][1].values.poses), "--"), ("joint", poses[v * T:(v + 1) * T], "-")):
            R, tr = align_se2(xs[:, :2], tl[:, :2])
            e = np.hypot(*(xs[:, :2] @ np.asarray(R).T + np.asarray(tr) - tl[:, :2]).T)
            ax.plot(tt, e, ls, color="tab:blue" if v == 0 else "tab:red", label=f"{name} {lab}")
    if sc.slip_vehicle >= 0:
        ax.axvspan(sc.slip_window[0] * T * sc.dt, sc.slip_window[1] * T * sc.dt, color="orange", alpha=0.2,
                   label="bad slip (P)")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("position error [m], own frame, aligned")
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(True, lw=0.3)

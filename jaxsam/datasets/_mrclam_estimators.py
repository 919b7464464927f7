"""The estimators of the MR.CLAM pipeline on prepared data: dead reckoning, each robot's
own SAM, EKF SLAM (plain and chi2-gated) and joint C-SAM, scored by the aligned ATE.

:func:`run_estimators` is steps 3-5 of ``jaxsam mrclam`` (:mod:`jaxsam.experiments.mrclam`).
The whole pipeline:

Pipeline (every choice is also written to ``metrics.json`` under ``"setup"``):

1. **Keyframes.** Each robot gets keyframes on a common clock at ``--rate`` Hz (default
   0.25 Hz, one per 4 s), from its first odometry row to its last measurement
   (``--t-max`` cuts a window). The ~67 Hz commanded ``(v, omega)`` is integrated with the
   constant-turn model (eq. 4) into an odometry track; the increment between two keyframes
   becomes one motion factor through its *equivalent control* (the ``[v, vlat, omega]``
   that reproduces it exactly in one step, :func:`jaxsam.horizontal.team.equivalent_control`).
2. **Time offsets.** A measurement at time ``t`` is attached to the robot's nearest keyframe
   ``k`` (``|t - t_k| <= 0.5 / rate``); the odometry track gives the robot's motion
   ``delta`` from ``t_k`` to ``t``, and the measured point is moved into keyframe ``k``'s
   body frame, ``z' = delta (+) z``. For a rendezvous the observed robot ``b`` is also
   attached to its nearest keyframe ``k_b``; its own motion from ``t_{k_b}`` to ``t``,
   ``delta_b``, is removed from the measurement, ``z'' = z' - R(psi_b - psi_a) delta_b``,
   with the relative heading taken from the current estimate (dead reckoning with
   landmark-aligned anchors first, then the first C-SAM solve).
3. **Noise** (no figure copied from elsewhere): from the Vicon ground truth of a training
   portion (the first ``--train-fraction`` of each robot's keyframes): ``sigma_v``,
   ``sigma_vlat``, ``sigma_omega`` are the RMS differences between the equivalent controls of
   the ground truth and of the odometry over keyframe intervals; ``sigma_r``, ``sigma_beta``
   the RMS range and bearing residuals of the landmark measurements against the ground
   truth. RMS values are taken after dropping samples beyond 5 robust sigmas, with floors
   (1 mm/s, 1 mrad/s, 1 mm, 0.1 mrad) so noise-free logs stay well posed. A robot without
   ground truth uses the pooled figures of the others; with no ground truth at all the
   figures come from the residuals of a first solve (variance-component scaling).
4. **Outliers.** After a first solve, measurements with chi2 above the 0.999 quantile of
   chi2(2) are masked (weight 0) and the problem is solved again.
5. **Estimators.** Dead reckoning (the keyframe chain), each robot's own SAM (its keyframes
   and the landmarks it saw), EKF SLAM per robot (same keyframe motion and measurements,
   chi2 gating), and joint C-SAM of all robots (anchors initialised by aligning the robots'
   own landmark maps).
   A robot that shares no landmark and no rendezvous with the others (e.g. all of its
   measurements spurious) keeps dead reckoning and its own SAM; its C-SAM entry is its own
   SAM, and ``setup.csam_robots`` lists the robots of the joint solve.
6. **Metrics.** ATE per robot: RMS position error at the keyframes that have ground truth,
   after the least-squares SE(2) alignment (Umeyama/Horn on positions, no scale) of that
   robot's trajectory; landmark RMSE after the same alignment (C-SAM: one alignment of all
   robots together, since they share one frame).
"""

from __future__ import annotations

import time
from typing import Callable, NamedTuple

import numpy as np

from ..horizontal.team import anchors_from_landmarks

__all__ = ["ESTIMATORS", "Estimates", "run_estimators"]

#: The estimators of :func:`run_estimators`, the keys of :attr:`Estimates.results`.
ESTIMATORS = ("dead_reckoning", "single_sam", "ekf", "ekf_gated", "csam")


class Estimates(NamedTuple):
    """What :func:`run_estimators` returns.

    Attributes:
        results: estimator (:data:`ESTIMATORS`) -> ``{"poses", "lms", "ate", "align",
            "lm_rmse"}``, each a list over robots (keyframe poses in the robot's frame, or the
            common frame for ``csam``; landmark map; aligned ATE (m) or None without ground
            truth; the alignment; landmark RMSE (m) after it).
        world: per robot, its C-SAM keyframe poses in the common frame (its own SAM when
            outside the team).
        csam_lms: ``(M, 2)`` landmarks of the joint solve (NaN: not mapped).
        team: robot indices of the joint solve (:func:`linked_robots`).
        ate_joint, T_joint: ATE and alignment of the whole team at once (common frame).
        lm_weight, rdv_weight: the joint solve's row weights after gating (0: masked).
        meas: the team measurements of the last joint solve (headings from the estimate).
        solve_s: seconds per robot (``single_sam``, ``ekf``) and of the joint solve
            (``csam``), compile excluded; compile_s: compile seconds per estimator.
    """

    results: dict
    world: list
    csam_lms: np.ndarray
    team: list
    ate_joint: float | None
    T_joint: np.ndarray | None
    lm_weight: np.ndarray
    rdv_weight: np.ndarray
    meas: object
    solve_s: dict
    compile_s: dict


def run_estimators(P, meas, noise, noise_rep: dict, solver, gt_kf, has_gt, landmark_truth,
                   log: Callable = print) -> Estimates:
    """Steps 3-5 on :func:`prepare`'s ``P`` and :func:`team_measurements`'s ``meas``, with
    per-robot ``noise`` (:func:`estimate_noise`; ``noise_rep["rendezvous"]``, when present,
    sets the rendezvous sigmas), ``solver`` a linear-solver name (:func:`lm_solver`),
    ``gt_kf`` the ground truth at the keyframes, ``has_gt`` which robots have it, and
    ``landmark_truth`` ``(M, 2)``. Progress lines go to ``log``."""
    from .mrclam import (ate_aligned, ekf_pad, ekf_slam, ekf_slam_montecarlo, landmark_rmse, linked_robots,
                         mc_ekf_pad, points_of, solve_gated, team_measurements, world_poses)

    N, T = len(P["robots"]), [len(t) for t in P["kf_t"]]
    results = {k: {f: [None] * N for f in ("poses", "lms", "ate", "align", "lm_rmse")} for k in ESTIMATORS}
    solve_s = {"single_sam": {}, "ekf": {}}
    compile_s = {"single_sam": 0.0, "ekf": 0.0, "csam": 0.0}
    truth = landmark_truth

    def score(name, i, poses, lms):
        a, Tf = ate_aligned(poses[:, :2], gt_kf[i][:, :2]) if has_gt[i] else (None, None)
        res = results[name]
        res["poses"][i], res["lms"][i], res["ate"][i], res["align"][i] = poses, lms, a, Tf
        if lms is not None:
            res["lm_rmse"][i] = landmark_rmse(lms, truth, Tf)

    for i in range(N):
        score("dead_reckoning", i, P["kf_local"][i], None)

    log("[3/6] each robot's own SAM")
    single_local, single_maps = [None] * N, [None] * N
    n_obs = [int((meas.lm_robot == i).sum()) for i in range(N)]
    pad = (max(T), meas.num_points, (max(T) - 1, max(n_obs)))  # one compile for every robot
    for i, s in enumerate(P["robots"]):
        tp, sol, _, _, sec, _, comp = solve_gated(meas, noise, [i], solver, pad=pad)
        solve_s["single_sam"][str(s)] = sec
        compile_s["single_sam"] += comp
        single_local[i] = np.asarray(sol.values.poses)[:T[i]]
        single_maps[i] = points_of(tp, sol, meas.num_points)
        score("single_sam", i, single_local[i], single_maps[i])
        log(f"      robot {s}: {T[i]} keyframes, {n_obs[i]} landmark rows, {int(sol.iterations)} "
             f"LM iterations, {sec:.2f} s, ATE {results['single_sam']['ate'][i]}")

    log("[4/6] EKF SLAM per robot")
    pad_e, pad_m = ekf_pad(meas), mc_ekf_pad(meas)
    for i, s in enumerate(P["robots"]):
        t = time.perf_counter()
        poses, lms = ekf_slam_montecarlo(meas, i, noise[i], pad=pad_m)
        sec = time.perf_counter() - t
        if i == 0:  # first call compiles: run again for the time
            t = time.perf_counter()
            ekf_slam_montecarlo(meas, i, noise[i], pad=pad_m)
            compile_s["ekf"], sec = sec - (time.perf_counter() - t), time.perf_counter() - t
        solve_s["ekf"][str(s)] = sec
        score("ekf_gated", i, *ekf_slam(meas, i, noise[i], pad=pad_e))
        score("ekf", i, poses, lms)
        log(f"      robot {s}: ATE {results['ekf']['ate'][i]} (chi2-gated EKF {results['ekf_gated']['ate'][i]})")

    team = linked_robots(meas)
    alone = [P["robots"][i] for i in range(N) if i not in team]
    log(f"[5/6] joint C-SAM of {len(team)} robots"
         + (f"; robots {alone} share nothing with the team: their C-SAM is their own SAM" if alone else ""))
    rdv_sigmas = None
    if "rendezvous" in noise_rep:
        rdv_sigmas = (noise_rep["rendezvous"]["sigma_r"], noise_rep["rendezvous"]["sigma_beta"])
    world, csam_lms = list(single_local), single_maps[team[0]]
    lmw, rdw = np.ones(0), np.ones(0)
    solve_s["csam"] = solve_s["single_sam"][str(P["robots"][team[0]])]
    if len(team) > 1:
        anchors0 = anchors_from_landmarks(meas, single_local, robots=team, maps_local=single_maps)
        heads0 = [single_local[i][:, 2] for i in range(N)]
        for k, i in enumerate(team):
            heads0[i] = heads0[i] + anchors0[k, 2]

        def rebuild(tp, sol):
            heads = list(heads0)
            for i, w in zip(tp.robots, world_poses(tp, sol)):
                heads[i] = w[:, 2]
            return team_measurements(P, heads)

        meas = team_measurements(P, heads0)
        tp, sol, lmw, rdw, sec, _, comp = solve_gated(
            meas, noise, team, solver, poses_local=single_local, anchors0=anchors0, rebuild=rebuild,
            rdv_sigmas=rdv_sigmas)
        solve_s["csam"], compile_s["csam"] = sec, comp
        for i, w in zip(tp.robots, world_poses(tp, sol)):
            world[i] = w
        csam_lms = points_of(tp, sol, meas.num_points)
        log(f"      {int(sol.iterations)} LM iterations, {sec:.1f} s, status {int(sol.status)}, "
             f"masked {int((lmw == 0).sum())} landmark and {int((rdw == 0).sum())} rendezvous rows")
    for i in range(N):
        score("csam", i, world[i], csam_lms if i in team else single_maps[i])
    # one alignment of the whole team (common frame) for the map
    in_gt = [i for i in team if has_gt[i]]
    ate_joint, T_joint = (ate_aligned(np.concatenate([world[i][:, :2] for i in in_gt]),
                                        np.concatenate([gt_kf[i][:, :2] for i in in_gt]))
                          if in_gt else (None, None))

    return Estimates(results, world, csam_lms, team, ate_joint, T_joint, lmw, rdw, meas, solve_s, compile_s)

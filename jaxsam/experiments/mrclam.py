"""MR.CLAM: C-SAM of five real robots against dead reckoning, per-robot SAM and EKF SLAM.

``jaxsam mrclam DATASET_DIR --out DIR`` on any UTIAS MR.CLAM data set folder.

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
6. **Metrics.** ATE per robot: RMS position error at the keyframes that have ground truth,
   after the least-squares SE(2) alignment (Umeyama/Horn on positions, no scale) of that
   robot's trajectory; landmark RMSE after the same alignment (C-SAM: one alignment of all
   robots together, since they share one frame).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import between, compose, transform_point, wrap_angle
from ..horizontal.csam import NoiseParams
from ..horizontal.linear import DenseCholesky
from ..horizontal.motion import body_increment, motion_covariance, predict
from ..horizontal.observation import cartesian_observation, observation_covariance, observe_point
from ..horizontal.problem import check_values
from ..horizontal.solver import LevenbergMarquardt, _solve_jit, solve
from ..horizontal.team import (TeamMeasurements, anchors_from_landmarks, equivalent_control,
                               integrate_controls, measurement_chi2, pad_problem, team_problem,
                               umeyama_se2)
from ..io.mrclam import MrclamDataset, default_data_root, load_mrclam
from ._common import write_metrics

__all__ = ["add_arguments", "run", "main", "prepare", "estimate_noise", "ekf_slam", "ate",
           "Prepared"]

CHI2_2_999 = 13.815510557964274  # 0.999 quantile of chi2 with 2 dof


def _log(msg: str) -> None:
    print(f"[mrclam {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


# --------------------------------------------------------------------------- tracks

def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _np_between(a, b):
    """NumPy :func:`jaxsam.geometry.between` (preprocessing outside jit)."""
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, _wrap(b[..., 2] - a[..., 2])], -1)


def _np_transform(pose, p):
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    return np.stack([pose[..., 0] + c * p[..., 0] - s * p[..., 1],
                     pose[..., 1] + s * p[..., 0] + c * p[..., 1]], -1)


def _np_increment(v, w, dt):
    """NumPy eq. 4 with vlat = 0 (series near omega dt = 0)."""
    t = w * dt
    small = np.abs(t) < 1e-4
    ts = np.where(small, 1.0, t)
    f1 = np.where(small, 1 - t * t / 6, np.sin(ts) / ts)
    f2 = np.where(small, t / 2 - t ** 3 / 24, (1 - np.cos(ts)) / ts)
    return np.stack([dt * v * f1, dt * v * f2, t], -1)


def _np_equivalent_control(U, dt):
    """NumPy :func:`jaxsam.horizontal.team.equivalent_control`."""
    t = U[..., 2]
    small = np.abs(t) < 1e-4
    ts = np.where(small, 1.0, t)
    f1 = np.where(small, 1 - t * t / 6, np.sin(ts) / ts)
    f2 = np.where(small, t / 2 - t ** 3 / 24, (1 - np.cos(ts)) / ts)
    den = dt * (f1 * f1 + f2 * f2)
    return np.stack([(f1 * U[..., 0] + f2 * U[..., 1]) / den, (-f2 * U[..., 0] + f1 * U[..., 1]) / den,
                     t / dt], -1)


def odometry_track(odo: np.ndarray):
    """Integrate commanded ``[t, v, omega]`` rows (eq. 4, vlat 0): ``(t, u (K,3), X (K,3))``.

    Each command is held until the next row; headings add exactly (``omega dt``), so the
    track is two cumulative sums (unwrapped heading in ``X[:, 2]``).
    """
    t = odo[:, 0]
    u = np.stack([odo[:, 1], np.zeros(len(odo)), odo[:, 2]], 1)
    U = _np_increment(u[:-1, 0], u[:-1, 2], np.diff(t))
    psi = np.concatenate([[0.0], np.cumsum(U[:, 2])])
    c, s = np.cos(psi[:-1]), np.sin(psi[:-1])
    xy = np.concatenate([np.zeros((1, 2)), np.cumsum(np.stack([c * U[:, 0] - s * U[:, 1],
                                                               s * U[:, 0] + c * U[:, 1]], 1), 0)])
    return t, u, np.concatenate([xy, psi[:, None]], 1)


def track_pose(track, tq):
    """Odometry-track pose at times ``tq`` (holding each command until the next row)."""
    t, u, X = track
    tq = np.asarray(tq, float)
    i = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, len(t) - 1)
    U = _np_increment(u[i, 0], u[i, 2], tq - t[i])
    xy = _np_transform(X[i], U)
    return np.concatenate([xy, (X[i, 2] + U[:, 2])[:, None]], 1)


def groundtruth_at(gt: np.ndarray | None, tq):
    """Ground-truth poses at ``tq`` by linear interpolation (heading unwrapped); NaN outside."""
    tq = np.asarray(tq, float)
    if gt is None:
        return np.full(tq.shape + (3,), np.nan)
    th = np.unwrap(gt[:, 3])
    out = np.stack([np.interp(tq, gt[:, 0], gt[:, 1]), np.interp(tq, gt[:, 0], gt[:, 2]),
                    _wrap(np.interp(tq, gt[:, 0], th))], -1)
    out[(tq < gt[0, 0]) | (tq > gt[-1, 0])] = np.nan
    return out


# --------------------------------------------------------------------------- preparation

class Prepared(dict):
    """Keyframe data of a data set (a dict: keys documented in :func:`prepare`)."""


def prepare(ds: MrclamDataset, rate: float, t_max: float | None = None) -> Prepared:
    """Keyframes, odometry tracks and time-compensated measurements of every robot.

    Returns a :class:`Prepared` with ``robots`` (subjects), ``kf_t`` (per robot keyframe
    times, s), ``kf_local`` (keyframes in the robot's own frame from odometry), ``controls``,
    ``dt``, ``tracks``, landmark rows ``lm_*`` (with ``lm_time``), raw rendezvous rows
    ``rdv_*`` (with ``rdv_za`` the observer-compensated point and ``rdv_db`` the observed
    robot's own motion since its keyframe), and counts of dropped rows.
    """
    if rate <= 0:
        raise ValueError(f"mrclam: --rate must be > 0, got {rate}")
    subj = list(ds.robot_subjects)
    index = {s: i for i, s in enumerate(subj)}
    lm_index = {int(s): i for i, s in enumerate(ds.landmark_subjects)}
    period = 1.0 / rate
    P = Prepared(robots=subj, rate=rate, period=period, tracks=[], kf_t=[], kf_local=[],
                 controls=[], dt=[], dropped_outside=0)
    for r in ds.robots:
        start = r.odometry[0, 0]
        end = r.odometry[-1, 0]
        if len(r.measurements):
            end = min(end, r.measurements[-1, 0] + 0.5 * period)
        if t_max is not None:
            end = min(end, t_max)
        k0 = np.ceil(start / period)
        kt = np.arange(k0, np.floor(end / period) + 1) * period
        if kt.size < 2:
            raise ValueError(f"mrclam: robot {r.subject} has fewer than 2 keyframes in the window")
        tr = odometry_track(r.odometry)
        X = track_pose(tr, kt)
        loc = _np_between(X[:1], X)
        U = _np_between(X[:-1], X[1:])
        dt = np.diff(kt)
        P["tracks"].append(tr)
        P["kf_t"].append(kt)
        P["kf_local"].append(loc)
        P["controls"].append(_np_equivalent_control(U, dt))
        P["dt"].append(dt)

    def attach(ri, t):
        kt = P["kf_t"][ri]
        k = np.clip(np.rint((t - kt[0]) / period).astype(int), 0, len(kt) - 1)
        ok = np.abs(t - kt[k]) <= 0.5 * period + 1e-9
        return k, ok

    def delta(ri, k, t):
        tr = P["tracks"][ri]
        Xk = track_pose(tr, P["kf_t"][ri][k])
        Xt = track_pose(tr, t)
        return _np_between(Xk, Xt)

    lm = {n: [] for n in ("robot", "pose", "point", "range", "bearing", "time", "raw_range", "raw_bearing")}
    rd = {n: [] for n in ("a", "pose_a", "b", "pose_b", "za", "db", "time", "raw_range", "raw_bearing")}
    for ri, r in enumerate(ds.robots):
        m = r.measurements
        if t_max is not None:
            m = m[m[:, 0] <= t_max]
        if not len(m):
            continue
        k, ok = attach(ri, m[:, 0])
        P["dropped_outside"] += int((~ok).sum())
        m, k = m[ok], k[ok]
        d = delta(ri, k, m[:, 0])
        z = np.stack([m[:, 2] * np.cos(m[:, 3]), m[:, 2] * np.sin(m[:, 3])], 1)
        zc = _np_transform(d, z)
        is_lm = np.array([int(s) in lm_index for s in m[:, 1]], bool)
        is_rb = np.array([int(s) in index for s in m[:, 1]], bool)
        # landmark rows
        sel = np.flatnonzero(is_lm)
        lm["robot"].append(np.full(sel.size, ri))
        lm["pose"].append(k[sel])
        lm["point"].append(np.array([lm_index[int(s)] for s in m[sel, 1]], int))
        lm["range"].append(np.hypot(zc[sel, 0], zc[sel, 1]))
        lm["bearing"].append(np.arctan2(zc[sel, 1], zc[sel, 0]))
        lm["time"].append(m[sel, 0])
        lm["raw_range"].append(m[sel, 2])
        lm["raw_bearing"].append(m[sel, 3])
        # rendezvous rows
        sel = np.flatnonzero(is_rb)
        if sel.size:
            b = np.array([index[int(s)] for s in m[sel, 1]], int)
            kb = np.zeros(sel.size, int)
            okb = np.zeros(sel.size, bool)
            db = np.zeros((sel.size, 3))
            for bi in np.unique(b):
                w = b == bi
                kk, oo = attach(bi, m[sel[w], 0])
                kb[w], okb[w] = kk, oo
                db[w] = delta(bi, kk, m[sel[w], 0])
            P["dropped_outside"] += int((~okb).sum())
            s2 = okb
            rd["a"].append(np.full(int(s2.sum()), ri))
            rd["pose_a"].append(k[sel][s2])
            rd["b"].append(b[s2])
            rd["pose_b"].append(kb[s2])
            rd["za"].append(zc[sel][s2])
            rd["db"].append(db[s2])
            rd["time"].append(m[sel, 0][s2])
            rd["raw_range"].append(m[sel, 2][s2])
            rd["raw_bearing"].append(m[sel, 3][s2])
    for n, v in lm.items():
        P["lm_" + n] = np.concatenate(v) if v else np.zeros(0)
    for n, v in rd.items():
        P["rdv_" + n] = np.concatenate(v) if v else (np.zeros((0, 2)) if n in ("za",) else
                                                     np.zeros((0, 3)) if n == "db" else np.zeros(0))
    for n in ("lm_robot", "lm_pose", "lm_point", "rdv_a", "rdv_pose_a", "rdv_b", "rdv_pose_b"):
        P[n] = P[n].astype(int)
    P["num_points"] = len(ds.landmark_subjects)
    return P


def rendezvous_rows(P: Prepared, headings=None):
    """Range and bearing of the rendezvous rows after removing the observed robot's motion.

    ``headings``: per robot ``(T_r,)`` keyframe headings in the common frame (default: no
    correction of ``delta_b``'s direction, i.e. equal headings).
    """
    za, db = P["rdv_za"], P["rdv_db"]
    if len(za) == 0:
        return np.zeros(0), np.zeros(0)
    if headings is None:
        rel = np.zeros(len(za))
    else:
        ha = np.array([headings[a][k] for a, k in zip(P["rdv_a"], P["rdv_pose_a"])])
        hb = np.array([headings[b][k] for b, k in zip(P["rdv_b"], P["rdv_pose_b"])])
        rel = hb - ha
    c, s = np.cos(rel), np.sin(rel)
    z = za - np.stack([c * db[:, 0] - s * db[:, 1], s * db[:, 0] + c * db[:, 1]], 1)
    return np.hypot(z[:, 0], z[:, 1]), np.arctan2(z[:, 1], z[:, 0])


def team_measurements(P: Prepared, headings=None) -> TeamMeasurements:
    rr, rb = rendezvous_rows(P, headings)
    return TeamMeasurements(
        num_poses=np.array([len(t) for t in P["kf_t"]]), controls=tuple(P["controls"]),
        dt=tuple(P["dt"]), num_points=P["num_points"],
        lm_robot=P["lm_robot"], lm_pose=P["lm_pose"], lm_point=P["lm_point"],
        lm_range=P["lm_range"], lm_bearing=P["lm_bearing"],
        rdv_robot_a=P["rdv_a"], rdv_pose_a=P["rdv_pose_a"], rdv_robot_b=P["rdv_b"],
        rdv_pose_b=P["rdv_pose_b"], rdv_range=rr, rdv_bearing=rb).validate()


# --------------------------------------------------------------------------- noise

def _robust_rms(d):
    d = np.asarray(d, float)
    d = d[np.isfinite(d)]
    if d.size < 5:
        return np.nan
    mad = 1.4826 * np.median(np.abs(d - np.median(d)))
    keep = np.abs(d - np.median(d)) <= 5 * max(mad, 1e-12)
    return float(np.sqrt(np.mean(d[keep] ** 2)))


_SIGMA_FLOOR = {"v": 1e-3, "vlat": 1e-3, "omega": 1e-3, "r": 1e-3, "beta": 1e-4}


def estimate_noise(ds: MrclamDataset, P: Prepared, train_fraction: float):
    """Per-robot :class:`NoiseParams` from the ground truth of each robot's training portion.

    Returns ``(noise list, report dict)``; a robot without ground truth (or with too few
    training samples) gets the pooled figures, and ``None`` is returned if no robot has any.
    """
    per, pooled = {}, {k: [] for k in ("v", "vlat", "omega", "r", "beta")}
    lm_truth = ds.landmark_truth
    for ri, r in enumerate(ds.robots):
        kt = P["kf_t"][ri]
        ntr = min(len(kt), max(8, int(round(train_fraction * len(kt)))))
        t_train = kt[ntr - 1]
        G = groundtruth_at(r.groundtruth, kt[:ntr])
        d = {}
        if np.isfinite(G[:, 0]).sum() >= 5:
            U = _np_between(G[:-1], G[1:])
            ug = _np_equivalent_control(U, P["dt"][ri][:ntr - 1])
            diff = ug - P["controls"][ri][:ntr - 1]
            diff[:, 2] = _wrap(diff[:, 2] * P["dt"][ri][:ntr - 1]) / P["dt"][ri][:ntr - 1]
            d["v"], d["vlat"], d["omega"] = diff[:, 0], diff[:, 1], diff[:, 2]
        sel = (P["lm_robot"] == ri) & (P["lm_time"] <= t_train)
        if sel.any() and r.groundtruth is not None:
            Gm = groundtruth_at(r.groundtruth, P["lm_time"][sel])
            L = lm_truth[P["lm_point"][sel]]
            p = _np_between(Gm, np.concatenate([L, np.zeros((len(L), 1))], 1))[:, :2]
            d["r"] = P["lm_raw_range"][sel] - np.hypot(p[:, 0], p[:, 1])
            d["beta"] = _wrap(P["lm_raw_bearing"][sel] - np.arctan2(p[:, 1], p[:, 0]))
        per[r.subject] = {k: _robust_rms(v) for k, v in d.items()}
        for k, v in d.items():
            pooled[k].append(v)
    # rendezvous: observed robot's centre from both ground truths at the measurement time
    dr, db = [], []
    for ri, r in enumerate(ds.robots):
        t_train = P["kf_t"][ri][min(len(P["kf_t"][ri]) - 1, max(7, int(round(train_fraction * len(P["kf_t"][ri])))) - 1)]
        sel = np.flatnonzero((P["rdv_a"] == ri) & (P["rdv_time"] <= t_train))
        for bi in np.unique(P["rdv_b"][sel]):
            w = sel[P["rdv_b"][sel] == bi]
            Ga = groundtruth_at(r.groundtruth, P["rdv_time"][w])
            Gb = groundtruth_at(ds.robots[bi].groundtruth, P["rdv_time"][w])
            p = _np_between(Ga, Gb)
            dr.append(P["rdv_raw_range"][w] - np.hypot(p[:, 0], p[:, 1]))
            db.append(_wrap(P["rdv_raw_bearing"][w] - np.arctan2(p[:, 1], p[:, 0])))
    rdv = (_robust_rms(np.concatenate(dr)) if dr else np.nan, _robust_rms(np.concatenate(db)) if db else np.nan)
    pooled = {k: _robust_rms(np.concatenate(v)) if v else np.nan for k, v in pooled.items()}
    if not all(np.isfinite(list(pooled.values()))):
        return None, {"source": "none: no ground truth in the training portion"}
    noise, rep = [], {}
    for r in ds.robots:
        f = {k: (per[r.subject].get(k) if np.isfinite(per[r.subject].get(k, np.nan)) else pooled[k])
             for k in pooled}
        for k, floor in _SIGMA_FLOOR.items():  # noise-free logs must not give sigma = 0
            f[k] = max(f[k], floor)
        noise.append(NoiseParams(*(jnp.asarray(float(f[k])) for k in ("v", "vlat", "omega", "r", "beta"))))
        rep[str(r.subject)] = {"sigma_v": f["v"], "sigma_vlat": f["vlat"], "sigma_omega": f["omega"],
                               "sigma_r": f["r"], "sigma_beta": f["beta"],
                               "from": "own ground truth" if per[r.subject] else "pooled (no ground truth)"}
    if np.all(np.isfinite(rdv)):
        rep["rendezvous"] = {"sigma_r": max(rdv[0], _SIGMA_FLOOR["r"]), "sigma_beta": max(rdv[1], _SIGMA_FLOOR["beta"])}
    rep["source"] = (f"ground truth of the first {train_fraction:.0%} of each robot's keyframes "
                     "(RMS after 5-robust-sigma clipping)")
    return noise, rep


def _scaled_noise(noise, s_motion, s_obs):
    return [NoiseParams(n.sigma_v * s_motion, n.sigma_vlat * s_motion, n.sigma_omega * s_motion,
                        n.sigma_r * s_obs, n.sigma_beta * s_obs) for n in noise]


# --------------------------------------------------------------------------- EKF SLAM

def _ekf_scan(x0, P0, controls, dt, sig_motion, obs_idx, obs_pt, obs_z, obs_R, gate):
    """EKF SLAM over keyframes (lax.scan) with known association; state ``[x, y, psi, l_1..l_M]``.

    ``obs_idx`` ``(T, S)`` rows (-1 pad) of the observations attached to each keyframe,
    ``obs_pt``/``obs_z``/``obs_R`` per row. Returns per-keyframe poses ``(T, 3)`` and the final
    state and covariance.
    """
    n = x0.shape[0]

    def update(carry, row):
        x, P, init = carry
        valid = row >= 0
        rr = jnp.maximum(row, 0)
        j = obs_pt[rr]
        z, R = obs_z[rr], obs_R[rr]
        off = 3 + 2 * j
        pose = x[:3]
        # initialise an unseen landmark from this observation
        l_new = transform_point(pose, z)
        Gx = jax.jacfwd(transform_point, argnums=0)(pose, z)
        Gz = jax.jacfwd(transform_point, argnums=1)(pose, z)
        Pll = Gx @ P[:3, :3] @ Gx.T + Gz @ R @ Gz.T
        row_blk = Gx @ P[:3, :]
        Pi = jax.lax.dynamic_update_slice(P, row_blk, (off, 0))
        Pi = jax.lax.dynamic_update_slice(Pi, row_blk.T, (0, off))
        Pi = jax.lax.dynamic_update_slice(Pi, Pll, (off, off))
        xi = jax.lax.dynamic_update_slice(x, l_new, (off,))
        # update a known landmark
        lm = jax.lax.dynamic_slice(x, (off,), (2,))
        h = observe_point(pose, lm)
        Hx = jax.jacfwd(observe_point, argnums=0)(pose, lm)
        Hl = jax.jacfwd(observe_point, argnums=1)(pose, lm)
        H = jnp.zeros((2, n)).at[:, :3].set(Hx)
        H = jax.lax.dynamic_update_slice(H, Hl, (0, off))
        S = H @ P @ H.T + R
        nu = z - h
        K = jnp.linalg.solve(S, H @ P).T
        d2 = nu @ jnp.linalg.solve(S, nu)
        IKH = jnp.eye(n) - K @ H
        xu = x + K @ nu
        xu = xu.at[2].set(wrap_angle(xu[2]))
        Pu = IKH @ P @ IKH.T + K @ R @ K.T
        seen = init[j]
        accept = valid & seen & (d2 <= gate)
        do_init = valid & ~seen
        x = jnp.where(do_init, xi, jnp.where(accept, xu, x))
        P = jnp.where(do_init, Pi, jnp.where(accept, Pu, P))
        init = init.at[j].set(init[j] | do_init)
        return (x, P, init), accept | do_init

    def step(carry, inp):
        x, P, init = carry
        u, d, rows, first = inp
        pose = x[:3]
        xp = predict(pose, u, d)
        Fm = jax.jacfwd(predict, argnums=0)(pose, u, d)
        Q = motion_covariance(pose, u, d, sig_motion)
        Fm = jnp.where(first, jnp.eye(3), Fm)
        Q = jnp.where(first, jnp.zeros((3, 3)), Q)
        xp = jnp.where(first, pose, xp)
        A = jnp.eye(n).at[:3, :3].set(Fm)
        P = A @ P @ A.T
        P = P.at[:3, :3].add(Q)
        x = x.at[:3].set(xp)
        (x, P, init), used = jax.lax.scan(update, (x, P, init), rows)
        return (x, P, init), (x[:3], jnp.sum(used))

    T = obs_idx.shape[0]
    u_pad = jnp.concatenate([jnp.zeros((1, 3)), controls], 0)
    dt_pad = jnp.concatenate([jnp.ones((1,)), dt], 0)
    first = jnp.arange(T) == 0
    M = (n - 3) // 2
    (x, P, _), (poses, used) = jax.lax.scan(step, (x0, P0, jnp.zeros(M, bool)),
                                            (u_pad, dt_pad, obs_idx, first))
    return poses, x, P, used


_ekf_scan_jit = jax.jit(_ekf_scan)


def ekf_slam(meas: TeamMeasurements, robot: int, noise: NoiseParams, gate: float = CHI2_2_999,
             pad=None):
    """EKF SLAM of one robot in its own frame: ``(keyframe poses (T,3), landmarks (M,2) NaN unseen)``.

    Same keyframe motion (eq. 4-7) and measurements (eq. 9-13) as the smoothers, known
    association, landmarks initialised at first sighting, innovations beyond ``gate``
    (chi2, 2 dof) rejected. ``pad = (T, S, K)`` pads keyframes, observations per keyframe and
    observation rows so that several robots share one compile.
    """
    T = int(meas.num_poses[robot])
    M = meas.num_points
    rows = np.flatnonzero(meas.lm_robot == robot)
    kf = meas.lm_pose[rows]
    order = np.argsort(kf, kind="stable")
    rows, kf = rows[order], kf[order]
    counts = np.bincount(kf, minlength=T)
    S = max(1, int(counts.max()) if counts.size else 1)
    Tp, Sp, Kp = (T, S, rows.size) if pad is None else pad
    if Tp < T or Sp < S or Kp < rows.size:
        raise ValueError("ekf_slam: pad smaller than the robot's data")
    idx = np.full((Tp, Sp), -1)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(rows.size) - start[kf]
    idx[kf, slot] = np.arange(rows.size)
    extra = Kp - rows.size
    r = np.concatenate([meas.lm_range[rows], np.ones(extra)])
    b = np.concatenate([meas.lm_bearing[rows], np.zeros(extra)])
    pt = np.concatenate([meas.lm_point[rows], np.zeros(extra, int)])
    z = cartesian_observation(jnp.asarray(r), jnp.asarray(b))
    R = observation_covariance(jnp.asarray(r), jnp.asarray(b), noise.sigma_r, noise.sigma_beta)
    u = np.concatenate([meas.controls[robot], np.zeros((Tp - T, 3))])
    dt = np.concatenate([meas.dt[robot], np.ones(Tp - T)])
    n = 3 + 2 * M
    poses, x, P, used = _ekf_scan_jit(jnp.zeros(n), jnp.zeros((n, n)), jnp.asarray(u), jnp.asarray(dt),
                                      noise.motion, jnp.asarray(idx), jnp.asarray(pt), z, R, gate)
    lms = np.asarray(x[3:]).reshape(M, 2).copy()
    seen = np.zeros(M, bool)
    seen[np.unique(meas.lm_point[rows])] = True
    lms[~seen] = np.nan
    return np.asarray(poses)[:T], lms


_MC_EKF: dict = {}


def _mc_ekf_pad(meas: TeamMeasurements):
    """``(T, V)``: keyframes and slots per epoch shared by every robot (one compile)."""
    V = [np.bincount(meas.lm_pose[meas.lm_robot == i], minlength=1).max(initial=1)
         for i in range(meas.num_robots)]
    return int(max(meas.num_poses)), int(max(V))


def ekf_slam_montecarlo(meas: TeamMeasurements, robot: int, noise: NoiseParams, fej: bool = False,
                        pad=None):
    """One robot through :func:`jaxsam.montecarlo.ekf.ekf_slam` (EKF or FEJ-EKF, no gating).

    Epochs are the robot's keyframes; increments and their body-frame covariance come from
    the same equivalent controls and noise as the smoothers (eq. 4-7), observations are the
    keyframe-compensated ones with eq. 11 covariances. The first row of each landmark is
    flagged as its first sighting; other rows of that epoch are updates after it
    (:func:`jaxsam.montecarlo.ekf.repeat_slots`), so no row is dropped. ``pad = (T, V)``
    pads epochs (zero motion) and slots so that robots share one compile.
    Returns ``(keyframe poses (T, 3), landmarks (M, 2) NaN where unseen)``.
    """
    from ..horizontal.motion import motion_covariance_body
    from ..montecarlo import ekf as mc_ekf
    from ..montecarlo.scenarios import SlamLayout, SlamTrial

    T, M = int(meas.num_poses[robot]), meas.num_points
    rows = np.flatnonzero((meas.lm_robot == robot) & (meas.lm_pose >= 1))
    rows = rows[np.argsort(meas.lm_pose[rows], kind="stable")]
    ep, lm = meas.lm_pose[rows], meas.lm_point[rows]
    first_ep = np.full(M, T)
    np.minimum.at(first_ep, lm, ep)
    _, first_row = np.unique(lm, return_index=True)
    is_first = np.zeros(rows.size, bool)
    is_first[first_row] = True
    counts = np.bincount(ep, minlength=T)
    V = max(1, int(counts.max()))
    Tp, Vp = (T, V) if pad is None else pad
    if Tp < T or Vp < V:
        raise ValueError("ekf_slam_montecarlo: pad smaller than the robot's data")
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(rows.size) - start[ep]
    slot_obs = np.zeros((Tp, Vp), np.int32)
    slot_mask = np.zeros((Tp, Vp), bool)
    slot_first = np.zeros((Tp, Vp), bool)
    slot_obs[ep, slot] = np.arange(rows.size)
    slot_mask[ep, slot] = True
    slot_first[ep, slot] = is_first
    layout = SlamLayout(jnp.zeros(3), jnp.zeros((M, 2)), ep.astype(np.int32), lm.astype(np.int32),
                        slot_obs, slot_mask, slot_first, first_ep, 1.0)
    u = jnp.asarray(np.concatenate([meas.controls[robot], np.zeros((Tp - T, 3))]))
    dt = jnp.asarray(np.concatenate([meas.dt[robot], np.ones(Tp - T)]))
    inc = body_increment(u, dt)
    cov = jax.vmap(motion_covariance_body, in_axes=(0, 0, None))(u, dt, noise.motion)
    r, b = jnp.asarray(meas.lm_range[rows]), jnp.asarray(meas.lm_bearing[rows])
    trial = SlamTrial(jnp.zeros((Tp, 3)), inc, cov, cartesian_observation(r, b),
                      observation_covariance(r, b, noise.sigma_r, noise.sigma_beta))
    if fej not in _MC_EKF:
        _MC_EKF[fej] = jax.jit(lambda lay, tr: mc_ekf.ekf_slam(lay, tr, fej))
    final, out = _MC_EKF[fej](layout, trial)
    poses = np.concatenate([np.zeros((1, 3)), np.asarray(out["pose"])])[:T]
    lms = np.asarray(final.mean[3:]).reshape(M, 2).copy()
    lms[first_ep >= T] = np.nan
    return poses, lms


def ekf_pad(meas: TeamMeasurements):
    """``(T, S, K)`` padding that lets every robot of ``meas`` share one EKF compile."""
    N = meas.num_robots
    per_kf = [np.bincount(meas.lm_pose[meas.lm_robot == i], minlength=1).max(initial=1) for i in range(N)]
    n_obs = [int((meas.lm_robot == i).sum()) for i in range(N)]
    return int(max(meas.num_poses)), int(max(per_kf)), max(max(n_obs), 1)


# --------------------------------------------------------------------------- metrics

def ate(est_xy, gt_xy):
    """ATE: RMS position error after the least-squares SE(2) alignment; ``(rmse, T)``."""
    ok = np.isfinite(gt_xy[:, 0]) & np.isfinite(est_xy[:, 0])
    if ok.sum() < 3:
        return None, None
    Tf = np.asarray(umeyama_se2(est_xy[ok], gt_xy[ok]))
    al = np.asarray(transform_point(jnp.asarray(Tf), jnp.asarray(est_xy[ok])))
    return float(np.sqrt(np.mean(np.sum((al - gt_xy[ok]) ** 2, 1)))), Tf


def _landmark_rmse(lms, truth, Tf):
    if Tf is None:
        return None
    ok = np.isfinite(lms[:, 0]) & np.isfinite(truth[:, 0])
    if not ok.any():
        return None
    al = np.asarray(transform_point(jnp.asarray(Tf), jnp.asarray(lms[ok])))
    return float(np.sqrt(np.mean(np.sum((al - truth[ok]) ** 2, 1))))


# --------------------------------------------------------------------------- solving

def _solver(linear: str, problem=None):
    """Levenberg-Marquardt (60 iterations) with the chosen linear solver.

    ``auto``: the chain + Schur solver (a robot's own SAM: one chain, a border of landmarks)
    unless its border Schur complement is expensive, as with the rendezvous of five robots,
    then matrix-free PCG (:func:`jaxsam.experiments.solve.make_solver` with no dense range).
    """
    from .solve import make_solver

    if linear not in ("auto", "dense", "chain", "pcg"):
        raise ValueError(f"mrclam: unknown linear solver {linear!r} (dense, chain, pcg, auto)")
    return make_solver("lm", 60, linear, problem, dense_max=0)


def _padded(tp, pad):
    """Pad ``tp`` to the static structure ``pad = (num_poses, num_points, group sizes)``."""
    if pad is None or len(pad[2]) != len(tp.problem.groups):
        return tp
    prob, init = pad_problem(tp.problem, tp.init, *pad)
    return tp._replace(problem=prob, init=init)


def _points(tp, sol, M):
    pts = np.full((M, 2), np.nan)
    pts[tp.landmark_ids] = np.asarray(sol.values.points)[:len(tp.landmark_ids)]
    return pts


_COMPILED: dict = {}


def solve_timed(problem, values, solver):
    """:func:`jaxsam.horizontal.solver.solve` with XLA compilation timed apart.

    Compiled solves are cached by problem structure (shapes and static fields), so robots
    and passes of one structure compile once. Returns ``(solution, run_s, compile_s)``.
    """
    values = check_values(problem, values)
    leaves, tree = jax.tree.flatten((problem, values, solver))
    key = (tree, tuple((np.shape(x), str(getattr(x, "dtype", type(x)))) for x in leaves))
    compile_s = 0.0
    if key not in _COMPILED:
        t = time.perf_counter()
        _COMPILED[key] = _solve_jit.lower(problem, values, solver).compile()
        compile_s = time.perf_counter() - t
    t = time.perf_counter()
    sol = _COMPILED[key](problem, values, solver)
    jax.block_until_ready(sol.values)
    return sol, time.perf_counter() - t, compile_s


def _solve_gated(meas, noise, robots, solver, *, poses_local=None, anchors0=None, lm_weight=None,
                 rdv_weight=None, gate=CHI2_2_999, passes=2, rebuild=None, pad=None, rdv_sigmas=None):
    """Solve, mask chi2 outliers, solve again; returns (tp, solution, lm_w, rdv_w, seconds, meas).

    ``pad``: optional static structure (see :func:`pad_problem`) so that problems of several
    robots share one compiled solve.
    """
    t_total = c_total = 0.0
    tp = _padded(team_problem(meas, noise, robots, lm_weight=lm_weight, rdv_weight=rdv_weight,
                              poses_local=poses_local, anchors0=anchors0, rdv_sigmas=rdv_sigmas), pad)
    lmw = np.ones(len(meas.lm_robot)) if lm_weight is None else np.asarray(lm_weight, float).copy()
    rdw = np.ones(len(meas.rdv_robot_a)) if rdv_weight is None else np.asarray(rdv_weight, float).copy()
    sol = None
    for p in range(passes):
        slv = _solver(solver, tp.problem) if isinstance(solver, str) else solver
        sol, run_s, comp_s = solve_timed(tp.problem, tp.init, slv)
        t_total += run_s
        c_total += comp_s
        if p == passes - 1:
            break
        if rebuild is not None:
            meas = rebuild(tp, sol)
        lc, rc = measurement_chi2(tp, sol.values, meas)
        lmw = np.where(np.isfinite(lc) & (lc > gate), 0.0, lmw)
        rdw = np.where(np.isfinite(rc) & (rc > gate), 0.0, rdw)
        poses_l = _local_poses(tp, sol)
        anchors = np.asarray(sol.values.poses[np.asarray(tp.anchors)]) if tp.anchors else None
        pts = _points(tp, sol, meas.num_points)
        full_local = [None] * meas.num_robots
        for r, pl in zip(tp.robots, poses_l):
            full_local[r] = pl
        try:
            tp_new = team_problem(meas, noise, robots, lm_weight=lmw, rdv_weight=rdw,
                                  poses_local=full_local, anchors0=anchors, points0=pts,
                                  rdv_sigmas=rdv_sigmas)
        except ValueError as e:  # gating cut a robot off: keep its rows rather than lose it
            if "cannot be aligned" not in str(e):
                raise
            _log("      gating would disconnect a robot: outlier masking skipped for this pass")
            lmw = np.ones_like(lmw) if lm_weight is None else np.asarray(lm_weight, float).copy()
            rdw = np.ones_like(rdw) if rdv_weight is None else np.asarray(rdv_weight, float).copy()
            tp_new = team_problem(meas, noise, robots, lm_weight=lmw, rdv_weight=rdw,
                                  poses_local=full_local, anchors0=anchors, points0=pts,
                                  rdv_sigmas=rdv_sigmas)
        tp = _padded(tp_new, pad)
    return tp, sol, lmw, rdw, t_total, meas, c_total


def _local_poses(tp, sol):
    """Per robot of the problem, its keyframes in its own frame."""
    return [np.asarray(sol.values.poses[s]) for s in tp.pose_slices]


def _world_poses(tp, sol):
    out = []
    for i, s in enumerate(tp.pose_slices):
        p = sol.values.poses[s]
        if tp.anchors:
            p = compose(sol.values.poses[tp.anchors[i]][None], p)
        out.append(np.asarray(p))
    return out


# --------------------------------------------------------------------------- figures

def _figures(out: Path, ds, P, results, gt_kf, csam_world, csam_lms, T_joint):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
    _save(fig, out / "mrclam_csam_map.png")
    plt.close(fig)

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
    _save(fig, out / "mrclam_trajectories.png")
    plt.close(fig)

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
    _save(fig, out / "mrclam_ate.png")
    plt.close(fig)


def _save(fig, path: Path):
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".png")
    os.close(fd)
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)


def _write_json(path: Path, obj):
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".json")
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f, indent=2, default=float)
    os.replace(tmp, path)


# --------------------------------------------------------------------------- CLI

def add_arguments(parser: argparse.ArgumentParser) -> None:
    default = default_data_root() / "mrclam" / "MRCLAM_Dataset6"
    parser.add_argument("dataset", nargs="?", default=str(default),
                        help=f"MR.CLAM data set folder (default {default})")
    parser.add_argument("--out", default="out/mrclam", help="output folder for PNGs and metrics.json")
    parser.add_argument("--rate", type=float, default=0.25,
                        help="keyframe rate in Hz (default 0.25: one keyframe per 4 s; the dense "
                        "solver is O(n^3) in n = 3 x keyframes + 2 x landmarks)")
    parser.add_argument("--t-max", type=float, default=None,
                        help="only use the first T_MAX seconds of the data set (default: all)")
    parser.add_argument("--robots", type=int, nargs="+", default=None,
                        help="robot subjects to use (default: all with odometry)")
    parser.add_argument("--train-fraction", type=float, default=0.2,
                        help="fraction of each robot's keyframes whose ground truth sets the noise")
    parser.add_argument("--linear-solver", choices=("auto", "dense", "chain", "pcg"), default="auto",
                        help="linear solver of the Levenberg-Marquardt step: dense Cholesky, chain "
                        "(block-tridiagonal pose chains + dense Schur border, ChainSchur), pcg "
                        "(matrix-free conjugate gradients, BlockJacobiPCG); auto: chain, or pcg when "
                        "the chain's border is expensive (the five-robot rendezvous)")
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")


def run(args) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    _log(f"[1/6] loading {args.dataset}")
    ds = load_mrclam(args.dataset, robots=args.robots)
    P = prepare(ds, args.rate, args.t_max)
    N = len(P["robots"])
    T = [len(t) for t in P["kf_t"]]
    meas = team_measurements(P)
    _log(f"      {N} robots, {sum(T)} keyframes at {args.rate} Hz, {len(meas.lm_robot)} landmark "
         f"and {len(meas.rdv_robot_a)} robot-robot measurements, spurious dropped "
         f"{sum(ds.spurious.values())}")
    gt_kf = [groundtruth_at(r.groundtruth, kt) for r, kt in zip(ds.robots, P["kf_t"])]
    has_gt = [bool(np.isfinite(g[:, 0]).sum() >= 3) for g in gt_kf]
    for s, h in zip(P["robots"], has_gt):
        if not h:
            _log(f"      robot {s}: no ground truth: estimated, reported without ATE")

    _log(f"[2/6] noise from ground truth (first {args.train_fraction:.0%} of each robot)")
    noise, noise_rep = estimate_noise(ds, P, args.train_fraction)
    solver = args.linear_solver
    if noise is None:
        _log("      no ground truth: noise from the residuals of a first solve")
        base = [NoiseParams(*(jnp.asarray(x) for x in (0.05, 0.01, 0.1, 0.1, 0.05)))] * N
        tp0 = team_problem(meas, base)
        s0, _, _ = solve_timed(tp0.problem, tp0.init, _solver(solver, tp0.problem))
        g_m = [g for g in tp0.problem.groups if g.kind == "between"]
        g_o = [g for g in tp0.problem.groups if g.kind != "between"]
        def _scale(gs):  # noqa: E306
            c = sum(float(jnp.sum(g.whitened(s0.values.poses, s0.values.points) ** 2)) for g in gs)
            m = sum(g.size * g.dim for g in gs)
            return np.sqrt(c / max(m, 1))
        noise = _scaled_noise(base, _scale(g_m), _scale(g_o))
        noise_rep = {"source": "residuals of a first solve (variance-component scaling of "
                               "0.05 m/s, 0.01 m/s, 0.1 rad/s, 0.1 m, 0.05 rad)"}
    for s in P["robots"]:
        if str(s) in noise_rep:
            f = noise_rep[str(s)]
            _log(f"      robot {s}: sigma_v {f['sigma_v']:.4f} m/s, vlat {f['sigma_vlat']:.4f} m/s, "
                 f"omega {f['sigma_omega']:.4f} rad/s, r {f['sigma_r']:.4f} m, beta {f['sigma_beta']:.4f} rad")

    results = {k: {"poses": [None] * N, "lms": [None] * N, "ate": [None] * N, "align": [None] * N,
                   "lm_rmse": [None] * N} for k in ("dead_reckoning", "single_sam", "ekf", "ekf_gated", "csam")}
    solve_s = {"single_sam": {}, "ekf": {}}
    compile_s = {"single_sam": 0.0, "ekf": 0.0, "csam": 0.0}
    truth = ds.landmark_truth

    def score(name, i, poses, lms):
        results[name]["poses"][i] = poses
        results[name]["lms"][i] = lms
        a, Tf = ate(poses[:, :2], gt_kf[i][:, :2]) if has_gt[i] else (None, None)
        results[name]["ate"][i] = a
        results[name]["align"][i] = Tf
        if lms is not None:
            results[name]["lm_rmse"][i] = _landmark_rmse(lms, truth, Tf)

    for i in range(N):
        score("dead_reckoning", i, P["kf_local"][i], None)

    _log("[3/6] each robot's own SAM")
    single_local = [None] * N
    single_maps = [None] * N
    n_obs = [int((meas.lm_robot == i).sum()) for i in range(N)]
    pad = (max(T), meas.num_points, (max(T) - 1, max(n_obs)))  # one compile for every robot
    for i, s in enumerate(P["robots"]):
        tp, sol, _, _, sec, _, comp = _solve_gated(meas, noise, [i], solver, pad=pad)
        solve_s["single_sam"][str(s)] = sec
        compile_s["single_sam"] += comp
        poses = np.asarray(sol.values.poses)[:T[i]]
        lms = _points(tp, sol, meas.num_points)
        single_local[i], single_maps[i] = poses, lms
        score("single_sam", i, poses, lms)
        _log(f"      robot {s}: {T[i]} keyframes, {int(sol.iterations)} LM iterations, "
             f"{sec:.2f} s, ATE {results['single_sam']['ate'][i]}")

    _log("[4/6] EKF SLAM per robot")
    pad_e = ekf_pad(meas)
    pad_m = _mc_ekf_pad(meas)
    for i, s in enumerate(P["robots"]):
        t = time.perf_counter()
        poses, lms = ekf_slam_montecarlo(meas, i, noise[i], pad=pad_m)
        sec = time.perf_counter() - t
        if i == 0:  # first call compiles: run again for the time
            compile_s["ekf"] = sec
            t = time.perf_counter()
            ekf_slam_montecarlo(meas, i, noise[i], pad=pad_m)
            sec = time.perf_counter() - t
            compile_s["ekf"] -= sec
        solve_s["ekf"][str(s)] = sec
        pg, lg = ekf_slam(meas, i, noise[i], pad=pad_e)
        score("ekf_gated", i, pg, lg)
        score("ekf", i, poses, lms)
        _log(f"      robot {s}: ATE {results['ekf']['ate'][i]} (chi2-gated EKF {results['ekf_gated']['ate'][i]})")

    _log(f"[5/6] joint C-SAM of {N} robots (n = {3 * (sum(T) + N) + 2 * meas.num_points} variables)")
    anchors0 = anchors_from_landmarks(meas, single_local, maps_local=single_maps)
    rdv_sigmas = None
    if "rendezvous" in noise_rep:
        rdv_sigmas = (noise_rep["rendezvous"]["sigma_r"], noise_rep["rendezvous"]["sigma_beta"])
        _log(f"      rendezvous noise from ground truth: sigma_r {rdv_sigmas[0]:.4f} m, "
             f"sigma_beta {rdv_sigmas[1]:.4f} rad")

    def rebuild(tp, sol):
        heads = [w[:, 2] for w in _world_poses(tp, sol)]
        return team_measurements(P, heads)

    if N > 1:
        heads0 = [single_local[i][:, 2] + anchors0[i, 2] for i in range(N)]  # own SAM + anchors
        meas = team_measurements(P, heads0)
        tp, sol, lmw, rdw, sec, meas_c, comp = _solve_gated(
            meas, noise, None, solver, poses_local=single_local, anchors0=anchors0, rebuild=rebuild,
            rdv_sigmas=rdv_sigmas)
        solve_s["csam"] = sec
        compile_s["csam"] = comp
        world = _world_poses(tp, sol)
        csam_lms = _points(tp, sol, meas.num_points)
        _log(f"      {int(sol.iterations)} LM iterations, {sec:.1f} s, status {int(sol.status)}, "
             f"masked {int((lmw == 0).sum())} landmark and {int((rdw == 0).sum())} rendezvous rows")
    else:
        world, csam_lms, lmw, rdw = [single_local[0]], single_maps[0], np.ones(0), np.ones(0)
        solve_s["csam"] = solve_s["single_sam"][str(P["robots"][0])]
    for i in range(N):
        score("csam", i, world[i], csam_lms)
    # one alignment of the whole team (common frame) for the map
    gt_all = np.concatenate([g[:, :2] for g, h in zip(gt_kf, has_gt) if h]) if any(has_gt) else None
    T_joint = None
    ate_joint = None
    if gt_all is not None:
        est_all = np.concatenate([w[:, :2] for w, h in zip(world, has_gt) if h])
        ate_joint, T_joint = ate(est_all, gt_all)

    _log("[6/6] metrics and figures")
    names = [str(s) for s in P["robots"]]

    def per_robot(name):
        return {n: results[name]["ate"][i] for i, n in enumerate(names)}

    lm_rmse = {"csam": _landmark_rmse(csam_lms, truth, T_joint),
               "single_sam": {n: results["single_sam"]["lm_rmse"][i] for i, n in enumerate(names)},
               "ekf": {n: results["ekf"]["lm_rmse"][i] for i, n in enumerate(names)},
               "ekf_gated": {n: results["ekf_gated"]["lm_rmse"][i] for i, n in enumerate(names)}}
    metrics = {
        "dataset": str(ds.path),
        "ate_dead_reckoning": per_robot("dead_reckoning"),
        "ate_single_sam": per_robot("single_sam"),
        "ate_ekf": per_robot("ekf"),
        "ate_csam": per_robot("csam"),
        "ate_ekf_gated": per_robot("ekf_gated"),
        "ate_csam_joint_alignment": ate_joint,
        "landmark_rmse": lm_rmse,
        "solve_s": solve_s,
        "compile_s": compile_s,
        "robots_without_ground_truth": [n for n, h in zip(names, has_gt) if not h],
        "noise": noise_rep,
        "setup": {
            "keyframe_rate_hz": args.rate, "keyframes": dict(zip(names, T)),
            "t_max": args.t_max, "linear_solver": args.linear_solver,
            "landmark_measurements": int(len(meas.lm_robot)),
            "rendezvous_measurements": int(len(meas.rdv_robot_a)),
            "spurious_dropped": {str(k): v for k, v in ds.spurious.items()},
            "dropped_outside_keyframe_window": int(P["dropped_outside"]),
            "masked_outliers_csam": {"landmark": int((lmw == 0).sum()), "rendezvous": int((rdw == 0).sum())},
            "time_offsets": "measurement attached to the nearest keyframe of the observer (and of the "
                            "observed robot for rendezvous); the odometry motion between keyframe and "
                            "measurement time is compensated on both sides",
            "ate": "RMS keyframe position error after per-robot least-squares SE(2) alignment "
                   "(Umeyama/Horn, no scale)",
            "total_s": time.perf_counter() - t_start,
        },
        "targets": {},
    }
    ok_single = all(metrics["ate_csam"][n] < metrics["ate_single_sam"][n]
                    for n, h in zip(names, has_gt) if h)
    ok_ekf = all(metrics["ate_csam"][n] < metrics["ate_ekf"][n] for n, h in zip(names, has_gt) if h)
    metrics["targets"] = {"csam_below_single_sam_every_robot": bool(ok_single),
                          "csam_below_ekf_every_robot": bool(ok_ekf)}
    write_metrics(out, metrics)
    if not args.no_figures:
        _figures(out, ds, P, results, gt_kf, world, csam_lms, T_joint)
    for n in names:
        f = lambda v: "  n/a " if v is None else f"{v:6.3f}"  # noqa: E731
        _log(f"      robot {n}: ATE DR {f(metrics['ate_dead_reckoning'][n])}  SAM "
             f"{f(metrics['ate_single_sam'][n])}  EKF {f(metrics['ate_ekf'][n])}  C-SAM "
             f"{f(metrics['ate_csam'][n])} m")
    _log(f"done in {time.perf_counter() - t_start:.1f} s: {out / 'metrics.json'}")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="jaxsam mrclam", description=__doc__.splitlines()[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())

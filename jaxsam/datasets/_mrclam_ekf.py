"""EKF SLAM of one MR.CLAM robot over its keyframes (the third EKF SLAM of jaxsam).

Moved unchanged from ``jaxsam/experiments/mrclam.py``; it is to be merged into
:mod:`jaxsam.montecarlo.ekf` (one EKF SLAM, gating as an option; issue 17).

- :func:`ekf_slam`: a chi2-gated EKF SLAM (``lax.scan``), known association;
- :func:`ekf_slam_montecarlo`: one robot through :func:`jaxsam.montecarlo.ekf.ekf_slam`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import transform_point, wrap_angle
from ..horizontal.csam import NoiseParams
from ..horizontal.motion import body_increment, motion_covariance, predict
from ..horizontal.observation import cartesian_observation, observation_covariance, observe_point
from ..horizontal.team import TeamMeasurements

__all__ = ["ekf_slam", "ekf_slam_montecarlo", "ekf_pad", "mc_ekf_pad"]

CHI2_2_999 = 13.815510557964274  # 0.999 quantile of chi2 with 2 dof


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


def mc_ekf_pad(meas: TeamMeasurements):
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
    if rows.size == 0:  # a robot that saw nothing: one masked dummy row (no empty gathers)
        ep, lm = np.zeros(1, int), np.zeros(1, int)
    layout = SlamLayout(jnp.zeros(3), jnp.zeros((M, 2)), ep.astype(np.int32), lm.astype(np.int32),
                        slot_obs, slot_mask, slot_first, first_ep, 1.0)
    u = jnp.asarray(np.concatenate([meas.controls[robot], np.zeros((Tp - T, 3))]))
    dt = jnp.asarray(np.concatenate([meas.dt[robot], np.ones(Tp - T)]))
    inc = body_increment(u, dt)
    cov = jax.vmap(motion_covariance_body, in_axes=(0, 0, None))(u, dt, noise.motion)
    r, b = jnp.asarray(meas.lm_range[rows]), jnp.asarray(meas.lm_bearing[rows])
    if rows.size == 0:
        r, b = jnp.ones(1), jnp.zeros(1)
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

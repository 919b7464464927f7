"""EKF SLAM of one MR.CLAM robot over its keyframes, through the one EKF SLAM of jaxsam
(:func:`jaxsam.montecarlo.ekf.ekf_slam`, chi2 gating as an option).

- :func:`ekf_slam_montecarlo`: the plain EKF (or FEJ-EKF), ``jaxsam mrclam``'s ``ekf``;
- :func:`ekf_slam`: the chi2-gated EKF, ``ekf_gated``, with the first keyframe's rows too.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..horizontal.csam import NoiseParams
from ..horizontal.motion import body_increment
from ..horizontal.observation import cartesian_observation, observation_covariance
from ..horizontal.team import TeamMeasurements

__all__ = ["ekf_slam", "ekf_slam_montecarlo", "ekf_pad", "mc_ekf_pad"]

_MC_EKF: dict = {}


def mc_ekf_pad(meas: TeamMeasurements):
    """``(T, V)``: keyframes and slots per epoch shared by every robot (one compile)."""
    V = [np.bincount(meas.lm_pose[meas.lm_robot == i], minlength=1).max(initial=1)
         for i in range(meas.num_robots)]
    return int(max(meas.num_poses)), int(max(V))


def ekf_pad(meas: TeamMeasurements):
    """``(T, V, K)``: :func:`mc_ekf_pad` and the observation rows of the robot with the most,
    so that every robot shares one compile of :func:`ekf_slam`."""
    return (*mc_ekf_pad(meas), max(1, max(int((meas.lm_robot == i).sum()) for i in range(meas.num_robots))))


def ekf_slam_montecarlo(meas: TeamMeasurements, robot: int, noise: NoiseParams, fej: bool = False,
                        pad=None, gate: float | None = None, keyframe0: bool = False, sequential: bool = False):
    """One robot through :func:`jaxsam.montecarlo.ekf.ekf_slam` (EKF or FEJ-EKF).

    Epochs are the robot's keyframes; increments and their body-frame covariance come from
    the same equivalent controls and noise as the smoothers (eq. 4-7), observations are the
    keyframe-compensated ones with eq. 11 covariances. The first row of each landmark is
    flagged as its first sighting; other rows of that epoch are updates after it
    (:func:`jaxsam.montecarlo.ekf.repeat_slots`), so no row is dropped. ``gate``: chi2
    gating of the re-observations (None: off). ``keyframe0``: use the first keyframe's rows
    too (through an extra first epoch of zero motion; without it the filter starts at the
    second keyframe). ``sequential``: one observation at a time, in time order (see
    :func:`jaxsam.montecarlo.ekf.ekf_slam`). ``pad = (T, V)`` or ``(T, V, K)`` pads epochs
    (zero motion), slots and observation rows so that robots share one compile.
    Returns ``(keyframe poses (T, 3), landmarks (M, 2) NaN where unseen)``.
    """
    from ..horizontal.motion import motion_covariance_body
    from ..montecarlo import ekf as mc_ekf
    from ..montecarlo.scenarios import SlamLayout, SlamTrial

    T, M = int(meas.num_poses[robot]), meas.num_points
    s0 = int(keyframe0)                                  # keyframe k is epoch k + s0
    rows = np.flatnonzero((meas.lm_robot == robot) & (meas.lm_pose >= 1 - s0))
    rows = rows[np.argsort(meas.lm_pose[rows], kind="stable")]
    ep, lm = meas.lm_pose[rows] + s0, meas.lm_point[rows]
    first_ep = np.full(M, T + s0)
    np.minimum.at(first_ep, lm, ep)
    _, first_row = np.unique(lm, return_index=True)
    is_first = np.zeros(rows.size, bool)
    is_first[first_row] = True
    counts = np.bincount(ep, minlength=T + s0)
    V = max(1, int(counts.max()))
    Tp, Vp, Kp = (T, V, rows.size) if pad is None else (*pad[:2], pad[2] if len(pad) > 2 else rows.size)
    if Tp < T or Vp < V or Kp < rows.size:
        raise ValueError("ekf_slam_montecarlo: pad smaller than the robot's data")
    Tp += s0
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(rows.size) - start[ep]
    slot_obs = np.zeros((Tp, Vp), np.int32)
    slot_mask = np.zeros((Tp, Vp), bool)
    slot_first = np.zeros((Tp, Vp), bool)
    slot_obs[ep, slot] = np.arange(rows.size)
    slot_mask[ep, slot] = True
    slot_first[ep, slot] = is_first
    extra = max(Kp, 1) - rows.size       # padding rows no slot refers to (a robot that saw nothing: one)
    ep, lm = np.concatenate([ep, np.zeros(extra, int)]), np.concatenate([lm, np.zeros(extra, int)])
    layout = SlamLayout(jnp.zeros(3), jnp.zeros((M, 2)), ep.astype(np.int32), lm.astype(np.int32),
                        slot_obs, slot_mask, slot_first, first_ep, 1.0)
    # keyframe0: a first increment of zero duration (no motion, no noise) to the first keyframe
    u = jnp.asarray(np.concatenate([np.zeros((s0, 3)), meas.controls[robot], np.zeros((Tp - s0 - T, 3))]))
    dt = jnp.asarray(np.concatenate([np.zeros(s0), meas.dt[robot], np.ones(Tp - s0 - T)]))
    inc = body_increment(u, dt)
    cov = jax.vmap(motion_covariance_body, in_axes=(0, 0, None))(u, dt, noise.motion)
    r = jnp.asarray(np.concatenate([meas.lm_range[rows], np.ones(extra)]))
    b = jnp.asarray(np.concatenate([meas.lm_bearing[rows], np.zeros(extra)]))
    trial = SlamTrial(jnp.zeros((Tp, 3)), inc, cov, cartesian_observation(r, b),
                      observation_covariance(r, b, noise.sigma_r, noise.sigma_beta))
    key = (fej, gate is not None, sequential)
    if key not in _MC_EKF:
        gated = gate is not None
        _MC_EKF[key] = jax.jit(lambda lay, tr, g: mc_ekf.ekf_slam(lay, tr, fej, gate=g if gated else None,
                                                                  sequential=sequential))
    final, out = _MC_EKF[key](layout, trial, 0.0 if gate is None else float(gate))
    poses = np.concatenate([np.zeros((1, 3)), np.asarray(out["pose"])])[s0:T + s0]
    lms = np.asarray(final.mean[3:]).reshape(M, 2).copy()
    lms[first_ep >= T + s0] = np.nan
    return poses, lms


def ekf_slam(meas: TeamMeasurements, robot: int, noise: NoiseParams, gate: float | None = None, pad=None):
    """The chi2-gated EKF SLAM of one robot in its own frame: ``(keyframe poses (T, 3),
    landmarks (M, 2) NaN unseen)``. Same keyframe motion (eq. 4-7) and measurements (eq.
    9-13) as the smoothers, known association, landmarks initialised at first sighting,
    re-observations whose innovation is beyond ``gate`` (chi2, 2 dof; default the 0.999
    quantile, :func:`jaxsam.montecarlo.chi2.chi2_ppf`) left out; every keyframe's rows, the
    first one's included, one at a time in time order (:func:`ekf_slam_montecarlo` with
    ``keyframe0`` and ``sequential``). ``pad``:
    :func:`ekf_pad` (one compile for every robot)."""
    from ..montecarlo.chi2 import chi2_ppf

    gate = chi2_ppf(0.999, 2) if gate is None else gate
    return ekf_slam_montecarlo(meas, robot, noise, pad=pad, gate=gate, keyframe0=True, sequential=True)

"""Consistency and accuracy metrics: NEES, ANEES with chi-square bounds, NIS, ATE, RPE.

NEES of an estimate ``xhat`` with covariance ``P`` of the true ``x``:
``e^T P^-1 e`` with ``e = x - xhat`` (heading difference wrapped): 3 dof for a pose
``[x, y, psi]``, 2 for a landmark. ANEES = mean over ``N`` runs at one time step; for a
consistent estimator it lies inside :func:`jaxsam.montecarlo.chi2.anees_bounds` with
probability 0.95 (Bar-Shalom et al. 2001; Bailey et al. 2006). NIS = ``nu^T S^-1 nu``
of a filter's innovations (dof = 2 x observations used).

ATE: root mean square of the position error over the evaluated steps (no alignment: every
estimator knows the first pose). RPE: root mean square of the error of consecutive-pose
increments, translation (m) and rotation (rad).
"""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import between, wrap_angle
from .chi2 import anees_bounds

__all__ = ["pose_error", "pose_nees", "point_nees", "ate", "rpe", "anees", "fraction_inside",
           "consistency_summary", "align_se2", "aligned_rmse", "relative_error", "chi2_by_group",
           "chi2_per_dof_bounds", "estimator_metrics", "filtering_errors"]


def pose_error(truth, est):
    """``truth - est`` with the heading wrapped; ``(..., 3)``."""
    e = truth - est
    return e.at[..., 2].set(wrap_angle(e[..., 2]))


def _quad2(e, P):
    """``e^T P^-1 e`` for 2x2 ``P`` in closed form (batched LAPACK calls are slow on CPU)."""
    a, b, c = P[..., 0, 0], 0.5 * (P[..., 0, 1] + P[..., 1, 0]), P[..., 1, 1]
    det = a * c - b * b
    return (c * e[..., 0] ** 2 - 2 * b * e[..., 0] * e[..., 1] + a * e[..., 1] ** 2) / det


def _quad3(e, P):
    """``e^T P^-1 e`` for symmetric 3x3 ``P`` by the adjugate."""
    P = 0.5 * (P + jnp.swapaxes(P, -1, -2))
    a, b, c = P[..., 0, 0], P[..., 0, 1], P[..., 0, 2]
    d, f, i = P[..., 1, 1], P[..., 1, 2], P[..., 2, 2]
    A = d * i - f * f
    B = c * f - b * i
    C = b * f - c * d
    D = a * i - c * c
    E = b * c - a * f
    F = a * d - b * b
    det = a * A + b * B + c * C
    x, y, z = e[..., 0], e[..., 1], e[..., 2]
    q = A * x * x + D * y * y + F * z * z + 2 * (B * x * y + C * x * z + E * y * z)
    return q / det


def pose_nees(truth, est, cov):
    """Pose NEES (3 dof), any leading axes."""
    return _quad3(pose_error(truth, est), cov)


def point_nees(truth, est, cov, valid=None):
    """Landmark NEES (2 dof each) ``(..., M)``; NaN where ``valid`` is False."""
    e = truth - est
    if valid is not None:
        cov = jnp.where(valid[..., None, None], cov, jnp.broadcast_to(jnp.eye(2), cov.shape))
    n = _quad2(e, cov)
    return n if valid is None else jnp.where(valid, n, jnp.nan)


def ate(truth, est):
    """Root mean square position error (m) over the leading axis of ``(T, 3)`` poses."""
    d = truth[..., :2] - est[..., :2]
    return jnp.sqrt(jnp.mean(jnp.sum(d * d, -1), -1))


def rpe(truth, est):
    """``(translation RMS (m), rotation RMS (rad))`` of consecutive increments of ``(T, 3)``."""
    dt = between(truth[:-1], truth[1:])
    de = between(est[:-1], est[1:])
    e = pose_error(dt, de)
    return jnp.sqrt(jnp.mean(jnp.sum(e[:, :2] ** 2, -1))), jnp.sqrt(jnp.mean(e[:, 2] ** 2))


def anees(nees):
    """ANEES per step: mean over runs (axis 0), ignoring NaN; numpy."""
    with warnings.catch_warnings():   # all-NaN columns (nothing mapped yet) give NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(np.asarray(nees), axis=0)


def fraction_inside(values, lower, upper):
    """Fraction of the finite ``values`` inside ``[lower, upper]`` (numpy arrays broadcast)."""
    v = np.asarray(values, float)
    ok = np.isfinite(v)
    lo, hi = np.broadcast_to(lower, v.shape), np.broadcast_to(upper, v.shape)
    inside = (v >= lo) & (v <= hi) & ok
    return float(inside.sum() / max(ok.sum(), 1))


def consistency_summary(nees_pose, nees_landmarks=None, level: float = 0.95) -> dict:
    """ANEES curves, bounds and the fraction of steps inside for ``(N, T)`` pose NEES and
    optional ``(N, T, M)`` landmark NEES (NaN = not yet mapped). Numpy, outside jit.

    Landmark ANEES at a step is the mean over runs for each landmark, then over the mapped
    landmarks; compared with the 2-dof bounds for ``N`` runs (per landmark).
    """
    nees_pose = np.asarray(nees_pose)
    N = nees_pose.shape[0]
    lo, hi = anees_bounds(N, 3, level)
    a = anees(nees_pose)
    out = dict(num_runs=N, anees_pose=a, bounds_pose=(lo, hi),
               anees_pose_final=float(a[-1]), fraction_of_steps_inside_bounds=fraction_inside(a, lo, hi),
               fraction_of_steps_above_upper=float(np.mean(a > hi)))
    if nees_landmarks is not None:
        nl = np.asarray(nees_landmarks)
        l_lo, l_hi = anees_bounds(N, 2, level)
        per = anees(nl)                                     # (T, M)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            al = np.nanmean(per, axis=-1)                   # (T,)
        out.update(anees_landmarks=al, bounds_landmarks=(l_lo, l_hi),
                   anees_landmarks_final=float(al[-1]),
                   fraction_landmark_steps_inside=fraction_inside(per, l_lo, l_hi))
    return out


def align_se2(est_xy, truth_xy):
    """Best-fit rigid SE(2) alignment (least squares, no scale: 2-D Kabsch/Umeyama) of
    positions ``est_xy`` ``(T, 2)`` onto ``truth_xy``: ``(R (2, 2), t (2,))`` with
    ``R est + t ~ truth``."""
    a, b = jnp.asarray(est_xy), jnp.asarray(truth_xy)
    ma, mb = a.mean(0), b.mean(0)
    A, B = a - ma[None, :], b - mb[None, :]
    # rotation angle maximising sum b . R a (closed form in 2-D)
    s = jnp.sum(A[:, 0] * B[:, 1] - A[:, 1] * B[:, 0])
    c = jnp.sum(A[:, 0] * B[:, 0] + A[:, 1] * B[:, 1])
    th = jnp.arctan2(s, c)
    R = jnp.array([[jnp.cos(th), -jnp.sin(th)], [jnp.sin(th), jnp.cos(th)]])
    return R, mb - R @ ma


def aligned_rmse(est, truth):
    """Position RMSE (m) of ``est`` ``(T, >=2)`` after :func:`align_se2` onto ``truth``: the
    same alignment for every estimate, so estimates in different frames compare fairly."""
    R, t = align_se2(est[:, :2], truth[:, :2])
    d = (est[:, :2] @ R.T + t[None, :]) - truth[:, :2]
    return jnp.sqrt(jnp.mean(jnp.sum(d * d, -1)))


def relative_error(truth, est, lag: int = 10):
    """Relative pose error over ``lag`` steps: RMS translation (m) of
    ``(truth_i^-1 truth_{i+lag})^-1 (est_i^-1 est_{i+lag})`` over all ``i`` (frame-free)."""
    dt = between(truth[:-lag], truth[lag:])
    de = between(est[:-lag], est[lag:])
    e = between(dt, de)
    return jnp.sqrt(jnp.mean(jnp.sum(e[:, :2] ** 2, -1)))


def chi2_by_group(problem, values, names=None) -> dict:
    """Per factor group: ``{name: (chi2, active residual scalars)}`` at ``values`` (numpy)."""
    out = {}
    for i, g in enumerate(problem.groups):
        r = np.asarray(g.whitened(values.poses, values.points))
        n = int(np.sum(np.asarray(g.weight) > 0) * g.dim)
        name = names[i] if names is not None else f"{i}_{g.kind}"
        out[name] = (float(np.sum(r * r)), n)
    return out


def chi2_per_dof_bounds(dof: int, num_problems: int = 1, level: float = 0.95):
    """Two-sided ``level`` band of ``chi2 / dof`` (mean over ``num_problems`` independent
    problems of ``dof`` degrees of freedom each)."""
    lo, hi = anees_bounds(int(num_problems), int(dof), level)
    return lo / dof, hi / dof


def estimator_metrics(res, summary: dict) -> dict:
    """The ``metrics.json`` entries of one estimator of ``jaxsam consistency``: from the
    :class:`~jaxsam.montecarlo.runner.MonteCarloResult` ``res`` (fields ``ate``,
    ``rpe_trans``, ``rpe_rot``, ``sigma_heading``, ``heading_err``) and its
    :func:`consistency_summary`. ``runs_per_s`` counts the timed batches after the first
    (compile excluded), or, with a single batch, that batch with its compile."""
    s = summary
    n = int(np.shape(res["ate"])[0])
    if res.runs_timed > 0 and res.seconds > 0:
        rate, how = res.runs_timed / res.seconds, "timed batches after the first (compile excluded)"
    else:
        rate, how = n / res.compile_seconds, "single batch: includes compile"
    return dict(
        anees_pose_final=s["anees_pose_final"], fraction_of_steps_inside_bounds=s["fraction_of_steps_inside_bounds"],
        fraction_of_steps_above_upper=s["fraction_of_steps_above_upper"], bounds_pose=s["bounds_pose"],
        anees_pose_max=float(np.max(s["anees_pose"])),
        anees_landmarks_final=s["anees_landmarks_final"], bounds_landmarks=s["bounds_landmarks"],
        fraction_landmark_steps_inside=s["fraction_landmark_steps_inside"],
        ate=float(np.mean(res["ate"])), rpe_trans=float(np.mean(res["rpe_trans"])),
        rpe_rot=float(np.mean(res["rpe_rot"])), runs_per_s=rate, runs_per_s_note=how,
        compile_seconds=res.compile_seconds, seconds=res.seconds,
        sigma_heading_final=float(np.mean(res["sigma_heading"][:, -1])),
        rms_heading_error_final=float(np.sqrt(np.mean(res["heading_err"][:, -1] ** 2))))


def filtering_errors(truth, pose, pose_cov, landmarks_true, landmarks, landmark_cov, valid) -> dict:
    """Per-epoch errors of a filtering estimate, shared by the EKF / SAM trial functions.

    Args:
        truth, pose: ``(E, 3)`` true and estimated poses at the evaluated epochs; ``pose_cov``
            ``(E, 3, 3)``.
        landmarks_true: ``(M, 2)``; landmarks, landmark_cov: ``(E, M, 2)``, ``(E, M, 2, 2)``;
            valid: ``(E, M)`` landmarks seen by each epoch.

    Returns ``nees_pose``, ``nees_landmarks``, ``pos_err2``, ``heading_err``,
    ``sigma_heading`` (per epoch) and ``ate`` (RMS position error over the epochs, m).
    """
    e = pose_error(truth, pose)
    pos2 = jnp.sum(e[:, :2] ** 2, -1)
    return dict(nees_pose=pose_nees(truth, pose, pose_cov),
                nees_landmarks=point_nees(jnp.broadcast_to(landmarks_true, landmarks.shape), landmarks,
                                          landmark_cov, valid),
                pos_err2=pos2, heading_err=e[:, 2], sigma_heading=jnp.sqrt(pose_cov[:, 2, 2]),
                ate=jnp.sqrt(jnp.mean(pos2)))

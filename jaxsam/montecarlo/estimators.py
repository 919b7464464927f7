"""Per-trial Monte Carlo functions: simulate -> estimate -> metrics, for ``vmap`` over keys.

Each returns a dict of arrays for one trial (vmap adds the run axis):

- filters (:func:`filter_trial`): per epoch ``k = 1..K-1``: ``nees_pose``, ``nees_landmarks``
  ``(K-1, M)`` (NaN before a landmark's first sighting), ``pos_err2``, ``heading_err``,
  ``sigma_heading``, ``nis``, ``nis_dof``; scalars ``ate``, ``rpe_trans``, ``rpe_rot``.
- SAM (:func:`sam_trial`): the same per-epoch entries at the evaluated ``epochs`` only,
  plus ``iterations``, ``status`` and, from the smoothed trajectory at the last evaluated
  epoch, ``ate_smoothed``, ``rpe_trans``, ``rpe_rot``.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .ekf import ekf_slam
from .metrics import ate, filtering_errors, point_nees, pose_error, pose_nees, rpe
from .sam import sam_at_epochs

__all__ = ["filter_trial", "sam_trial", "make_trial_fn"]


def _landmark_blocks(cov, M):
    Pl = cov[3:, 3:].reshape(M, 2, M, 2)
    idx = jnp.arange(M)
    return Pl[idx, :, idx, :]


def filter_trial(layout, trial, fej: bool = False) -> dict:
    """Run the EKF or FEJ-EKF on ``trial`` and its per-epoch metrics."""
    M = layout.num_landmarks
    first_seen = jnp.asarray(layout.first_seen)

    def outputs(k, state, nis, nis_dof):
        x, P = state.mean[:3], state.cov[:3, :3]
        xt = trial.truth[k]
        lm = state.mean[3:].reshape(M, 2)
        valid = first_seen <= k
        e = pose_error(xt, x)
        return dict(pose=x, nees_pose=pose_nees(xt, x, P),
                    nees_landmarks=point_nees(layout.landmarks, lm, _landmark_blocks(state.cov, M), valid),
                    pos_err2=jnp.sum(e[:2] ** 2), heading_err=e[2], sigma_heading=jnp.sqrt(P[2, 2]),
                    nis=nis, nis_dof=nis_dof)

    _, out = ekf_slam(layout, trial, fej=fej, outputs=outputs)
    est = out.pop("pose")
    truth = trial.truth[1:]
    out["ate"] = ate(truth, est)
    full_t = trial.truth
    full_e = jnp.concatenate([full_t[:1], est], 0)
    out["rpe_trans"], out["rpe_rot"] = rpe(full_t, full_e)
    return out


def sam_trial(layout, trial, epochs, linear_solver=None, solver=None, epoch_batch: int | None = 1) -> dict:
    """SAM with the data up to each epoch in ``epochs`` (static ints, ascending) and metrics
    (``epoch_batch``: see :func:`jaxsam.montecarlo.sam.sam_at_epochs`; default one epoch at a time)."""
    epochs = np.asarray(epochs)
    r = sam_at_epochs(layout, trial, epochs, solver=solver, keep_poses=True, linear_solver=linear_solver,
                      epoch_batch=epoch_batch)
    valid = jnp.asarray(layout.first_seen)[None, :] <= jnp.asarray(epochs)[:, None]
    last = int(epochs[-1])
    smooth = r.poses[-1][: last + 1]
    tr, rr = rpe(trial.truth[: last + 1], smooth)
    return dict(**filtering_errors(trial.truth[epochs], r.pose, r.pose_cov, layout.landmarks, r.landmarks,
                                   r.landmark_cov, valid),
                ate_smoothed=ate(trial.truth[1: last + 1], smooth[1:]),
                rpe_trans=tr, rpe_rot=rr, iterations=r.iterations, status=r.status, cost=r.cost)


def make_trial_fn(scenario, estimator: str, epochs=None, linear_solver=None, epoch_batch: int | None = 1):
    """``key -> metrics`` for ``estimator`` in ``("ekf", "fej", "sam")`` on ``scenario``
    (a :class:`jaxsam.montecarlo.scenarios.SlamScenario`)."""
    layout = scenario.layout
    if estimator in ("ekf", "fej"):
        fej = estimator == "fej"
        return lambda key: filter_trial(layout, scenario.simulate(key), fej=fej)
    if estimator == "sam":
        if epochs is None:
            raise ValueError("make_trial_fn: SAM needs the epochs to evaluate")
        ep = np.asarray(epochs)
        if ep.ndim != 1 or ep.size == 0 or np.any(np.diff(ep) <= 0) or ep.min() < 1 or ep.max() >= layout.num_epochs:
            raise ValueError(f"make_trial_fn: epochs must be ascending in 1..{layout.num_epochs - 1}, got {ep}")
        return lambda key: sam_trial(layout, scenario.simulate(key), ep, linear_solver=linear_solver,
                                     epoch_batch=epoch_batch)
    raise ValueError(f"make_trial_fn: unknown estimator {estimator!r} (ekf, fej, sam)")

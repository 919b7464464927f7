"""EKF SLAM and the First-Estimates-Jacobian EKF as one ``lax.scan`` (known association).

State ``[x, y, psi, l_1, ..., l_M]`` (m, m, rad, m...): the vehicle pose and every landmark
of the scenario, with static shapes. A landmark's mean and its rows/columns of ``P`` are
zero until its first sighting, when it is added by the inverse observation model
``l = p + R(psi) z`` (the usual augmentation: ``P_ll = G_x P_xx G_x^T + R(psi) Sigma_z R(psi)^T``,
``P_l. = G_x P_x.``). Per epoch: predict with the body increment, update with the re-observed
landmarks (one batched update, padded slots masked to an identity innovation block), then
add the new ones.

Models (see :mod:`jaxsam.montecarlo.scenarios`): prediction ``x' = x (+) z_k``,
``F = [[I, J (p' - p)], [0, 1]]`` (``J = [[0, -1], [1, 0]]``), noise ``R3(psi) Sigma_k R3(psi)^T``;
observation ``h(x, l) = R(psi)^T (l - p)`` (paper eq. 13) with the eq. 11 covariance.

FEJ (Huang, Mourikis, Roumeliotis, ICRA 2008): every Jacobian is evaluated at the *first*
estimate of each state: the propagation Jacobian uses ``p' - p_{k|k-1}`` (the pose's
predicted estimate, not the updated one), and the observation Jacobian uses the predicted
pose and the landmark's estimate at its initialisation. Residuals use the current
estimates. This keeps the unobservable directions (global translation and rotation) of the
linearised system, which the standard EKF loses (it gains spurious heading information).

:func:`kalman_predict` / :func:`kalman_update` are re-exported from :mod:`jaxsam.filters.kalman`;
the batched update below goes through its :func:`~jaxsam.filters.kalman.condition` (the one
Kalman update the vertical EKF uses too), exact Kalman steps for linear models.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..filters.kalman import condition, kalman_predict, kalman_update
from ..geometry import compose, inverse_transform_point, rotation, transform_point, wrap_angle

__all__ = ["kalman_predict", "kalman_update", "ekf_slam", "FilterState", "default_outputs", "repeat_slots"]


class FilterState(NamedTuple):
    """Carry of the scan: ``mean`` ``(n,)``, ``cov`` ``(n, n)``, FEJ's previous predicted pose
    ``(3,)`` and first landmark estimates ``(M, 2)``."""

    mean: jax.Array
    cov: jax.Array
    prev_pred: jax.Array
    first_lm: jax.Array


def default_outputs(k, state: FilterState, nis, nis_dof):
    """Per-epoch outputs: pose mean and covariance, NIS and its dof."""
    return dict(pose=state.mean[:3], pose_cov=state.cov[:3, :3], nis=nis, nis_dof=nis_dof)


_J = np.array([[0.0, -1.0], [1.0, 0.0]])  # numpy: no backend start at import


def _obs_jac(x, l):
    """``h(x, l) = R(psi)^T (l - p)`` (eq. 13) and its Jacobians ``(2, 3)``, ``(2, 2)``."""
    c, s = jnp.cos(x[2]), jnp.sin(x[2])
    d0, d1 = l[0] - x[0], l[1] - x[1]
    h0, h1 = c * d0 + s * d1, -s * d0 + c * d1
    Rt = jnp.stack([jnp.stack([c, s]), jnp.stack([-s, c])])
    return jnp.concatenate([-Rt, jnp.stack([h1, -h0])[:, None]], 1), Rt


def _init_jac(x, z):
    """``d(p + R(psi) z)/dx`` ``(2, 3)``: ``[I, J R(psi) z]``."""
    return jnp.concatenate([jnp.eye(2), (_J @ rotation(x[2]) @ z)[:, None]], 1)


def _block_diag(blocks):
    """``(V, 2, 2)`` -> the ``(2V, 2V)`` block-diagonal matrix."""
    V = blocks.shape[0]
    return jnp.einsum("vab,vw->vawb", blocks, jnp.eye(V)).reshape(2 * V, 2 * V)


def repeat_slots(layout):
    """``(K, V)``: slots that observe a landmark again *in the epoch of its first sighting*
    (after the slot that initialises it). They are applied as a second update after the
    augmentation. Numpy for a concrete layout, ``jnp`` when the layout is traced."""
    xp = np if isinstance(layout.slot_obs, np.ndarray) else jnp
    so = layout.slot_obs
    ep = xp.asarray(layout.obs_pose)[so]
    first = xp.asarray(layout.first_seen)[xp.asarray(layout.obs_landmark)[so]]
    return xp.asarray(layout.slot_mask) & ~xp.asarray(layout.slot_first) & (ep == first)


def ekf_slam(layout, trial, fej: bool = False, outputs: Callable = default_outputs, gate: float | None = None,
             sequential: bool = False):
    """Run the EKF (``fej=False``) or the FEJ-EKF (``fej=True``) over one trial.

    Per epoch: predict; one batched update with the landmarks seen before this epoch;
    augmentation with the first sightings; and, only if the layout has any, a second
    batched update with further sightings of a landmark in the epoch of its first one
    (:func:`repeat_slots`). The observation Jacobian is never formed densely: the update
    gathers the pose columns and the observed landmarks' columns of ``P`` (``P H^T`` in
    ``O(n V)``), the gain update is the rank-``2V`` ``P - (P H^T) S^-1 (P H^T)^T``, and the
    augmentation scatters the new rows/columns ``G_x P_x.`` and blocks (``.at[].add``).
    Float64, one ``lax.scan``, vmap-able over trials.

    Args:
        layout: :class:`jaxsam.montecarlo.scenarios.SlamLayout` (static association).
        trial: :class:`jaxsam.montecarlo.scenarios.SlamTrial` (the truth is not used).
        outputs: ``outputs(k, state, nis, nis_dof) -> pytree`` evaluated after epoch ``k``
            (``k = 1..K-1``) inside the scan; stacked along a leading ``K-1`` axis.
        gate: chi2 gating (``None``: off): a re-observation whose own innovation
            ``nu_v^T S_vv^-1 nu_v`` (2 dof, against the predicted state) exceeds ``gate`` is
            left out of the update (e.g. ``chi2_ppf(0.999, 2)``,
            :func:`jaxsam.montecarlo.chi2.chi2_ppf`); first sightings are never gated.
        sequential: process an epoch's slots one at a time, in slot order (each one a
            first sighting or an update, relinearised at the estimate after the slots
            before it, and gated against it) instead of the batched update; for data whose
            slots are in time order (MR.CLAM's gated EKF).

    Returns:
        ``(final FilterState, stacked outputs)``. Starts at ``layout.x0`` with zero
        covariance (the gauge: the first pose is known, as in SAM).
    """
    M = layout.num_landmarks
    n = 3 + 2 * M
    V = layout.slot_obs.shape[1]
    obs_lm = jnp.asarray(layout.obs_landmark)
    slot_obs = jnp.asarray(layout.slot_obs)
    slot_mask = jnp.asarray(layout.slot_mask, dtype=jnp.float64)
    slot_first = jnp.asarray(layout.slot_first, dtype=jnp.float64)
    rep = repeat_slots(layout)
    has_repeat = bool(np.any(rep)) if isinstance(rep, np.ndarray) else True
    slot_rep = jnp.asarray(rep, dtype=jnp.float64)
    ar2 = jnp.arange(2)

    def columns(oi):
        lid = obs_lm[oi]                                         # (V,)
        return lid, (3 + 2 * lid[:, None] + ar2[None, :]).reshape(-1)   # (V,), (2V,)

    def predict(state, z, Sig):
        m, P = state.mean, state.cov
        x = m[:3]
        xn = compose(x, z)
        ref = state.prev_pred if fej else x
        F = jnp.eye(3).at[:2, 2].set(_J @ (xn[:2] - ref[:2]))
        R3 = jnp.eye(3).at[:2, :2].set(rotation(x[2]))
        Q = R3 @ Sig @ R3.T
        P = P.at[:3, :].set(F @ P[:3, :])
        P = P.at[:, :3].set(P[:, :3] @ F.T)
        Pxx = P[:3, :3] + Q
        P = P.at[:3, :3].set(0.5 * (Pxx + Pxx.T))
        return FilterState(m.at[:3].set(xn), P, xn, state.first_lm)

    def update(state, oi, act, z, Rz):
        """Batched update with the slots ``act`` = 1 (others: ``H = 0``, ``nu = 0``, ``R = I``)."""
        m, P = state.mean, state.cov
        V = oi.shape[0]                                     # slots of this call
        x = m[:3]
        lid, cf = columns(oi)
        lms = m[cf].reshape(V, 2)                           # current estimates
        lin_l = state.first_lm[lid] if fej else lms
        zhat = jax.vmap(inverse_transform_point, in_axes=(None, 0))(x, lms)
        Hx, Hl = jax.vmap(_obs_jac, in_axes=(None, 0))(x, lin_l)   # (V,2,3), (V,2,2)
        a = act[:, None, None]
        Hx, Hl = Hx * a, Hl * a
        PHt = (jnp.einsum("nb,vab->nva", P[:, :3], Hx)
               + jnp.einsum("nvc,vac->nva", P[:, cf].reshape(n, V, 2), Hl)).reshape(n, 2 * V)
        S = (jnp.einsum("vab,bq->vaq", Hx, PHt[:3])
             + jnp.einsum("vac,vcq->vaq", Hl, PHt[cf].reshape(V, 2, 2 * V))).reshape(2 * V, 2 * V)
        S = S + _block_diag(Rz * a + jnp.eye(2)[None] * (1.0 - a))
        S = 0.5 * (S + S.T)
        if gate is not None:   # drop the slots whose own innovation is beyond the gate
            Svv = S.reshape(V, 2, V, 2)[jnp.arange(V), :, jnp.arange(V), :]          # (V, 2, 2)
            nv = (z - zhat) * act[:, None]
            d2 = jnp.einsum("va,va->v", nv, jnp.linalg.solve(Svv, nv[..., None])[..., 0])
            keep = jnp.where(d2 <= gate, 1.0, 0.0)
            act = act * keep
            k2 = jnp.repeat(keep, 2)
            PHt = PHt * k2[None, :]
            S = S * k2[:, None] * k2[None, :] + jnp.diag(1.0 - k2)
        nu = ((z - zhat) * act[:, None]).reshape(-1)
        up = condition(m, P, PHt, S, nu)                    # P - K (P H^T)^T
        m = up.mean.at[2].set(wrap_angle(up.mean[2]))
        return FilterState(m, up.cov, state.prev_pred, state.first_lm), up.nis, 2.0 * jnp.sum(act)

    def augment(state, oi, new, z, Rz):
        """First sightings (slots ``new`` = 1): add the landmarks to the state. Their rows and
        columns of ``P`` are zero before, so the new blocks are scatter-added."""
        m, P = state.mean, state.cov
        V = oi.shape[0]
        x = m[:3]
        lid, cf = columns(oi)
        w = new[:, None]
        l_new = jax.vmap(transform_point, in_axes=(None, 0))(x, z) * w        # (V, 2)
        Gx = jax.vmap(_init_jac, in_axes=(None, 0))(x, z) * w[:, :, None]      # (V, 2, 3)
        Rw = rotation(x[2])
        Rn = jnp.einsum("ab,vbc,dc->vad", Rw, Rz, Rw) * w[:, :, None]          # (V, 2, 2)
        GP = jnp.einsum("vab,bn->van", Gx, P[:3, :]).reshape(2 * V, n)
        A = GP[:, :3] @ Gx.reshape(2 * V, 3).T
        A = 0.5 * (A + A.T) + _block_diag(Rn)
        P = P.at[cf, :].add(GP)
        P = P.at[:, cf].add(GP.T)
        P = P.at[cf[:, None], cf[None, :]].add(A)
        m = m.at[cf].add(l_new.reshape(-1))
        first = state.first_lm.at[lid].add(l_new)
        return FilterState(m, P, state.prev_pred, first)

    def one_slot(oi, msk, fst, oz, oc):
        def body(carry, v):                                  # slot v alone: a one-slot update
            st, nis, dof = carry
            one = lambda a: jax.lax.dynamic_slice_in_dim(a, v, 1)  # noqa: E731
            o, mk, f, z1, c1 = one(oi), one(msk), one(fst), one(oz), one(oc)
            st, nis1, dof1 = update(st, o, mk * (1.0 - f), z1, c1)
            return (augment(st, o, mk * f, z1, c1), nis + nis1, dof + dof1), None
        return body

    def step(state, xs):
        k, z, Sig, oi, msk, fst, rp = xs
        state = predict(state, z, Sig)
        oz, oc = trial.obs_z[oi], trial.obs_cov[oi]
        if sequential:
            (state, nis, dof), _ = jax.lax.scan(one_slot(oi, msk, fst, oz, oc),
                                                (state, jnp.zeros(()), jnp.zeros(())), jnp.arange(V))
            return state, outputs(k, state, nis, dof)
        state, nis, dof = update(state, oi, msk * (1.0 - fst) * (1.0 - rp), oz, oc)
        state = augment(state, oi, msk * fst, oz, oc)
        if has_repeat:
            state, nis2, dof2 = update(state, oi, rp, oz, oc)
            nis, dof = nis + nis2, dof + dof2
        return state, outputs(k, state, nis, dof)

    x0 = jnp.asarray(layout.x0, dtype=jnp.float64)
    m0 = jnp.zeros(n).at[:3].set(x0)
    init = FilterState(m0, jnp.zeros((n, n)), x0, jnp.zeros((M, 2)))
    K = layout.num_epochs
    xs = (jnp.arange(1, K), trial.increments, trial.increment_cov, slot_obs[1:], slot_mask[1:], slot_first[1:],
          slot_rep[1:])
    return jax.lax.scan(step, init, xs)

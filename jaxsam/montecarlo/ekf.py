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

:func:`kalman_predict` / :func:`kalman_update` are the generic steps used inside; they are
exact Kalman-filter steps for linear models.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from ..geometry import compose, inverse_transform_point, rotation, transform_point, wrap_angle

__all__ = ["kalman_predict", "kalman_update", "ekf_slam", "FilterState", "default_outputs"]


def kalman_predict(mean, cov, F, Q, new_mean=None):
    """``(F m, F P F^T + Q)``; ``new_mean`` overrides ``F m`` (the EKF's ``f(m)``)."""
    m = F @ mean if new_mean is None else new_mean
    P = F @ cov @ F.T + Q
    return m, 0.5 * (P + P.T)


def kalman_update(mean, cov, innovation, H, R, mask=None):
    """Batched Kalman update.

    Args:
        innovation: ``(q,)`` ``z - h(m)``; H ``(q, n)``; R ``(q, q)``.
        mask: ``(q,)`` 1 for real rows, 0 for padding (those rows get ``H = 0``, ``nu = 0``
            and an identity noise block, so they change nothing).

    Returns:
        ``(mean, cov, nis)`` with ``nis = nu^T S^-1 nu``.
    """
    if mask is not None:
        H = H * mask[:, None]
        innovation = innovation * mask
        R = R * mask[:, None] * mask[None, :] + jnp.diag(1.0 - mask)
    PHt = cov @ H.T
    S = H @ PHt + R
    S = 0.5 * (S + S.T)
    c = jax.scipy.linalg.cho_factor(S, lower=True)
    K = jax.scipy.linalg.cho_solve(c, PHt.T).T
    m = mean + K @ innovation
    P = cov - K @ S @ K.T
    nis = innovation @ jax.scipy.linalg.cho_solve(c, innovation)
    return m, 0.5 * (P + P.T), nis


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


_J = jnp.array([[0.0, -1.0], [1.0, 0.0]])


def _obs_jac(x, l):
    return jax.jacfwd(inverse_transform_point, argnums=(0, 1))(x, l)


def _init_jac(x, z):
    return jax.jacfwd(transform_point, argnums=0)(x, z)


def ekf_slam(layout, trial, fej: bool = False, outputs: Callable = default_outputs):
    """Run the EKF (``fej=False``) or the FEJ-EKF (``fej=True``) over one trial.

    Args:
        layout: :class:`jaxsam.montecarlo.scenarios.SlamLayout` (static association).
        trial: :class:`jaxsam.montecarlo.scenarios.SlamTrial` (the truth is not used).
        outputs: ``outputs(k, state, nis, nis_dof) -> pytree`` evaluated after epoch ``k``
            (``k = 1..K-1``) inside the scan; stacked along a leading ``K-1`` axis.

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
    eye_m = jnp.eye(M)

    def predict(state, z, Sig):
        m, P = state.mean, state.cov
        x = m[:3]
        xn = compose(x, z)
        ref = state.prev_pred if fej else x
        F = jnp.eye(3).at[:2, 2].set(_J @ (xn[:2] - ref[:2]))
        R3 = jnp.eye(3).at[:2, :2].set(rotation(x[2]))
        Q = R3 @ Sig @ R3.T
        top = F @ P[:3, :]
        P = P.at[:3, :].set(top)
        P = P.at[:, :3].set(P[:, :3] @ F.T)
        P = P.at[:3, :3].add(Q)
        P = 0.5 * (P + P.T)
        return FilterState(m.at[:3].set(xn), P, xn, state.first_lm)

    def update(state, oi, act, z, Rz):
        """Re-observed landmarks (slots ``act`` = 1)."""
        m, P = state.mean, state.cov
        x = m[:3]
        lid = obs_lm[oi]                                    # (V,)
        lms = m[3:].reshape(M, 2)[lid]                      # (V, 2) current estimates
        lin_l = state.first_lm[lid] if fej else lms
        zhat = jax.vmap(inverse_transform_point, in_axes=(None, 0))(x, lms)
        Hx, Hl = jax.vmap(_obs_jac, in_axes=(None, 0))(x, lin_l)   # (V,2,3), (V,2,2)
        sel = eye_m[lid] * act[:, None]                     # (V, M)
        H_l = jnp.einsum("vab,vm->vamb", Hl, sel).reshape(2 * V, 2 * M)
        H = jnp.concatenate([Hx.reshape(2 * V, 3), H_l], 1)
        nu = (z - zhat).reshape(-1)
        R = jax.scipy.linalg.block_diag(*[Rz[i] for i in range(V)]) if V <= 1 else \
            jnp.einsum("vab,vw->vawb", Rz, jnp.eye(V)).reshape(2 * V, 2 * V)
        mask = jnp.repeat(act, 2)
        m, P, nis = kalman_update(m, P, nu, H, R, mask)
        m = m.at[2].set(wrap_angle(m[2]))
        return FilterState(m, P, state.prev_pred, state.first_lm), nis, 2.0 * jnp.sum(act)

    def augment(state, oi, new, z, Rz):
        """First sightings (slots ``new`` = 1): add the landmarks to the state."""
        m, P = state.mean, state.cov
        x = m[:3]
        lid = obs_lm[oi]
        l_new = jax.vmap(transform_point, in_axes=(None, 0))(x, z)           # (V, 2)
        Gx = jax.vmap(_init_jac, in_axes=(None, 0))(x, z)                   # (V, 2, 3)
        Rw = rotation(x[2])
        Rn = jnp.einsum("ab,vbc,dc->vad", Rw, Rz, Rw)                        # (V, 2, 2)
        sel = eye_m[lid] * new[:, None]                                      # (V, M)
        lm = m[3:].reshape(M, 2) + jnp.einsum("vm,va->ma", sel, l_new)
        m = m.at[3:].set(lm.reshape(-1))
        G = jnp.concatenate([(Gx * new[:, None, None]).reshape(2 * V, 3), jnp.zeros((2 * V, 2 * M))], 1)
        GP = G @ P                                                           # (2V, n)
        A = GP @ G.T + jnp.einsum("vab,vw->vawb", Rn * new[:, None, None], jnp.eye(V)).reshape(2 * V, 2 * V)
        E = jnp.concatenate([jnp.zeros((3, 2 * V)),
                             jnp.einsum("vm,ab->mavb", sel, jnp.eye(2)).reshape(2 * M, 2 * V)], 0)  # (n, 2V)
        EGP = E @ GP
        P = P + EGP + EGP.T + E @ A @ E.T
        first = state.first_lm + jnp.einsum("vm,va->ma", sel, l_new)
        return FilterState(m, 0.5 * (P + P.T), state.prev_pred, first)

    def step(state, xs):
        k, z, Sig, oi, msk, fst = xs
        state = predict(state, z, Sig)
        oz, oc = trial.obs_z[oi], trial.obs_cov[oi]
        state, nis, dof = update(state, oi, msk * (1.0 - fst), oz, oc)
        state = augment(state, oi, msk * fst, oz, oc)
        return state, outputs(k, state, nis, dof)

    x0 = jnp.asarray(layout.x0, dtype=jnp.float64)
    m0 = jnp.zeros(n).at[:3].set(x0)
    init = FilterState(m0, jnp.zeros((n, n)), x0, jnp.zeros((M, 2)))
    K = layout.num_epochs
    xs = (jnp.arange(1, K), trial.increments, trial.increment_cov, slot_obs[1:], slot_mask[1:], slot_first[1:])
    return jax.lax.scan(step, init, xs)

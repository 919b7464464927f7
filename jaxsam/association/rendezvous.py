"""Rendezvous validation: mutual-observation check, gating, pairwise consistency (PCM).

A rendezvous candidate is one vehicle's sighting of "the other vehicle" (a detection that
matched its footprint) at a time step: observer ``o`` (0 = P, 1 = Q), time ``t``, range and
bearing. Three tests, in order:

1. **Mutual observation** (:func:`mutual_pairs`): a true rendezvous is seen from both sides
   at the same instant, and both measure the same distance: pairs of P and Q candidates
   with equal times and ``|r_PQ - r_QP| <= k sqrt(2) sigma_r``.
2. **Pairwise consistency** (PCM, :mod:`.consistency`): each mutual pair fixes Q's anchor
   (3 dof, :func:`jaxsam.horizontal.csam.anchor_from_rendezvous`) with a covariance from the
   two vehicles' own pose marginals and the measurement noise (first order); the maximum set
   of pairwise-consistent anchors is kept (exact maximum clique).
3. **Gating** (:func:`gate_candidates`): every candidate, one-sided ones included, against
   the measurement predicted by the aligned estimate, with the innovation covariance from the
   joint marginal covariance of the four poses involved (chi-square, 2 dof).

The numeric parts are JAX (vmapped); the pairing and the clique are host-side NumPy.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from ..montecarlo.chi2 import chi2_ppf

from ..horizontal.csam import anchor_from_rendezvous
from ..horizontal.observation import cartesian_observation, observation_covariance, observe_rendezvous

__all__ = ["mutual_pairs", "pair_anchors", "rendezvous_innovations"]


def mutual_pairs(vehicle, time, rng, valid, sigma_r, k: float = 3.0) -> np.ndarray:
    """Index pairs ``(n, 2)`` ``[i_P, i_Q]`` of candidates seen from both sides at one time
    with agreeing ranges (host-side; the inputs are ``(Nc,)`` arrays)."""
    vehicle, time, rng, valid = (np.asarray(a) for a in (vehicle, time, rng, valid))
    if not (vehicle.shape == time.shape == rng.shape == valid.shape) or vehicle.ndim != 1:
        raise ValueError("mutual_pairs: vehicle, time, range and valid must be (Nc,) arrays")
    P = np.nonzero(valid & (vehicle == 0))[0]
    Q = np.nonzero(valid & (vehicle == 1))[0]
    tol = k * np.sqrt(2.0) * float(sigma_r)
    out = [(i, j) for i in P for j in Q if time[i] == time[j] and abs(rng[i] - rng[j]) <= tol]
    return np.asarray(out, int).reshape(-1, 2)


@jax.jit
def _pair_anchor(xp, Sp, xq, Sq, rp, bp, rq, bq, sigma_r, sigma_beta):
    zp = cartesian_observation(rp, bp)
    zq = cartesian_observation(rq, bq)
    Rp = observation_covariance(rp, bp, sigma_r, sigma_beta)
    Rq = observation_covariance(rq, bq, sigma_r, sigma_beta)
    a = anchor_from_rendezvous(xp, xq, zp, zq)
    J = jax.jacfwd(anchor_from_rendezvous, argnums=(0, 1, 2, 3))(xp, xq, zp, zq)
    S = J[0] @ Sp @ J[0].T + J[1] @ Sq @ J[1].T + J[2] @ Rp @ J[2].T + J[3] @ Rq @ J[3].T
    return a, 0.5 * (S + S.T)


def pair_anchors(xp, cov_p, xq, cov_q, rp, bp, rq, bq, sigma_r, sigma_beta):
    """Q's anchor (its frame's origin in P's frame) implied by each mutual pair, with covariance.

    Args:
        xp, xq: ``(n, 3)`` P's and Q's poses at the pair's time, each in its own frame.
        cov_p, cov_q: ``(n, 3, 3)`` their marginal covariances (own sub-map solutions).
        rp, bp, rq, bq: ``(n,)`` ranges (m) and bearings (rad) P->Q and Q->P.

    Returns:
        ``(anchors (n, 3), covs (n, 3, 3))``, first-order propagation.
    """
    return jax.vmap(_pair_anchor, in_axes=(0, 0, 0, 0, 0, 0, 0, 0, None, None))(
        jnp.asarray(xp), jnp.asarray(cov_p), jnp.asarray(xq), jnp.asarray(cov_q), jnp.asarray(rp),
        jnp.asarray(bp), jnp.asarray(rq), jnp.asarray(bq), sigma_r, sigma_beta)


@jax.jit
def _innovation(x4, S12, r, b, sigma_r, sigma_beta):
    def h(x):
        return observe_rendezvous(x[0], x[1], x[2], x[3])

    z = cartesian_observation(r, b)
    nu = z - h(x4)
    H = jax.jacfwd(h)(x4).reshape(2, 12)
    S = H @ S12 @ H.T + observation_covariance(r, b, sigma_r, sigma_beta)
    return nu @ jnp.linalg.solve(S, nu)


def rendezvous_innovations(x4, cov12, rng, bearing, sigma_r, sigma_beta):
    """Squared Mahalanobis innovation of candidates against the predicted measurement.

    Args:
        x4: ``(n, 4, 3)`` [observer pose, observer anchor, other pose, other anchor].
        cov12: ``(n, 12, 12)`` their joint covariance.
        rng, bearing: ``(n,)`` the measurement.
    """
    return jax.vmap(_innovation, in_axes=(0, 0, 0, 0, None, None))(
        jnp.asarray(x4), jnp.asarray(cov12), jnp.asarray(rng), jnp.asarray(bearing), sigma_r, sigma_beta)


def _anchor_diff(xpi, xpj, xqi, xqj, zpi, zqi, zpj, zqj):
    from ..geometry import wrap_angle
    ai = anchor_from_rendezvous(xpi, xqi, zpi, zqi)
    aj = anchor_from_rendezvous(xpj, xqj, zpj, zqj)
    return jnp.concatenate([aj[:2] - ai[:2], wrap_angle(aj[2:] - ai[2:])])


@jax.jit
def _pair_consistency(xp, SP, xq, SQ, zp, Rp, zq, Rq, i, j):
    """Squared Mahalanobis norm of the anchor difference of mutual pairs i and j."""
    args = (xp[i], xp[j], xq[i], xq[j], zp[i], zq[i], zp[j], zq[j])
    d = _anchor_diff(*args)
    J = jax.jacfwd(_anchor_diff, argnums=tuple(range(8)))(*args)
    JP = jnp.concatenate([J[0], J[1]], 1)
    JQ = jnp.concatenate([J[2], J[3]], 1)
    SPij = jnp.block([[SP[i, i], SP[i, j]], [SP[j, i], SP[j, j]]])
    SQij = jnp.block([[SQ[i, i], SQ[i, j]], [SQ[j, i], SQ[j, j]]])
    S = JP @ SPij @ JP.T + JQ @ SQij @ JQ.T + J[4] @ Rp[i] @ J[4].T + J[5] @ Rq[i] @ J[5].T \
        + J[6] @ Rp[j] @ J[6].T + J[7] @ Rq[j] @ J[7].T
    return d @ jnp.linalg.solve(S, d)


@jax.jit
def _all_pairs(xp, SP, xq, SQ, zp, Rp, zq, Rq):
    n = xp.shape[0]
    ii, jj = jnp.meshgrid(jnp.arange(n), jnp.arange(n), indexing="ij")
    f = jax.vmap(lambda a, b: _pair_consistency(xp, SP, xq, SQ, zp, Rp, zq, Rq, a, b))
    return f(ii.reshape(-1), jj.reshape(-1)).reshape(n, n)


def pairwise_rendezvous_consistency(xp, cov_p, xq, cov_q, rp, bp, rq, bq, sigma_r, sigma_beta,
                                    prob: float = 0.99):
    """PCM consistency of mutual rendezvous pairs (Mangelson et al. 2018, for anchors).

    Pair ``i`` implies Q's anchor ``a_i`` from P's and Q's poses at its time and the two
    measurements. Pairs ``i``, ``j`` are consistent when ``a_j - a_i`` is within the
    ``chi2_3(prob)`` gate of its covariance, propagated (first order) from the *joint*
    covariance of each vehicle's two poses (the odometry between the two times, as PCM
    does for loop closures) and the four measurements.

    Args:
        xp, xq: ``(n, 3)`` the poses at each pair's time, each vehicle in its own frame.
        cov_p, cov_q: ``(n, n, 3, 3)`` the joint pose covariance blocks of those poses.
        rp, bp, rq, bq: ``(n,)`` ranges (m) and bearings (rad), P->Q and Q->P.

    Returns:
        ``(C (n, n) bool numpy, d2 (n, n))``.
    """
    n = int(np.shape(xp)[0])
    if n == 0:
        return np.zeros((0, 0), bool), np.zeros((0, 0))
    m = 8 * -(-n // 8)  # pad to a few static sizes

    def pad(a):
        a = np.asarray(a, dtype=np.float64)
        reps = np.concatenate([np.arange(n), np.zeros(m - n, int)])
        return a[reps]

    cp = np.asarray(cov_p)[np.ix_(*(2 * [np.concatenate([np.arange(n), np.zeros(m - n, int)])]))]
    cq = np.asarray(cov_q)[np.ix_(*(2 * [np.concatenate([np.arange(n), np.zeros(m - n, int)])]))]
    rp, bp, rq, bq = (pad(a) for a in (rp, bp, rq, bq))
    zp, zq = cartesian_observation(jnp.asarray(rp), jnp.asarray(bp)), cartesian_observation(jnp.asarray(rq), jnp.asarray(bq))
    Rp = observation_covariance(jnp.asarray(rp), jnp.asarray(bp), sigma_r, sigma_beta)
    Rq = observation_covariance(jnp.asarray(rq), jnp.asarray(bq), sigma_r, sigma_beta)
    d2 = np.asarray(_all_pairs(jnp.asarray(pad(xp)), jnp.asarray(cp), jnp.asarray(pad(xq)), jnp.asarray(cq),
                               zp, Rp, zq, Rq))[:n, :n]
    d2 = 0.5 * (d2 + d2.T)
    C = (d2 <= chi2_ppf(prob, 3)) | np.eye(n, dtype=bool)
    return C, d2

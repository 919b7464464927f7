"""The one Kalman measurement update, and the prediction, as pure functions.

For a Gaussian prior ``N(m, P)`` and a linear(ised) observation ``y = H x + v``,
``v ~ N(0, R)``, with innovation ``nu = y - h(m)`` and ``S = H P H^T + R``:

    K = P H^T S^-1,   m+ = m + K nu,
    P+ = P - K S K^T                          (standard form), or
    P+ = (I - K H) P (I - K H)^T + K R K^T    (Joseph form: valid for any gain K,
                                               e.g. one with the rows of Schmidt
                                               "consider" states zeroed).

:func:`condition` takes ``P H^T`` and ``S`` already formed, so a caller with structure
(EKF SLAM's gathered landmark columns) never forms ``H`` densely; :func:`kalman_update` is
the dense convenience wrapper. Both are exact Kalman steps for linear models, jit-,
vmap- and reverse-differentiable (Cholesky of ``S``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

__all__ = ["Conditioned", "condition", "kalman_predict", "kalman_update"]


class Conditioned(NamedTuple):
    """Result of :func:`condition`.

    Attributes:
        mean: ``(n,)`` posterior mean.
        cov: ``(n, n)`` posterior covariance (symmetrised).
        nis: ``()`` normalised innovation squared ``nu^T S^-1 nu``.
        logdet: ``()`` ``log det S``.
        gain: ``(n, q)`` the gain ``K`` used.
        chol: ``(q, q)`` lower Cholesky factor ``L`` of (the symmetrised) ``S``. Its leading
            ``k x k`` block is the factor of ``S``'s leading block, so the innovation density
            of the first ``k`` rows alone costs one triangular solve
            (``jaxsam.vertical``'s sensor-row NLL).
    """

    mean: Float[Array, "n"]
    cov: Float[Array, "n n"]
    nis: Float[Array, ""]
    logdet: Float[Array, ""]
    gain: Float[Array, "n q"]
    chol: Float[Array, "q q"] | None = None


def condition(mean: Float[Array, "n"], cov: Float[Array, "n n"], PHt: Float[Array, "n q"],
              S: Float[Array, "q q"], innovation: Float[Array, "q"], *,
              H: Float[Array, "q n"] | None = None, R: Float[Array, "q q"] | None = None,
              gain_mask: Float[Array, "n"] | None = None) -> Conditioned:
    """Condition ``N(mean, cov)`` on an innovation with cross-covariance ``PHt`` and
    innovation covariance ``S`` (see the module docstring).

    With ``H`` and ``R`` given the covariance is updated in Joseph form, otherwise in the
    standard form ``P - K (P H^T)^T``. ``gain_mask`` (``(n,)``, 0/1) multiplies the gain's
    rows (0 = a consider state: no gain); it requires the Joseph form.
    """
    if gain_mask is not None and H is None:
        raise ValueError("condition: gain_mask needs the Joseph form (pass H and R)")
    S = 0.5 * (S + S.T)
    c = jax.scipy.linalg.cho_factor(S, lower=True)
    K = jax.scipy.linalg.cho_solve(c, PHt.T).T
    if gain_mask is not None:
        K = K * gain_mask[:, None]
    m = mean + K @ innovation
    if H is None:
        P = cov - K @ PHt.T
    else:
        IKH = jnp.eye(cov.shape[0]) - K @ H
        P = IKH @ cov @ IKH.T + K @ R @ K.T
    nis = innovation @ jax.scipy.linalg.cho_solve(c, innovation)
    logdet = 2.0 * jnp.sum(jnp.log(jnp.diag(c[0])))
    return Conditioned(m, 0.5 * (P + P.T), nis, logdet, K, c[0])


def kalman_predict(mean, cov, F, Q, new_mean=None):
    """``(F m, F P F^T + Q)``; ``new_mean`` overrides ``F m`` (the EKF's ``f(m)``)."""
    m = F @ mean if new_mean is None else new_mean
    P = F @ cov @ F.T + Q
    return m, 0.5 * (P + P.T)


def kalman_update(mean, cov, innovation, H, R, mask=None, joseph: bool = False):
    """Dense batched Kalman update through :func:`condition`.

    Args:
        innovation: ``(q,)`` ``z - h(m)``; H ``(q, n)``; R ``(q, q)``.
        mask: ``(q,)`` 1 for real rows, 0 for padding (those rows get ``H = 0``, ``nu = 0``
            and an identity noise block, so they change nothing).
        joseph: Joseph-form covariance update.

    Returns:
        ``(mean, cov, nis)`` with ``nis = nu^T S^-1 nu``.
    """
    if mask is not None:
        H = H * mask[:, None]
        innovation = innovation * mask
        R = R * mask[:, None] * mask[None, :] + jnp.diag(1.0 - mask)
    PHt = cov @ H.T
    S = H @ PHt + R
    out = condition(mean, cov, PHt, S, innovation, H=H if joseph else None,
                    R=R if joseph else None)
    return out.mean, out.cov, out.nis

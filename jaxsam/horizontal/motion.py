"""Discrete constant-turn motion model with lateral slip (paper eq. 4-7).

Control ``u = [v, vlat, omega]`` (m/s, m/s, rad/s) held for ``dt`` seconds; ``vlat`` is the
lateral (slip) velocity, set to 0 in the measured control but kept in the noise (paper
section III.B). The pose change in the body frame of ``x_{i-1}`` is the exact integral of
the body velocity ``(v, vlat)`` turning at ``omega``::

    U = [(v sin(w dt) - vlat (1 - cos(w dt))) / w,
         (v (1 - cos(w dt)) + vlat sin(w dt)) / w,
         w dt]                                   -> [v dt, vlat dt, 0] as w -> 0

evaluated through ``sin(t)/t`` and ``(1 - cos t)/t`` with series near ``t = 0``, so values
and gradients are NaN-free at ``omega = 0``.

Choice documented here (MODEL.md asks for it): the residual of eq. 1,
``f(x_{i-1}, u_i) - x_i`` weighted by ``Lambda_i = G_i diag(sigma^2) G_i^T`` (eq. 7), is
written in the body frame of ``x_{i-1}``. With ``G_i`` evaluated at the same heading as the
residual this is the *same* Mahalanobis norm, but the covariance,
``Lambda_b = (dU/du) diag(sigma^2) (dU/du)^T``, no longer depends on the estimate, so its
square-root information is computed once. It is a g2o ``EDGE_SE2`` with measurement ``U``
and information ``R3(U_psi)^T Lambda_b^-1 R3(U_psi)`` (``R3`` the 3x3 rotation of the
translation part): :func:`motion_edge` returns exactly that.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..geometry import rotation, wrap_angle
from .noise import sqrt_information_from_covariance

__all__ = ["body_increment", "predict", "motion_jacobians", "motion_covariance",
           "motion_covariance_body", "motion_edge"]

_SMALL = 1e-4


def _sinc_terms(t):
    """``(sin t / t, (1 - cos t) / t)`` with 4th-order series for ``|t| < 1e-4``."""
    small = jnp.abs(t) < _SMALL
    ts = jnp.where(small, 1.0, t)
    t2 = t * t
    f1 = jnp.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, jnp.sin(ts) / ts)
    f2 = jnp.where(small, t / 2.0 - t * t2 / 24.0, (1.0 - jnp.cos(ts)) / ts)
    return f1, f2


def body_increment(u, dt):
    """Pose change ``U`` (m, m, rad) in the body frame of the previous pose (eq. 4).

    Args:
        u: control ``[v, vlat, omega]``, shape ``(..., 3)``.
        dt: duration (s), scalar or broadcastable to ``u[..., 0]``.
    """
    v, vlat, w = u[..., 0], u[..., 1], u[..., 2]
    t = w * dt
    f1, f2 = _sinc_terms(t)
    dx = dt * (v * f1 - vlat * f2)
    dy = dt * (v * f2 + vlat * f1)
    return jnp.stack([dx, dy, t], -1)


def predict(x_prev, u, dt):
    """``f(x_{i-1}, u_i) = x_{i-1} + R(psi_{i-1}) U`` (eq. 4), heading wrapped; shape ``(..., 3)``."""
    du = body_increment(u, dt)
    c, s = jnp.cos(x_prev[..., 2]), jnp.sin(x_prev[..., 2])
    x = x_prev[..., 0] + c * du[..., 0] - s * du[..., 1]
    y = x_prev[..., 1] + s * du[..., 0] + c * du[..., 1]
    return jnp.stack([x, y, wrap_angle(x_prev[..., 2] + du[..., 2])], -1)


def motion_jacobians(x_prev, u, dt):
    """``(F, G)``: Jacobians of :func:`predict` w.r.t. ``x_{i-1}`` and ``u`` (eq. 6), each 3x3."""
    F = jax.jacfwd(predict, argnums=0)(x_prev, u, dt)
    G = jax.jacfwd(predict, argnums=1)(x_prev, u, dt)
    return F, G


def motion_covariance(x_prev, u, dt, sigmas):
    """World-frame ``Lambda_i = G diag(sigma_v^2, sigma_vlat^2, sigma_omega^2) G^T`` (eq. 7)."""
    _, G = motion_jacobians(x_prev, u, dt)
    return G @ jnp.diag(jnp.asarray(sigmas) ** 2) @ G.T


def motion_covariance_body(u, dt, sigmas):
    """Body-frame covariance of ``U``: ``(dU/du) diag(sigma^2) (dU/du)^T``; shape ``(3, 3)``."""
    Gb = jax.jacfwd(body_increment, argnums=0)(u, dt)
    return Gb @ jnp.diag(jnp.asarray(sigmas) ** 2) @ Gb.T


def motion_edge(u, dt, sigmas):
    """A motion factor as a g2o ``EDGE_SE2``: ``(z, sqrt_info)`` for one control.

    ``z = U`` (eq. 4) and ``sqrt_info`` (3x3, upper triangular) with
    ``sqrt_info^T sqrt_info = R3^T Lambda_b^-1 R3``, so that the whitened g2o error
    ``t2v(z^-1 x_{i-1}^-1 x_i)`` has exactly the Mahalanobis norm of eq. 1 with eq. 7.
    Vmap it over controls.
    """
    z = body_increment(u, dt)
    lam_b = motion_covariance_body(u, dt, sigmas)
    R3 = jnp.eye(3).at[:2, :2].set(rotation(z[2]))
    cov_g2o = R3.T @ lam_b @ R3  # covariance of R3^T e_b
    return z, sqrt_information_from_covariance(cov_g2o)

"""Range-bearing observations turned Cartesian (paper eq. 8-14) and rendezvous between vehicles.

A sensor measures range ``r_k`` (m) and bearing ``beta_k`` (rad, counter-clockwise from the
vehicle's x axis) to a feature. The observation is the feature's position in the vehicle's
body frame, ``z_k = [r_k cos beta_k, r_k sin beta_k]`` (eq. 9), with covariance
``Sigma_k = R(beta_k) diag(sigma_r^2, r_k^2 sigma_beta^2) R(beta_k)^T`` (eq. 11), evaluated
at the *measured* range and bearing, as in the paper. The model is
``h(x, l) = R(psi)^-1 (l - [x, y])`` (eq. 13), i.e. g2o's ``EDGE_SE2_XY``.

Rendezvous: vehicle A at pose ``x_a`` (in A's frame, tied to the common frame by anchor
``a_A``) measures range and bearing to the centre of vehicle B at ``x_b`` (anchor ``a_B``).
The model is eq. 13 with B's position in place of the landmark, through the anchors:
``h = R(psi_aw)^-1 (t_bw - t_aw)`` with ``x_aw = a_A (+) x_a``, ``x_bw = a_B (+) x_b``.
"""

from __future__ import annotations

import jax.numpy as jnp

from ..geometry import compose, inverse_transform_point, rotation, transform_point

__all__ = ["cartesian_observation", "observation_covariance", "observe_point",
           "observe_anchored_point", "observe_rendezvous", "range_bearing"]


def cartesian_observation(r, beta):
    """``z = [r cos beta, r sin beta]`` (eq. 9); shape ``r.shape + (2,)``."""
    return jnp.stack([r * jnp.cos(beta), r * jnp.sin(beta)], -1)


def observation_covariance(r, beta, sigma_r, sigma_beta):
    """``Sigma_k`` of eq. 11 (m^2), shape ``r.shape + (2, 2)``."""
    r = jnp.asarray(r)
    R = rotation(beta)
    d = jnp.stack([jnp.broadcast_to(jnp.asarray(sigma_r) ** 2, r.shape),
                   (r * sigma_beta) ** 2], -1)
    return (R * d[..., None, :]) @ jnp.swapaxes(R, -1, -2)


def range_bearing(pose, point):
    """True range (m) and bearing (rad) from ``pose`` to a point in the same frame."""
    p = inverse_transform_point(pose, point)
    return jnp.hypot(p[..., 0], p[..., 1]), jnp.arctan2(p[..., 1], p[..., 0])


def observe_point(pose, point):
    """``h(x, l)`` of eq. 13: the point in the body frame of ``pose`` (same frame)."""
    return inverse_transform_point(pose, point)


def observe_anchored_point(pose, anchor, point):
    """Eq. 13 for a pose in a vehicle frame (tied by ``anchor``) and a point in the common frame."""
    return inverse_transform_point(compose(anchor, pose), point)


def observe_rendezvous(pose_a, anchor_a, pose_b, anchor_b):
    """Eq. 13 with vehicle B's centre as the feature: B's position in A's body frame."""
    tb = transform_point(anchor_b, pose_b[..., :2])
    return inverse_transform_point(compose(anchor_a, pose_a), tb)

"""SE(2) helpers: poses are ``[x, y, psi]`` arrays (m, m, rad), any leading batch axes.

``psi`` is the heading in the frame the pose is expressed in; headings are wrapped to
``(-pi, pi]`` wherever a difference of angles is formed (paper section III.A).
Everything here is jit-able, vmap-able and differentiable.
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = [
    "wrap_angle", "rotation", "compose", "inverse", "between", "transform_point",
    "inverse_transform_point", "t2v", "v2t",
]


def wrap_angle(a):
    """Wrap angles (rad) to ``(-pi, pi]``; differentiable with derivative 1 everywhere."""
    w = jnp.remainder(a + jnp.pi, 2.0 * jnp.pi) - jnp.pi
    # remainder maps +pi to -pi; keep +pi so the interval is (-pi, pi].
    return jnp.where(w == -jnp.pi, w + 2.0 * jnp.pi, w)


def rotation(a):
    """2D rotation matrix ``R(a)`` of paper eq. 12; shape ``a.shape + (2, 2)``."""
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)


def compose(a, b):
    """``a (+) b``: the pose ``b`` given in the frame of ``a``, expressed in ``a``'s parent frame."""
    c, s = jnp.cos(a[..., 2]), jnp.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return jnp.stack([x, y, wrap_angle(a[..., 2] + b[..., 2])], -1)


def inverse(a):
    """``a^-1``: the parent frame's origin seen from pose ``a``."""
    c, s = jnp.cos(a[..., 2]), jnp.sin(a[..., 2])
    x = -c * a[..., 0] - s * a[..., 1]
    y = s * a[..., 0] - c * a[..., 1]
    return jnp.stack([x, y, wrap_angle(-a[..., 2])], -1)


def between(a, b):
    """``a^-1 (+) b``: pose ``b`` expressed in the frame of pose ``a``."""
    c, s = jnp.cos(a[..., 2]), jnp.sin(a[..., 2])
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    return jnp.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(b[..., 2] - a[..., 2])], -1)


def transform_point(pose, p):
    """``R(psi) p + t``: a point ``p`` (m) given in the frame of ``pose`` into the parent frame."""
    c, s = jnp.cos(pose[..., 2]), jnp.sin(pose[..., 2])
    return jnp.stack([pose[..., 0] + c * p[..., 0] - s * p[..., 1],
                      pose[..., 1] + s * p[..., 0] + c * p[..., 1]], -1)


def inverse_transform_point(pose, p):
    """``R(psi)^-1 (p - t)`` (paper eq. 13): a parent-frame point seen from ``pose``."""
    c, s = jnp.cos(pose[..., 2]), jnp.sin(pose[..., 2])
    dx, dy = p[..., 0] - pose[..., 0], p[..., 1] - pose[..., 1]
    return jnp.stack([c * dx + s * dy, -s * dx + c * dy], -1)


def t2v(pose):
    """g2o's ``t2v``: identity on ``[x, y, psi]`` with the angle wrapped."""
    return jnp.concatenate([pose[..., :2], wrap_angle(pose[..., 2:3])], -1)


def v2t(vec):
    """g2o's ``v2t``: identity on ``[x, y, psi]`` with the angle wrapped (poses are vectors here)."""
    return t2v(vec)

"""Sensor noise shared by the simulators (key first, jit- and vmap-able)."""

from __future__ import annotations

import jax

from ..geometry import wrap_angle
from ..horizontal.observation import range_bearing

__all__ = ["noisy_range_bearing"]


def noisy_range_bearing(key_r, key_b, poses, points, sigma_r, sigma_b):
    """Range (m) and bearing (rad) from ``poses`` ``(n, 3)`` to ``points`` ``(n, 2)`` with
    Gaussian noise ``sigma_r``, ``sigma_b``; bearings wrapped to ``(-pi, pi]``."""
    r, b = range_bearing(poses, points)
    n = r.shape[0]
    r = r + sigma_r * jax.random.normal(key_r, (n,))
    b = wrap_angle(b + sigma_b * jax.random.normal(key_b, (n,)))
    return r, b

"""Sensor noise shared by the simulators (key first, jit- and vmap-able)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..geometry import wrap_angle
from ..horizontal.observation import range_bearing

__all__ = ["noisy_range_bearing", "noisy_controls_and_observations"]


def noisy_range_bearing(key_r, key_b, poses, points, sigma_r, sigma_b):
    """Range (m) and bearing (rad) from ``poses`` ``(n, 3)`` to ``points`` ``(n, 2)`` with
    Gaussian noise ``sigma_r``, ``sigma_b``; bearings wrapped to ``(-pi, pi]``."""
    r, b = range_bearing(poses, points)
    n = r.shape[0]
    r = r + sigma_r * jax.random.normal(key_r, (n,))
    b = wrap_angle(b + sigma_b * jax.random.normal(key_b, (n,)))
    return r, b


def noisy_controls_and_observations(key, layout, control_sigmas, sigma_r, sigma_b):
    """One trial of a fixed-layout simulator (Bailey's, Huang's): ``(controls, ranges,
    bearings)``, the layout's ``controls`` ``(K, S, c)`` plus white noise of
    ``control_sigmas`` ``(c,)`` and :func:`noisy_range_bearing` from ``truth[obs_pose]`` to
    ``landmarks[obs_landmark]``. jit- and vmap-able over ``key``."""
    kc, kr, kb = jax.random.split(key, 3)
    noise = jax.random.normal(kc, layout.controls.shape) * jnp.asarray(control_sigmas)[None, None, :]
    r, b = noisy_range_bearing(kr, kb, layout.truth[layout.obs_pose], layout.landmarks[layout.obs_landmark],
                               sigma_r, sigma_b)
    return layout.controls + noise, r, b

"""Simulated tilted 2D laser scans across the direction of motion, ray-cast on 2.5D terrain.

Each scan is taken at a full pose ``[x, y, psi, z, pitch]`` (world frame of
:mod:`jaxsam.simulation.terrain`; roll zero) by a :class:`jaxsam.grids.LaserMount`: beams
fan out in the laser's scan plane, tilted down, so the scan is a line across the road
ahead. Each beam is ray-cast against the terrain heights (which include the objects:
posts, trees, curbs). A beam that meets nothing within ``max_range`` returns
``max_range`` (a SICK LMS200 reports its saturation value); hits get Gaussian range noise
(``range_sigma``, 1 cm for an LMS200) and may drop out with probability ``dropout``
(returned as ``max_range`` too).

Batched and jit-able: scans are ray-cast ``batch_size`` at a time with ``lax.map`` (the
ray marcher holds ``n_steps`` samples per beam), so memory stays bounded for long runs.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from ..grids._points import LaserMount, beam_rays
from .terrain import Terrain, raycast

__all__ = ["ScanData", "simulate_scans", "true_ranges"]


class ScanData(NamedTuple):
    """Simulated scans of one laser over ``T`` poses.

    Attributes:
        ranges: ``(T, N)`` measured ranges (m); ``max_range`` where there is no return.
        true_ranges: ``(T, N)`` noise-free ranges (m; ``inf`` where the beam misses).
        hit: ``(T, N)`` the reading is a real return (not a miss, not a dropout).
    """

    ranges: Float[Array, "T N"]
    true_ranges: Float[Array, "T N"]
    hit: Bool[Array, "T N"]


def true_ranges(terrain: Terrain, poses: Float[Array, "T 5"], mount: LaserMount, *,
                n_steps: int = 256, batch_size: int = 8) -> Float[Array, "T N"]:
    """Noise-free range of every beam (m; ``inf`` for a miss), ``(T, N)``."""
    poses = jnp.asarray(poses, dtype=float)
    if poses.ndim != 2 or poses.shape[1] != 5:
        raise ValueError(f"poses must have shape (T, 5) rows [x, y, psi, z, pitch], got {poses.shape}")

    def one(pose):
        origin, dirs = beam_rays(pose, mount)
        origins = jnp.broadcast_to(origin, dirs.shape)
        return raycast(terrain, origins, dirs, mount.max_range, n_steps=n_steps)

    return jax.lax.map(one, poses, batch_size=batch_size)


def simulate_scans(key: Array, terrain: Terrain, poses: Float[Array, "T 5"], mount: LaserMount,
                   *, range_sigma: float = 0.01, dropout: float = 0.0, n_steps: int = 256,
                   batch_size: int = 8) -> ScanData:
    """Scans of one laser at each of ``T`` true full poses (see module docstring).

    Args:
        key: ``jax.random`` key.
        terrain: the 2.5D world.
        poses: ``(T, 5)`` true poses ``[x, y, psi, z, pitch]`` (m, rad; ``z`` of the vehicle
            reference point the mount offset is measured from).
        mount: the laser (its ``angles`` give ``N``).
        range_sigma: range noise standard deviation (m), ``>= 0``.
        dropout: probability that a hit returns nothing, in ``[0, 1)``.
        n_steps, batch_size: ray-march samples per beam and scans per ``lax.map`` batch.
    """
    if not float(range_sigma) >= 0:
        raise ValueError(f"range_sigma must be >= 0 m, got {range_sigma}")
    if not 0.0 <= float(dropout) < 1.0:
        raise ValueError(f"dropout must be in [0, 1), got {dropout}")
    r_true = true_ranges(terrain, poses, mount, n_steps=n_steps, batch_size=batch_size)
    k_noise, k_drop = jax.random.split(key)
    noisy = r_true + range_sigma * jax.random.normal(k_noise, r_true.shape)
    kept = jax.random.uniform(k_drop, r_true.shape) >= dropout
    hit = jnp.isfinite(r_true) & kept & (noisy < mount.max_range)
    ranges = jnp.where(hit, jnp.maximum(noisy, 0.0), mount.max_range)
    return ScanData(ranges=ranges, true_ranges=r_true, hit=hit)

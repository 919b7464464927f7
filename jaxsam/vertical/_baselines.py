"""Baselines the paper argues against (section IV.A, Fig. 9), and the ground profile.

- :func:`flat_ground`: "the UGV is always driving on flat ground": every scan is forced into
  the level plane through the start, so the ground height estimate is that plane and the
  pitch is whatever makes each beam meet it (lasers averaged, suspension taken as zero).
- :func:`imu_only`: the body pitch is the raw IMU pitch (suspension taken as zero), the
  front wheel stands on the ground the lasers mapped earlier (read from the same kind of
  grid as the EKF's), and each hit is transformed with that pitch and stored.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _model as M
from ._filter import FilterConfig, FilterInputs, Prior, default_prior
from ._grid import Grid, initial_grid
from ._grid import pack as _pack
from ._grid import read as _read
from ._grid import unpack as _unpack
from ._grid import write as _write
from ._model import Vehicle


class BaselineOutput(NamedTuple):
    """Per-step pitch (``(T,)``, rad), hit heights (``(T, n_lasers)``, m, NaN if no hit),
    front wheel (``(T,)`` x and z, m) and the final ground :class:`Grid`."""

    pitch: Array
    ground_z: Array
    x_front: Array
    z_front: Array
    grid: Grid


def _flat_pitch_one(vehicle: Vehicle, rng, i, iters=8):
    mount = np.asarray(vehicle.laser_mount)[i]
    tilt = float(np.asarray(vehicle.laser_tilt)[i])
    mx, mz = float(mount[0]), float(mount[1])

    def newton(th, _):
        f = -jnp.sin(th) * mx + jnp.cos(th) * mz - rng * jnp.sin(th + tilt)
        fp = -jnp.cos(th) * mx - jnp.sin(th) * mz - rng * jnp.cos(th + tilt)
        return th - f / fp, None

    th, _ = jax.lax.scan(newton, jnp.zeros_like(rng), None, length=iters)
    return th


def flat_ground(inputs: FilterInputs, vehicle: Vehicle, config: FilterConfig,
                prior: Prior | None = None) -> BaselineOutput:
    """Flat-ground baseline: ground = the level plane of the start; pitch from the ranges."""
    if prior is None:
        prior = default_prior(vehicle)
    nl = vehicle.n_lasers
    ths, oks = [], []
    for i in range(nl):
        r = inputs.ranges[:, i]
        ok = jnp.isfinite(r) & (r > 0)
        ths.append(jnp.where(ok, _flat_pitch_one(vehicle, jnp.where(ok, r, 1.0), i), 0.0))
        oks.append(ok)
    th = jnp.stack(ths, axis=1)
    ok = jnp.stack(oks, axis=1)
    cnt = jnp.sum(ok, axis=1)
    pitch = jnp.where(cnt > 0, jnp.sum(th, axis=1) / jnp.maximum(cnt, 1), jnp.nan)
    x_front = prior.x_front + jnp.cumsum(inputs.dx)
    T = inputs.dx.shape[0]
    z0 = jnp.broadcast_to(prior.z_front, (T,))
    grid = initial_grid(config, vehicle, prior)
    grid = grid._replace(z=jnp.full_like(grid.z, prior.z_front),
                         writer=jnp.full_like(grid.writer, nl), step=jnp.zeros_like(grid.step))
    ground = jnp.where(ok, prior.z_front, jnp.nan)
    return BaselineOutput(pitch, ground, x_front, z0, grid)


def imu_only(inputs: FilterInputs, vehicle: Vehicle, config: FilterConfig,
             prior: Prior | None = None) -> BaselineOutput:
    """IMU-only baseline: raw IMU pitch, zero suspension, wheels on the mapped ground."""
    if prior is None:
        prior = default_prior(vehicle)
    nl = vehicle.n_lasers
    grid0 = _pack(initial_grid(config, vehicle, prior))

    def step(carry, data):
        xf, zf, grid = carry
        k, dx, rng, imu = data
        xf2 = xf + dx
        under = _read(config, grid, xf2)
        zf2 = jnp.where(under["written"], under["z"], zf)
        th = jnp.where(jnp.isfinite(imu), imu, 0.0)
        zs = []
        for i in reversed(range(nl)):
            r = rng[i]
            ok = jnp.isfinite(r) & (r > 0) & jnp.isfinite(imu)
            r = jnp.where(ok, r, 0.0)
            p = M.laser_origin(vehicle, th, 0.0, i)
            beta = th + float(np.asarray(vehicle.laser_tilt)[i])
            dxh = p[0] + r * jnp.cos(beta)
            dzh = p[2] - r * jnp.sin(beta)
            grid = _write(config, grid, xf2 + dxh, ok, z=zf2 + dzh, writer=float(i),
                          step=k.astype(float))
            zs.append(jnp.where(ok, zf2 + dzh, jnp.nan))
        return (xf2, zf2, grid), (xf2, zf2, jnp.stack(zs[::-1]), th)

    T = inputs.dx.shape[0]
    data = (jnp.arange(T, dtype=jnp.int32), inputs.dx, inputs.ranges, inputs.imu_pitch)
    (_, _, grid), (xf, zf, gz, th) = jax.lax.scan(step, (prior.x_front, prior.z_front, grid0),
                                                  data)
    pitch = jnp.where(jnp.isfinite(inputs.imu_pitch), inputs.imu_pitch, jnp.nan)
    return BaselineOutput(pitch, gz, xf, zf, _unpack(grid))


def grid_profile(grid: Grid) -> tuple[Float[Array, "C"], Float[Array, "C"], Array]:
    """The ground profile stored in a grid: along-track ``x`` (m), height ``z`` (m) and the
    mask of cells written by a laser (not the start patch, not empty)."""
    written = (grid.writer >= 0) & (grid.step >= 0)
    return grid.x, grid.z, written

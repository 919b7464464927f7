"""The ground grid the vertical EKF carries through its scan (paper Fig. 12: "fetch earlier
states ... store the resulting filtered states"): :func:`read` and :func:`write`.

One-dimensional along the driven path: cell ``c`` covers along-track
``[origin + c res, origin + (c + 1) res)`` (m, the odometry coordinate; ``origin``,
``res``, ``n_cells`` from the filter's ``FilterConfig``). The filter estimate for a scan
line applies to the whole line (paper section IV.B); the 2D traversability grid is built
from the scans elsewhere (:mod:`jaxsam.grids`).

Inside the scan the grid is one packed ``(n_cells, len(FIELDS))`` array: one gather per
read and one scatter per write (much cheaper under ``vmap`` than a dozen arrays);
:func:`pack` / :func:`unpack` convert to and from the documented :class:`Grid`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jaxtyping import Array, Float, Int

__all__ = ["Grid", "FIELDS", "pack", "unpack", "cell", "read", "write", "initial_grid"]


class Grid(NamedTuple):
    """The ground grid, one entry per along-track cell.

    Attributes (all ``(n_cells,)`` unless stated):
        z: absolute ground height at ``x`` (m).
        s: slope dz/dx there.
        var_h: variance of the height relative to the front wheel at write time (m^2).
        var_s: variance of the slope.
        acc: ``(C, 3)`` the dead-reckoning accumulators of the front-wheel height at write
            time: error variance, and the offset ``A`` and coefficient ``B`` of its bias
            dependence (``z_f error = A - B * bias + noise``).
        x: along-track position the values refer to (m).
        beta_h, beta_s: regression of the stored height / slope error on the bias error
            at write time (m/rad, 1/rad); ``var_h``, ``var_s`` are the residual variances.
        b_ref: bias estimate at write time (rad).
        writer: who wrote the cell: laser index, ``n_lasers`` for the start patch, -1 never.
        step: time step of the write (-1 for the start patch / never).
    """

    z: Float[Array, "C"]
    s: Float[Array, "C"]
    var_h: Float[Array, "C"]
    var_s: Float[Array, "C"]
    acc: Float[Array, "C 3"]
    x: Float[Array, "C"]
    beta_h: Float[Array, "C"]
    beta_s: Float[Array, "C"]
    b_ref: Float[Array, "C"]
    writer: Int[Array, "C"]
    step: Int[Array, "C"]


#: column names of the packed grid
FIELDS = ("z", "s", "var_h", "var_s", "acc0", "acc1", "acc2", "x", "beta_h", "beta_s", "b_ref",
          "writer", "step")


def pack(grid: Grid) -> Float[Array, "C F"]:
    cols = [grid.z, grid.s, grid.var_h, grid.var_s, grid.acc[:, 0], grid.acc[:, 1],
            grid.acc[:, 2], grid.x, grid.beta_h, grid.beta_s, grid.b_ref,
            grid.writer.astype(float), grid.step.astype(float)]
    return jnp.stack(cols, axis=1)


def unpack(a: Float[Array, "... C F"]) -> Grid:
    c = {name: a[..., j] for j, name in enumerate(FIELDS)}
    acc = jnp.stack([c["acc0"], c["acc1"], c["acc2"]], axis=-1)
    return Grid(z=c["z"], s=c["s"], var_h=c["var_h"], var_s=c["var_s"], acc=acc, x=c["x"],
                beta_h=c["beta_h"], beta_s=c["beta_s"], b_ref=c["b_ref"],
                writer=jnp.round(c["writer"]).astype(jnp.int32),
                step=jnp.round(c["step"]).astype(jnp.int32))


def cell(cfg, x):
    """``(cell index clipped to the grid, inside)`` of along-track ``x`` (m)."""
    c = jnp.floor((x - cfg.grid_origin) / cfg.grid_resolution).astype(jnp.int32)
    inside = (c >= 0) & (c < cfg.n_cells)
    return jnp.clip(c, 0, cfg.n_cells - 1), inside


def read(cfg, packed: Array, x) -> dict:
    """Grid values at along-track ``x`` (m): a dict of :data:`FIELDS`, the height
    extrapolated from the cell's point with its slope, plus ``written``, ``cell`` and
    ``dist`` (m, the extrapolation distance from the cell's reference point)."""
    c, inside = cell(cfg, x)
    row = packed[c]
    v = {name: row[j] for j, name in enumerate(FIELDS)}
    v["written"] = inside & (v["writer"] >= 0)
    v["dist"] = x - v["x"]
    v["z"] = v["z"] + v["s"] * v["dist"]
    v["cell"] = c
    return v


def write(cfg, packed: Array, x, ok, **values) -> Array:
    """Write ``values`` (names of :data:`FIELDS`; missing ones are 0) at along-track ``x``
    (m) where ``ok``; ``x`` itself is stored as the cell's reference point."""
    c, inside = cell(cfg, x)
    ok = ok & inside
    values = dict(values, x=x)
    row = jnp.stack([jnp.asarray(values.get(name, 0.0), dtype=float) for name in FIELDS])
    return packed.at[c].set(jnp.where(ok, row, packed[c]))


def initial_grid(cfg, vehicle, prior) -> Grid:
    """Empty grid with the start patch under the vehicle (rear wheel to front wheel)
    written at ``prior.z_front`` with height std ``prior.patch_sigma`` (m) and slope std
    ``prior.patch_slope_sigma``: level for a known start, looser on rough ground."""
    C = cfg.n_cells
    xc = cfg.grid_origin + cfg.grid_resolution * (jnp.arange(C) + 0.5)
    patch = (xc >= prior.x_front - vehicle.wheel_dist - 0.1) & (xc <= prior.x_front + 0.1)
    return Grid(
        z=jnp.where(patch, prior.z_front, 0.0),
        s=jnp.zeros(C),
        var_h=jnp.where(patch, prior.patch_sigma ** 2, 1.0),
        var_s=jnp.where(patch, prior.patch_slope_sigma ** 2, 1.0),
        acc=jnp.zeros((C, 3)),
        x=xc,
        beta_h=jnp.zeros(C),
        beta_s=jnp.zeros(C),
        b_ref=jnp.zeros(C),
        writer=jnp.where(patch, vehicle.n_lasers, -1).astype(jnp.int32),
        step=jnp.full(C, -1, dtype=jnp.int32),
    )

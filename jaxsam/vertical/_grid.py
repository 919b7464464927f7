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

__all__ = ["Grid", "FIELDS", "pack", "unpack", "cell", "read", "bridge", "write", "initial_grid"]


class Grid(NamedTuple):
    """The ground grid, one entry per along-track cell.

    Attributes (all ``(n_cells,)`` unless stated):
        z: absolute ground height at ``x`` (m).
        s: slope dz/dx there.
        var_h: variance of the height relative to the front wheel at write time (m^2).
        var_s: variance of the slope.
        acc: ``(C, 4)`` the dead-reckoning accumulators of the front-wheel height at write
            time: error variance (conservative: every step's input variance, the drift
            between two cells' writes included), the offset ``A`` and coefficient ``B`` of
            its bias dependence (``z_f error = A - B * bias + noise``), and the variance of
            the steps' own terms only (cells, height walk; the difference of two cells'
            values is the drift between their writes).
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
    acc: Float[Array, "C 4"]
    x: Float[Array, "C"]
    beta_h: Float[Array, "C"]
    beta_s: Float[Array, "C"]
    b_ref: Float[Array, "C"]
    writer: Int[Array, "C"]
    step: Int[Array, "C"]


#: column names of the packed grid
FIELDS = ("z", "s", "var_h", "var_s", "acc0", "acc1", "acc2", "acc3", "x", "beta_h", "beta_s",
          "b_ref", "writer", "step")


def pack(grid: Grid) -> Float[Array, "C F"]:
    cols = [grid.z, grid.s, grid.var_h, grid.var_s, grid.acc[:, 0], grid.acc[:, 1],
            grid.acc[:, 2], grid.acc[:, 3], grid.x, grid.beta_h, grid.beta_s, grid.b_ref,
            grid.writer.astype(float), grid.step.astype(float)]
    return jnp.stack(cols, axis=1)


def unpack(a: Float[Array, "... C F"]) -> Grid:
    c = {name: a[..., j] for j, name in enumerate(FIELDS)}
    acc = jnp.stack([c["acc0"], c["acc1"], c["acc2"], c["acc3"]], axis=-1)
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
        acc=jnp.zeros((C, 4)),
        x=xc,
        beta_h=jnp.zeros(C),
        beta_s=jnp.zeros(C),
        b_ref=jnp.zeros(C),
        writer=jnp.where(patch, vehicle.n_lasers, -1).astype(jnp.int32),
        step=jnp.full(C, -1, dtype=jnp.int32),
    )


def bridge(cfg, packed: Array, x, window: int) -> dict:
    """:func:`read` at along-track ``x`` (m) that also bridges a gap of unwritten cells.

    On rough ground the lasers never see the lee of a crest (the beams' shadow), and the
    ground between the start patch and the first laser hit (about 1.3 m) is never seen at
    all: 8.7% of the cells along the path of a rough drive stay unwritten (gaps of 1-2
    cells, and the start gap of 17-35). Where the cell of ``x`` is one of them and written
    cells lie within ``window`` cells behind and ahead (static), the ground there is the
    straight line from the nearest written cell behind (at its upper edge, extrapolated
    with its slope) to the nearest one ahead (at its lower edge): continuous with both, so
    heights read along the path telescope across the gap. (The lasers look metres ahead,
    so the cell ahead of a wheel is written by the time the wheel gets there.) Behind the
    start gap lies the start patch: there the line's end height is the inverse-variance
    mean of the patch continued with its slope (variance ``var_s L^2``) and the first cell
    (``var_h`` of both ends), so a known level start (slope std 0.1 deg) stays level and a
    rough one (``sigma / ell``) takes the line; ``patch_gap`` marks it.

    Returns the :func:`read` dict with, in a gap, ``z`` and ``beta_h`` of the line, plus
    ``a`` (``beta_h * b_ref``, on the line in a gap), ``gap`` (bridged), ``known``
    (written or bridged), ``patch_gap``, ``gap_len`` (m) and the end cells' ``end_var_h``,
    ``end_acc0``, ``end_acc3``, ``end_writer``, ``end_step`` (``(2,)``: behind, ahead).
    """
    v = read(cfg, packed, x)
    offs = jnp.arange(-window, window + 1)
    idx = v["cell"] + offs
    rows = packed[jnp.clip(idx, 0, cfg.n_cells - 1)]
    f = {name: rows[:, j] for j, name in enumerate(FIELDS)}
    w = (idx >= 0) & (idx < cfg.n_cells) & (f["writer"] >= 0)
    back, ahead = w & (offs < 0), w & (offs > 0)
    ip = jnp.argmax(jnp.where(back, offs, -window - 1))      # nearest written behind
    jn = jnp.argmin(jnp.where(ahead, offs, window + 1))      # nearest written ahead
    x_p = cfg.grid_origin + cfg.grid_resolution * (idx[ip] + 1).astype(float)
    x_n = cfg.grid_origin + cfg.grid_resolution * idx[jn].astype(float)
    zp = f["z"][ip] + f["s"][ip] * (x_p - f["x"][ip])
    zn = f["z"][jn] + f["s"][jn] * (x_n - f["x"][jn])
    L = jnp.maximum(x_n - x_p, cfg.grid_resolution)
    t = jnp.clip((x - x_p) / L, 0.0, 1.0)
    gap = ~v["written"] & jnp.any(back) & jnp.any(ahead)
    ap, an = f["beta_h"][ip] * f["b_ref"][ip], f["beta_h"][jn] * f["b_ref"][jn]
    bp, bn = f["beta_h"][ip], f["beta_h"][jn]
    # behind the gap the start patch: its slope prior continued over the gap and the line to
    # the first hit, weighted by their variances at the gap's end (a known level start
    # keeps the level, as before; a rough start takes the line)
    patch = f["step"][ip] < 0
    vp = f["var_s"][ip] * L ** 2
    wt = jnp.where(patch, vp / (vp + f["var_h"][ip] + f["var_h"][jn]), 1.0)
    zn, an, bn = zp + wt * (zn - zp), ap + wt * (an - ap), bp + wt * (bn - bp)
    sel = lambda g, o: jnp.where(gap, g, o)  # noqa: E731
    end = lambda k: jnp.stack([f[k][ip], f[k][jn]])  # noqa: E731
    v.update(z=sel(zp + t * (zn - zp), v["z"]),
             a=sel(ap + t * (an - ap), v["beta_h"] * v["b_ref"]),
             beta_h=sel(bp + t * (bn - bp), v["beta_h"]),
             gap=gap, known=v["written"] | gap, patch_gap=gap & patch, gap_len=L,
             end_var_h=end("var_h"),
             end_acc0=end("acc0"), end_acc3=end("acc3"), end_writer=end("writer"),
             end_step=end("step"))
    return v

"""Merged traversability maps (paper Fig. 14, 18) and maps shared between vehicles (Fig. 4).

:func:`merge_subgrids` resamples every sub-grid into one map grid through its anchor pose
**as currently estimated** (so grids move when C-SAM re-solves): each map cell centre is
taken into each grid's anchor frame and reads the cell it falls in (inverse mapping, no
holes); the accumulated layers of all grids that cover the cell are summed and the
Traversability layer is computed from the sums. Heights are put back in the map frame by
adding the anchor's ``z``.

Sharing: vehicle Q's anchors live in Q's frame; :func:`anchors_in_frame` composes them with
the C-SAM alignment ``T_PQ`` (pose of Q's frame in P's frame, ``[x, y, psi]``), and merging
those anchors draws Q's sub-grids in P's frame, for a vehicle that has not been there.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._classify import UNKNOWN, TraversabilityConfig
from ._subgrid import GridSpec, SubGrids, se2_apply, se2_compose, traversability

__all__ = ["MapSpec", "TraversabilityMap", "anchor_poses", "anchors_in_frame",
           "merge_subgrids", "cell_agreement"]


class MapSpec(eqx.Module):
    """Static geometry of a map grid: cell ``(i, j)`` covers ``x0 + [i, i+1) cell`` by
    ``y0 + [j, j+1) cell`` in the map frame (m)."""

    x0: float = eqx.field(static=True, default=-2.0)
    y0: float = eqx.field(static=True, default=-5.0)
    cell: float = eqx.field(static=True, default=0.1)
    nx: int = eqx.field(static=True, default=400)
    ny: int = eqx.field(static=True, default=100)

    def __check_init__(self):
        if not self.cell > 0 or self.nx < 1 or self.ny < 1:
            raise ValueError(f"MapSpec needs cell > 0 and nx, ny >= 1, got cell={self.cell}, "
                             f"nx={self.nx}, ny={self.ny}")

    @property
    def extent(self) -> tuple[float, float, float, float]:
        return (self.x0, self.x0 + self.nx * self.cell, self.y0, self.y0 + self.ny * self.cell)

    def centres(self) -> Float[Array, "nx ny 2"]:
        xs = self.x0 + (jnp.arange(self.nx) + 0.5) * self.cell
        ys = self.y0 + (jnp.arange(self.ny) + 0.5) * self.cell
        return jnp.stack(jnp.meshgrid(xs, ys, indexing="ij"), -1)


class TraversabilityMap(NamedTuple):
    """Layers of a merged map, ``(nx, ny)`` each unless noted (map frame, m).

    Attributes:
        classes: Traversability class (UNKNOWN / TRAVERSABLE / ROUGH / OBSTACLE).
        cost: traversal cost in ``[0, 1]`` (NaN where unknown).
        z: Z layer, mean point height (NaN where unknown).
        z_min, z_max: lowest and highest point height (NaN where unknown).
        count, votes (``(nx, ny, 3)``), step_votes, cost_sum: summed accumulators.
        grid_id: index of the last sub-grid that covers the cell with data (-1: none).
        features: Features layer, index of a landmark in the cell (-1: none).
    """

    classes: Int[Array, "nx ny"]
    cost: Float[Array, "nx ny"]
    z: Float[Array, "nx ny"]
    z_min: Float[Array, "nx ny"]
    z_max: Float[Array, "nx ny"]
    count: Float[Array, "nx ny"]
    votes: Float[Array, "nx ny 3"]
    step_votes: Float[Array, "nx ny"]
    cost_sum: Float[Array, "nx ny"]
    grid_id: Int[Array, "nx ny"]
    features: Int[Array, "nx ny"]


def anchor_poses(grids: SubGrids, poses: Float[Array, "T 5"]) -> Float[Array, "G 5"]:
    """Current estimate of each sub-grid's anchor: rows of ``poses`` (e.g. the latest C-SAM
    solution with the vertical filter's ``z, pitch``) at ``grids.anchor_index``; unused
    grids get NaN."""
    poses = jnp.asarray(poses, dtype=float)
    if poses.ndim != 2 or poses.shape[1] != 5:
        raise ValueError(f"anchor_poses: poses must have shape (T, 5), got {poses.shape}")
    a = poses[jnp.clip(grids.anchor_index, 0)]
    return jnp.where(grids.active[:, None], a, jnp.nan)


def anchors_in_frame(anchors: Float[Array, "G 5"], alignment: Float[Array, "3"],
                     dz: Float[Array, ""] | float = 0.0) -> Float[Array, "G 5"]:
    """Anchors of vehicle Q (rows ``[x, y, psi, z, pitch]`` in Q's frame) expressed in P's
    frame, given the alignment ``T_PQ = [x, y, psi]`` (Q's frame origin in P's frame, as
    estimated by C-SAM) and an optional height offset ``dz`` between the frames (m)."""
    anchors = jnp.asarray(anchors, dtype=float)
    alignment = jnp.asarray(alignment, dtype=float)
    if anchors.ndim != 2 or anchors.shape[1] != 5 or alignment.shape != (3,):
        raise ValueError(f"anchors_in_frame: anchors {anchors.shape} must be (G, 5) and "
                         f"alignment {alignment.shape} must be (3,)")
    xy_psi = se2_compose(jnp.broadcast_to(alignment, anchors[:, :3].shape), anchors[:, :3])
    return jnp.concatenate([xy_psi, anchors[:, 3:4] + dz, anchors[:, 4:5]], axis=1)


def merge_subgrids(grids: SubGrids, spec: GridSpec, anchors: Float[Array, "G 5"],
                   map_spec: MapSpec = MapSpec(),
                   config: TraversabilityConfig = TraversabilityConfig(),
                   landmarks: Float[Array, "L 2"] | None = None) -> TraversabilityMap:
    """One map of all sub-grids, each drawn at its ``anchors`` row (map frame; see module).

    ``landmarks`` (map frame, m), if given, fill the Features layer. Jit-able.
    """
    anchors = jnp.asarray(anchors, dtype=float)
    G = spec.max_grids
    if anchors.shape != (G, 5):
        raise ValueError(f"merge_subgrids: anchors shape {anchors.shape}, expected ({G}, 5)")
    centres = map_spec.centres().reshape(-1, 2)
    active = grids.active & jnp.all(jnp.isfinite(anchors), axis=1)
    safe_anchor = jnp.where(active[:, None], anchors, 0.0)

    def lookup(a):
        loc = se2_apply(a[:3], centres, inverse=True)
        fi = jnp.floor((loc[:, 0] - spec.x0) / spec.cell)
        fj = jnp.floor((loc[:, 1] - spec.y0) / spec.cell)
        inside = (fi >= 0) & (fi < spec.nx) & (fj >= 0) & (fj < spec.ny)
        i = jnp.clip(fi, 0, spec.nx - 1).astype(jnp.int32)
        j = jnp.clip(fj, 0, spec.ny - 1).astype(jnp.int32)
        return i, j, inside

    I, J, inside = jax.vmap(lookup)(safe_anchor)  # (G, M)
    inside = inside & active[:, None]
    gidx = jnp.arange(G)[:, None]
    take = lambda layer: layer[gidx, I, J]
    w = inside.astype(float)
    cnt = take(grids.count) * w
    covered = cnt > 0
    az = safe_anchor[:, 3:4]
    count = jnp.sum(cnt, 0)
    z_sum = jnp.sum((take(grids.z_sum) + cnt * az) * w, 0)
    z_min = jnp.min(jnp.where(covered, take(grids.z_min) + az, jnp.inf), 0)
    z_max = jnp.max(jnp.where(covered, take(grids.z_max) + az, -jnp.inf), 0)
    votes = jnp.sum(grids.votes[gidx, I, J] * w[..., None], 0)
    step_votes = jnp.sum(take(grids.step_votes) * w, 0)
    cost_sum = jnp.sum(take(grids.cost_sum) * w, 0)
    grid_id = jnp.max(jnp.where(covered, gidx, -1), 0)

    shape = (map_spec.nx, map_spec.ny)
    count, z_sum, z_min, z_max = (a.reshape(shape) for a in (count, z_sum, z_min, z_max))
    votes = votes.reshape(shape + (3,))
    step_votes, cost_sum, grid_id = (a.reshape(shape) for a in (step_votes, cost_sum, grid_id))
    cls, cost = traversability(count, votes, step_votes, cost_sum, config)
    known = count > 0
    nan = jnp.nan
    features = jnp.full(shape, -1)
    if landmarks is not None:
        lm = jnp.asarray(landmarks, dtype=float)
        if lm.ndim != 2 or lm.shape[1] != 2:
            raise ValueError(f"merge_subgrids: landmarks must have shape (L, 2), got {lm.shape}")
        li = jnp.floor((lm[:, 0] - map_spec.x0) / map_spec.cell)
        lj = jnp.floor((lm[:, 1] - map_spec.y0) / map_spec.cell)
        ok = jnp.isfinite(li) & jnp.isfinite(lj)
        li = jnp.where(ok, li, -1).astype(jnp.int32)
        lj = jnp.where(ok, lj, -1).astype(jnp.int32)
        li = jnp.where((li >= 0) & (lj >= 0) & (lj < map_spec.ny), li, map_spec.nx)
        features = features.at[li, jnp.clip(lj, 0)].max(jnp.arange(lm.shape[0]), mode="drop")
    return TraversabilityMap(
        classes=cls, cost=cost,
        z=jnp.where(known, z_sum / jnp.maximum(count, 1.0), nan),
        z_min=jnp.where(known, z_min, nan), z_max=jnp.where(known, z_max, nan),
        count=count, votes=votes, step_votes=step_votes, cost_sum=cost_sum,
        grid_id=grid_id, features=features)


def cell_agreement(a: Int[Array, "nx ny"], b: Int[Array, "nx ny"],
                   mask: Bool[Array, "nx ny"] | None = None) -> tuple[Float[Array, ""], Int[Array, ""]]:
    """Fraction of cells where two class layers agree, over cells known in both (and in
    ``mask``); returns (fraction (NaN if none), number of cells compared)."""
    both = (a != UNKNOWN) & (b != UNKNOWN)
    if mask is not None:
        both = both & mask
    n = jnp.sum(both)
    agree = jnp.sum(both & (a == b))
    return jnp.where(n > 0, agree / jnp.maximum(n, 1), jnp.nan), n

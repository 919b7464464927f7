"""Sub-grid worlds anchored to SAM poses (paper section IV.A, Fig. 10-11).

A vehicle's scene is a stack of ``G`` small grids. Each is tied to one SAM pose, its
**anchor** (the pose at which it was started): cell ``(i, j)`` covers the anchor-frame box
``x0 + [i, i+1) cell`` by ``y0 + [j, j+1) cell`` and stores heights relative to the
anchor's ``z``. A new sub-grid is started when the vehicle leaves the current one's
``keep_box`` (anchor frame), so laser points carry only a small position error relative to
their grid's origin; when C-SAM re-solves, a grid moves with its anchor
(:func:`jaxsam.grids.merge_subgrids` draws it at the anchor's current estimate).

Layers per cell (accumulated, so they can be merged): point count, height sum / sum of
squares / min / max (Z layer), votes per point class (traversable, rough, obstacle), the
**obstacle-ahead** votes, and a cost sum (Traversability layer). A new point votes
obstacle-ahead when its height differs by more than ``step_height`` from heights already
stored in its cell, or from the mean height of the neighbouring cell behind it along the
direction of motion (the paper's "comparison with data previously stored in the grid").
The Features layer (SAM landmarks) is drawn from the current landmark estimates when the
map is merged.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from .. import geometry as _geometry
from ._classify import OBSTACLE, ROUGH, TRAVERSABLE, UNKNOWN, TraversabilityConfig

__all__ = ["GridSpec", "SubGrids", "empty_subgrids", "assign_subgrids", "insert_points",
           "build_subgrids", "traversability", "subgrid_layers", "se2_between",
           "se2_compose", "se2_apply"]


# --------------------------------------------------------------------------- SE(2)
# Thin names over jaxsam.geometry (one SE(2) implementation in the package).
se2_compose = _geometry.compose
se2_between = _geometry.between


def se2_apply(a: Float[Array, "3"], p: Float[Array, "... 2"], inverse: bool = False
              ) -> Float[Array, "... 2"]:
    """Points ``p`` of frame ``a`` into ``a``'s parent (or the reverse if ``inverse``)."""
    if inverse:
        return _geometry.inverse_transform_point(a, p)
    return _geometry.transform_point(a, p)


# --------------------------------------------------------------------------- containers
class GridSpec(eqx.Module):
    """Static geometry of the sub-grids (all fields static: one compile per spec).

    Attributes:
        cell: cell side (m).
        nx, ny: cells along the anchor's x (forward) and y (left).
        x0, y0: anchor-frame position of the grid's lower corner (m).
        keep_box: ``(x_min, x_max, y_min, y_max)`` anchor-frame box (m); the vehicle
            starts a new sub-grid when its position leaves it. Keep it at least the laser's
            look-ahead inside the grid so that scans stay in their grid.
        max_grids: ``G``, the number of sub-grids allocated; a run that needs more keeps
            writing into the last one (points outside it are dropped) and flags ``overflow``.
    """

    cell: float = eqx.field(static=True, default=0.1)
    nx: int = eqx.field(static=True, default=100)
    ny: int = eqx.field(static=True, default=100)
    x0: float = eqx.field(static=True, default=-2.0)
    y0: float = eqx.field(static=True, default=-5.0)
    keep_box: tuple = eqx.field(static=True, default=(-1.0, 4.0, -1.5, 1.5))
    max_grids: int = eqx.field(static=True, default=16)

    def __check_init__(self):
        if not self.cell > 0 or self.nx < 1 or self.ny < 1 or self.max_grids < 1:
            raise ValueError(f"GridSpec needs cell > 0 and nx, ny, max_grids >= 1, got "
                             f"cell={self.cell}, nx={self.nx}, ny={self.ny}, "
                             f"max_grids={self.max_grids}")
        bx = tuple(float(v) for v in self.keep_box)
        if len(bx) != 4 or not (bx[0] <= 0 <= bx[1] and bx[2] <= 0 <= bx[3]):
            raise ValueError(f"GridSpec.keep_box must be (x_min, x_max, y_min, y_max) around the "
                             f"anchor (containing 0, 0), got {self.keep_box}")

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """Anchor-frame ``(x_min, x_max, y_min, y_max)`` of a sub-grid (m)."""
        return (self.x0, self.x0 + self.nx * self.cell, self.y0, self.y0 + self.ny * self.cell)


class SubGrids(eqx.Module):
    """Accumulated layers of ``G`` sub-grids of ``nx x ny`` cells (heights relative to the
    anchor's ``z``; m).

    Attributes:
        anchor_index: ``(G,)`` index of each grid's anchor pose in the pose array (-1: unused).
        count: ``(G, nx, ny)`` points per cell.
        z_sum, z_sq: ``(G, nx, ny)`` sum and sum of squares of point heights (m, m^2).
        z_min, z_max: ``(G, nx, ny)`` lowest / highest point height (+inf / -inf if empty).
        votes: ``(G, nx, ny, 3)`` points labelled traversable, rough, obstacle.
        step_votes: ``(G, nx, ny)`` obstacle-ahead detections.
        cost_sum: ``(G, nx, ny)`` sum of point costs.
        dropped: ``()`` valid points that fell outside their sub-grid.
        overflow: ``()`` the run needed more than ``G`` sub-grids.
    """

    anchor_index: Int[Array, "G"]
    count: Float[Array, "G nx ny"]
    z_sum: Float[Array, "G nx ny"]
    z_sq: Float[Array, "G nx ny"]
    z_min: Float[Array, "G nx ny"]
    z_max: Float[Array, "G nx ny"]
    votes: Float[Array, "G nx ny 3"]
    step_votes: Float[Array, "G nx ny"]
    cost_sum: Float[Array, "G nx ny"]
    dropped: Int[Array, ""]
    overflow: Bool[Array, ""]

    @property
    def active(self) -> Bool[Array, "G"]:
        return self.anchor_index >= 0


def empty_subgrids(spec: GridSpec) -> SubGrids:
    """All-empty sub-grids for ``spec`` (no anchors yet)."""
    shape = (spec.max_grids, spec.nx, spec.ny)
    z = jnp.zeros(shape)
    return SubGrids(anchor_index=jnp.full(spec.max_grids, -1), count=z, z_sum=z, z_sq=z,
                    z_min=jnp.full(shape, jnp.inf), z_max=jnp.full(shape, -jnp.inf),
                    votes=jnp.zeros(shape + (3,)), step_votes=z, cost_sum=z,
                    dropped=jnp.array(0), overflow=jnp.array(False))


def _check_poses(poses, name="poses"):
    poses = jnp.asarray(poses, dtype=float)
    if poses.ndim != 2 or poses.shape[1] != 5:
        raise ValueError(f"{name} must have shape (T, 5) rows [x, y, psi, z, pitch], got {poses.shape}")
    return poses


def _check_anchor_steps(anchor_steps, T):
    if anchor_steps is None:
        return jnp.ones(T, bool)
    a = jnp.asarray(anchor_steps)
    if a.shape != (T,):
        raise ValueError(f"anchor_steps must have shape ({T},) (one flag per pose), got {a.shape}")
    return a.astype(bool)


def assign_subgrids(poses: Float[Array, "T 5"], spec: GridSpec,
                    anchor_steps: Bool[Array, "T"] | None = None
                    ) -> tuple[Int[Array, "T"], Int[Array, "G"], Bool[Array, ""]]:
    """Which sub-grid each time step writes into (a ``lax.scan`` over the poses).

    Grid 0 is anchored at pose 0; whenever pose ``t`` lies outside the current grid's
    ``keep_box`` (in its anchor frame), grid ``g + 1`` starts at step ``t``, anchored at the
    latest pose ``s <= t`` allowed by ``anchor_steps`` (default: every pose, so ``s = t``).
    With ``anchor_steps`` marking the SAM poses among scan-rate poses (e.g. every 20th),
    every grid is anchored to a SAM pose, so it moves when C-SAM re-solves (keep the box's
    back margin larger than the distance driven between SAM poses). No grid starts until a
    new allowed pose follows the current anchor. Poses with NaN in ``x, y, psi`` never start
    or anchor a grid (pose 0 must be finite).
    Returns (grid index per step ``(T,)``, anchor pose index per grid ``(G,)`` (-1 unused),
    overflow flag).
    """
    poses = _check_poses(poses)
    T = poses.shape[0]
    can = _check_anchor_steps(anchor_steps, T)
    G = spec.max_grids
    bx = spec.keep_box

    def step(carry, tp):
        g, anchor, a_idx, last, last_pose, anchors, over = carry
        t, pose, ok = tp
        finite = jnp.all(jnp.isfinite(pose[:3]))  # a NaN pose anchors nothing
        take = ok & finite
        last = jnp.where(take, t, last)
        last_pose = jnp.where(take, pose, last_pose)
        loc = se2_between(anchor[:3], pose[:3])
        inside = (loc[0] >= bx[0]) & (loc[0] <= bx[1]) & (loc[1] >= bx[2]) & (loc[1] <= bx[3])
        leave = ~inside & finite & (last > a_idx)
        new = leave & (g + 1 < G)
        over = over | (leave & (g + 1 >= G))
        g = jnp.where(new, g + 1, g)
        anchor = jnp.where(new, last_pose, anchor)
        a_idx = jnp.where(new, last, a_idx)
        anchors = anchors.at[g].set(jnp.where(new, last, anchors[g]))
        return (g, anchor, a_idx, last, last_pose, anchors, over), g

    anchors0 = jnp.full(G, -1).at[0].set(0)
    zero = jnp.array(0)
    (*_, anchors, over), gs = jax.lax.scan(
        step, (zero, poses[0], zero, zero, poses[0], anchors0, jnp.array(False)),
        (jnp.arange(T), poses, can))
    return gs, anchors, over


class _Heights(NamedTuple):
    """Height state of one sub-grid that the obstacle-ahead test reads (``(nx, ny)`` each)."""

    count: Array
    z_sum: Array
    z_min: Array
    z_max: Array


def _empty_heights(spec: GridSpec) -> _Heights:
    z = jnp.zeros((spec.nx, spec.ny))
    return _Heights(z, z, jnp.full_like(z, jnp.inf), jnp.full_like(z, -jnp.inf))


def _locate_and_test(h: _Heights, spec: GridSpec, config: TraversabilityConfig,
                     anchor_pose, pose, points, valid):
    """Cells of one step's points in the anchor frame and their obstacle-ahead test against
    ``h`` (the grid before this step); returns the updated ``h`` and per-point
    (i, j, inside, ok, height relative to the anchor, step hit)."""
    loc = se2_apply(anchor_pose[:3], points[:, :2], inverse=True)
    zr = points[:, 2] - anchor_pose[3]
    fi = jnp.floor((loc[:, 0] - spec.x0) / spec.cell)
    fj = jnp.floor((loc[:, 1] - spec.y0) / spec.cell)
    ok = valid & jnp.isfinite(fi) & jnp.isfinite(fj) & jnp.isfinite(zr)
    inside = ok & (fi >= 0) & (fi < spec.nx) & (fj >= 0) & (fj < spec.ny)
    i = jnp.where(inside, fi, spec.nx).astype(jnp.int32)  # out of range -> dropped
    j = jnp.where(inside, fj, 0).astype(jnp.int32)
    zr = jnp.where(inside, zr, 0.0)

    # Obstacle ahead: against this cell's stored heights and the cell behind (motion dir).
    head = pose[2] - anchor_pose[2]
    bi = jnp.floor((loc[:, 0] - spec.cell * jnp.cos(head) - spec.x0) / spec.cell)
    bj = jnp.floor((loc[:, 1] - spec.cell * jnp.sin(head) - spec.y0) / spec.cell)
    b_in = inside & (bi >= 0) & (bi < spec.nx) & (bj >= 0) & (bj < spec.ny)
    bi = jnp.clip(jnp.where(b_in, bi, 0), 0, spec.nx - 1).astype(jnp.int32)
    bj = jnp.clip(jnp.where(b_in, bj, 0), 0, spec.ny - 1).astype(jnp.int32)
    ic = jnp.clip(i, 0, spec.nx - 1)
    same = (h.count[ic, j] > 0) & ((zr - h.z_min[ic, j] > config.step_height)
                                   | (h.z_max[ic, j] - zr > config.step_height))
    n_b = h.count[bi, bj]
    mean_b = h.z_sum[bi, bj] / jnp.maximum(n_b, 1.0)
    behind = b_in & (n_b > 0) & (jnp.abs(zr - mean_b) > config.step_height)
    hit = inside & (same | behind)

    w = inside.astype(float)
    h = _Heights(h.count.at[i, j].add(w, mode="drop"),
                 h.z_sum.at[i, j].add(zr * w, mode="drop"),
                 h.z_min.at[i, j].min(jnp.where(inside, zr, jnp.inf), mode="drop"),
                 h.z_max.at[i, j].max(jnp.where(inside, zr, -jnp.inf), mode="drop"))
    return h, (i, j, inside, ok, zr, hit)


def _accumulate(grids: SubGrids, g, i, j, inside, ok, zr, hit, point_class, point_cost):
    """Scatter-add located points (any batch shape; ``g`` broadcast) into the stack."""
    gg = jnp.broadcast_to(g, i.shape)
    w = inside.astype(float)
    onehot = jnp.stack([point_class == TRAVERSABLE, point_class == ROUGH,
                        point_class == OBSTACLE], -1).astype(float) * w[..., None]
    at = lambda arr: arr.at[gg, i, j]
    return SubGrids(
        anchor_index=grids.anchor_index,
        count=at(grids.count).add(w, mode="drop"),
        z_sum=at(grids.z_sum).add(zr * w, mode="drop"),
        z_sq=at(grids.z_sq).add(zr * zr * w, mode="drop"),
        z_min=at(grids.z_min).min(jnp.where(inside, zr, jnp.inf), mode="drop"),
        z_max=at(grids.z_max).max(jnp.where(inside, zr, -jnp.inf), mode="drop"),
        votes=grids.votes.at[gg, i, j].add(onehot, mode="drop"),
        step_votes=at(grids.step_votes).add(hit.astype(float), mode="drop"),
        cost_sum=at(grids.cost_sum).add(jnp.where(inside, point_cost, 0.0), mode="drop"),
        dropped=grids.dropped + jnp.sum(ok & ~inside),
        overflow=grids.overflow,
    )


def insert_points(grids: SubGrids, spec: GridSpec, g: Int[Array, ""],
                  anchor_pose: Float[Array, "5"], pose: Float[Array, "5"],
                  points: Float[Array, "P 3"], valid: Bool[Array, "P"],
                  point_class: Int[Array, "P"], point_cost: Float[Array, "P"],
                  config: TraversabilityConfig = TraversabilityConfig()) -> SubGrids:
    """Add one time step's labelled world points to sub-grid ``g`` (jit-able; the online
    form of :func:`build_subgrids`).

    ``anchor_pose`` is the grid's anchor and ``pose`` the vehicle's full pose (rows
    ``[x, y, psi, z, pitch]``, as used to make ``points``). The obstacle-ahead test compares
    each point with the grid as it was before this call.
    """
    h = _Heights(grids.count[g], grids.z_sum[g], grids.z_min[g], grids.z_max[g])
    _, located = _locate_and_test(h, spec, config, anchor_pose, pose, points, valid)
    return _accumulate(grids, g, *located, point_class, point_cost)


def build_subgrids(poses: Float[Array, "T 5"], points: Float[Array, "T P 3"],
                   valid: Bool[Array, "T P"], point_class: Int[Array, "T P"],
                   point_cost: Float[Array, "T P"], spec: GridSpec = GridSpec(),
                   config: TraversabilityConfig = TraversabilityConfig(),
                   anchor_steps: Bool[Array, "T"] | None = None) -> SubGrids:
    """Sub-grids of a whole run (the Fig. 10 loop): :func:`assign_subgrids` (with
    ``anchor_steps``, the poses that may anchor a grid: the SAM poses), then every time
    step's points go into its sub-grid with the obstacle-ahead test against what earlier
    steps stored. ``points`` of step ``t`` were made with ``poses[t]`` (all lasers of the
    step stacked along ``P``).

    Same result as :func:`insert_points` step by step, computed faster: each step writes
    only into the current grid, and grids are started in order, so the ``lax.scan`` carries
    just the current grid's heights (reset when a new grid starts); the layers of all grids
    are then accumulated in one batched scatter.
    """
    poses = _check_poses(poses)
    T = poses.shape[0]
    points = jnp.asarray(points, dtype=float)
    if points.ndim != 3 or points.shape[0] != T or points.shape[2] != 3:
        raise ValueError(f"build_subgrids: points shape {points.shape}, expected ({T}, P, 3)")
    P = points.shape[1]
    for name, arr in (("valid", valid), ("point_class", point_class), ("point_cost", point_cost)):
        if jnp.shape(arr) != (T, P):
            raise ValueError(f"build_subgrids: {name} shape {jnp.shape(arr)}, expected ({T}, {P})")
    gs, anchors, over = assign_subgrids(poses, spec, anchor_steps)
    anchor_poses = poses[jnp.clip(anchors, 0)]
    empty = _empty_heights(spec)

    def step(carry, xs):
        h, g_prev = carry
        g, pose, pts, v = xs
        fresh = g != g_prev
        h = jax.tree_util.tree_map(lambda a, e: jnp.where(fresh, e, a), h, empty)
        h, located = _locate_and_test(h, spec, config, anchor_poses[g], pose, pts, v)
        return (h, g), located

    _, located = jax.lax.scan(step, (empty, jnp.array(-1)),
                              (gs, poses, points, jnp.asarray(valid, bool)))
    grids = empty_subgrids(spec)
    grids = eqx.tree_at(lambda s: (s.anchor_index, s.overflow), grids, (anchors, over))
    return _accumulate(grids, gs[:, None], *located, jnp.asarray(point_class),
                       jnp.asarray(point_cost, float))


def traversability(count, votes, step_votes, cost_sum,
                   config: TraversabilityConfig = TraversabilityConfig()):
    """Traversability layer from accumulated layers (any leading shape ``S``).

    Returns (class ``S`` int: UNKNOWN where no points, OBSTACLE when obstacle and
    obstacle-ahead votes reach ``min_obstacle_votes``, ROUGH when at least
    ``rough_fraction`` of the points are rough, else TRAVERSABLE; cost ``S`` in ``[0, 1]``,
    NaN where unknown).
    """
    known = count > 0
    obstacle = votes[..., 2] + step_votes >= config.min_obstacle_votes
    rough = votes[..., 1] >= config.rough_fraction * jnp.maximum(count, 1.0)
    cls = jnp.where(~known, UNKNOWN, jnp.where(obstacle, OBSTACLE,
                                              jnp.where(rough, ROUGH, TRAVERSABLE)))
    cost = jnp.where(obstacle, 1.0, cost_sum / jnp.maximum(count, 1.0))
    return cls, jnp.where(known, cost, jnp.nan)


def subgrid_layers(grids: SubGrids, config: TraversabilityConfig = TraversabilityConfig()):
    """Per sub-grid layers: (class ``(G, nx, ny)``, cost, mean height relative to the anchor
    (m, NaN where empty))."""
    cls, cost = traversability(grids.count, grids.votes, grids.step_votes, grids.cost_sum, config)
    z = jnp.where(grids.count > 0, grids.z_sum / jnp.maximum(grids.count, 1.0), jnp.nan)
    return cls, cost, z

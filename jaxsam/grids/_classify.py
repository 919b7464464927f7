"""Traversability classes of line segments and of scan points (paper section IV.A).

Classes (``int``): :data:`UNKNOWN` = 0, :data:`TRAVERSABLE` = 1, :data:`ROUGH` = 2,
:data:`OBSTACLE` = 3 (ordered: a larger class is worse, so combining takes the max).

A segment of a scan's cross-section (lateral, height) is

- an **obstacle** when it is steep (``slope >= max_slope``; curbs, posts, trees are near
  vertical) *and* tall (``height_change >= step_height``: a vehicle climbs a steep 1 cm
  bump);
- **rough** when it is moderately steep (``slope >= rough_slope``), steep but short, or
  its points spread about the line (``roughness >= max_roughness``, Andersen et al. 2006;
  only for segments of at least ``min_rough_points`` points; keep segments short with
  ``SplitMergeConfig.max_length`` so that the smooth curvature of an undulating road does
  not count as roughness);
- **traversable** otherwise.

Cost in ``[0, 1]``: obstacle 1; otherwise ``min(1, 0.5 slope / max_slope + 0.5 roughness /
max_roughness)`` (a proposal; the paper gives no formula).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ._points import LaserMount, cross_section, scan_points
from ._split_merge import Segments, SplitMergeConfig, split_and_merge

__all__ = ["UNKNOWN", "TRAVERSABLE", "ROUGH", "OBSTACLE", "CLASS_NAMES",
           "TraversabilityConfig", "classify_segments", "label_points", "label_scan",
           "label_scans"]

UNKNOWN, TRAVERSABLE, ROUGH, OBSTACLE = 0, 1, 2, 3
CLASS_NAMES = ("unknown", "traversable", "rough", "obstacle")


class TraversabilityConfig(eqx.Module):
    """Thresholds for segments (this module) and grid cells (:mod:`._subgrid`).

    Attributes:
        max_slope: steeper segments may be obstacles (rad).
        rough_slope: steeper segments are at least rough (rad).
        step_height: an obstacle is at least this tall (m); also the height difference
            that makes a new point an obstacle against heights already in the grid.
        max_roughness: RMS spread about the line above which a segment is rough (m).
        min_rough_points: fewer points do not estimate roughness.
        min_obstacle_votes: a cell is an obstacle after this many obstacle points.
        rough_fraction: a cell is rough when at least this fraction of its points is.
    """

    max_slope: float = float(np.deg2rad(45.0))
    rough_slope: float = float(np.deg2rad(15.0))
    step_height: float = 0.06
    max_roughness: float = 0.0055
    min_rough_points: int = 5
    min_obstacle_votes: int = 2
    rough_fraction: float = 0.5

    def __check_init__(self):
        for name in ("max_slope", "rough_slope", "step_height", "max_roughness", "rough_fraction"):
            v = getattr(self, name)
            if not isinstance(v, jax.core.Tracer) and not float(v) > 0:
                raise ValueError(f"TraversabilityConfig.{name} must be > 0, got {v}")


def classify_segments(seg: Segments, config: TraversabilityConfig = TraversabilityConfig()
                      ) -> tuple[Int[Array, "K"], Float[Array, "K"]]:
    """Class ``(K,)`` and cost ``(K,)`` of each segment slot (padding: UNKNOWN, 0)."""
    steep = seg.slope >= config.max_slope
    tall = seg.height_change >= config.step_height
    obstacle = steep & tall
    r = seg.roughness
    spread = (r >= config.max_roughness) & (seg.n_points >= config.min_rough_points)
    rough = ~obstacle & ((seg.slope >= config.rough_slope) | spread)
    cls = jnp.where(obstacle, OBSTACLE, jnp.where(rough, ROUGH, TRAVERSABLE))
    cls = jnp.where(seg.valid, cls, UNKNOWN)
    rough_term = jnp.where(seg.n_points >= config.min_rough_points,
                           r / config.max_roughness, 0.0)
    cost = jnp.minimum(1.0, 0.5 * seg.slope / config.max_slope + 0.5 * rough_term)
    cost = jnp.where(obstacle, 1.0, cost)
    return cls, jnp.where(seg.valid, cost, 0.0)


def label_points(seg: Segments, seg_class: Int[Array, "K"], seg_cost: Float[Array, "K"]
                 ) -> tuple[Int[Array, "N"], Float[Array, "N"]]:
    """Class and cost of each scan point: the worse of the (up to two) segments it is on."""
    def pick(q, v, fill):
        return jnp.where(q >= 0, v[jnp.clip(q, 0)], fill)

    a, b = seg.point_segment, seg.point_segment_alt
    cls = jnp.maximum(pick(a, seg_class, UNKNOWN), pick(b, seg_class, UNKNOWN))
    cost = jnp.maximum(pick(a, seg_cost, 0.0), pick(b, seg_cost, 0.0))
    return cls, cost


def label_scan(ranges: Float[Array, "N"], pose: Float[Array, "5"], mount: LaserMount,
               sm_config: SplitMergeConfig = SplitMergeConfig(),
               config: TraversabilityConfig = TraversabilityConfig()):
    """One scan with its full pose -> (world points ``(N, 3)``, valid ``(N,)``, point class
    ``(N,)``, point cost ``(N,)``, segments). Line extraction runs on the cross-section."""
    pts, valid = scan_points(ranges, pose, mount)
    seg = split_and_merge(cross_section(pts, pose), valid, sm_config)
    cls, cost = classify_segments(seg, config)
    pcls, pcost = label_points(seg, cls, cost)
    return pts, valid, pcls, pcost, seg


def label_scans(ranges: Float[Array, "T N"], poses: Float[Array, "T 5"], mount: LaserMount,
                sm_config: SplitMergeConfig = SplitMergeConfig(),
                config: TraversabilityConfig = TraversabilityConfig()):
    """:func:`label_scan` vmapped over ``T`` scans of one laser; outputs gain a leading ``T``."""
    ranges = jnp.asarray(ranges, dtype=float)
    poses = jnp.asarray(poses, dtype=float)
    if ranges.ndim != 2 or ranges.shape[1] != mount.n_beams:
        raise ValueError(f"label_scans: ranges shape {ranges.shape}, expected (T, {mount.n_beams})")
    if poses.shape != (ranges.shape[0], 5):
        raise ValueError(f"label_scans: poses shape {poses.shape}, expected ({ranges.shape[0]}, 5) "
                         f"rows [x, y, psi, z, pitch]")
    return jax.vmap(label_scan, in_axes=(0, 0, None, None, None))(
        ranges, poses, mount, sm_config, config)

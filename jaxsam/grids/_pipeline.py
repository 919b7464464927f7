"""The traversability workflow of paper Fig. 10 for a whole run, in one jit-able call."""

from __future__ import annotations

from typing import Sequence

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from ._classify import TraversabilityConfig, label_scans
from ._points import LaserMount
from ._split_merge import SplitMergeConfig
from ._subgrid import GridSpec, SubGrids, build_subgrids

__all__ = ["scans_to_subgrids"]


def scans_to_subgrids(poses: Float[Array, "T 5"], ranges: Sequence[Float[Array, "T N"]],
                      mounts: Sequence[LaserMount], spec: GridSpec = GridSpec(),
                      sm_config: SplitMergeConfig = SplitMergeConfig(),
                      config: TraversabilityConfig = TraversabilityConfig(),
                      anchor_steps: Bool[Array, "T"] | None = None) -> SubGrids:
    """Scans of every laser + full poses -> sub-grids (paper Fig. 10).

    For each laser: points with the full pose ``[x, y, psi, z, pitch]`` (x, y, psi from
    C-SAM; z, pitch from the vertical filter), split-and-merge lines on each scan's
    cross-section, segment classes; then all lasers' points of a time step go into the
    current sub-grid (new grids as the vehicle moves on), with the obstacle-ahead test
    against the heights already stored. ``ranges[k]`` is ``(T, N_k)`` for ``mounts[k]``.
    ``anchor_steps`` ``(T,)`` marks the poses that may anchor a sub-grid (the SAM poses
    when scans come faster than SAM poses; default all, see :func:`assign_subgrids`).
    """
    if len(ranges) != len(mounts) or len(ranges) == 0:
        raise ValueError(f"scans_to_subgrids: {len(ranges)} range arrays for {len(mounts)} lasers")
    labelled = [label_scans(r, poses, m, sm_config, config) for r, m in zip(ranges, mounts)]
    cat = lambda k: jnp.concatenate([out[k] for out in labelled], axis=1)
    return build_subgrids(poses, cat(0), cat(1), cat(2), cat(3), spec, config, anchor_steps)

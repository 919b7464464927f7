"""Split-and-merge line extraction for one ordered 2D scan, static shapes, vmap-able.

The algorithm (Nguyen et al., IROS 2005, "split-and-merge"; the split test uses the chord
between a set's end points, the iterative-end-point-fit form, which finds corners well):

1. Invalid points (NaN / inf coordinates or ``valid=False``, e.g. max-range returns) are
   dropped; the remaining ``n`` points keep their scan order.
2. **Split**: a set ``[s, e]`` (inclusive indices) whose farthest interior point ``p``
   lies more than ``split_tol`` from the chord ``P_s P_e`` becomes ``[s, p]`` and
   ``[p, e]`` (the split point ends one segment and starts the next). All sets split in
   parallel until none splits: the same segmentation as the recursive algorithm.
   Optionally, consecutive points farther apart than ``max_gap`` start new sets first.
   A set whose chord is longer than ``max_length`` and that passes the distance test is
   split at its middle point instead (our addition: short segments keep the smooth
   curvature of an undulating road out of their roughness; ``inf`` disables it).
3. **Merge**: left to right, two neighbouring segments are joined when all points of the
   union lie within ``merge_tol`` of the union's total-least-squares line (and the union's
   chord is at most ``max_length``).
4. Each segment gets its total-least-squares line, **slope** (angle of the line to the
   first axis, in ``[0, pi/2]``), **roughness** (RMS distance of its points about the
   line, m; Andersen et al. 2006 use the variance), height change and length.

Shapes are static: ``N`` points in, at most ``max_segments`` segments out (a scan with
more is flagged ``truncated``; its extra segments are dropped). Points are expected in a
metric 2D frame (m); for traversability, the grid code passes ``(lateral, height)`` of
world-frame points, so slope is measured against the world horizontal.
The segmentation is piecewise constant in the points (not differentiable); the per-segment
statistics are differentiable for a fixed segmentation.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

__all__ = ["SplitMergeConfig", "Segments", "split_and_merge", "split_and_merge_batch"]


class SplitMergeConfig(eqx.Module):
    """Parameters of :func:`split_and_merge`.

    Attributes:
        split_tol: a set is split when a point is farther than this from its chord (m).
        merge_tol: neighbours are merged when the union's fitted line is within this of all
            their points (m).
        max_gap: consecutive points farther apart than this are never in one segment (m);
            ``inf`` (default) disables the gap rule, so a jump becomes a 2-point segment.
        max_length: longest chord of a segment (m); ``inf`` gives plain split-and-merge.
        max_segments: static size of the per-scan segment arrays.
    """

    split_tol: float = 0.03
    merge_tol: float = 0.03
    max_gap: float = float("inf")
    max_length: float = 1.0
    max_segments: int = eqx.field(static=True, default=48)

    def __check_init__(self):
        for name in ("split_tol", "merge_tol", "max_gap", "max_length"):
            v = getattr(self, name)
            if not isinstance(v, jax.core.Tracer) and not float(v) > 0:
                raise ValueError(f"SplitMergeConfig.{name} must be > 0 m, got {v}")
        if int(self.max_segments) < 1:
            raise ValueError(f"SplitMergeConfig.max_segments must be >= 1, got {self.max_segments}")


class Segments(NamedTuple):
    """Line segments of one scan (add a leading batch axis for many scans).

    ``K = max_segments``; entries with ``valid=False`` are padding (zeros).

    Attributes:
        valid: ``(K,)`` the slot holds a segment.
        start, end: ``(K,)`` original scan indices of the first and last point (inclusive).
        n_points: ``(K,)`` number of points on the segment (end points included).
        centroid: ``(K, 2)`` mean of the segment's points (m).
        direction: ``(K, 2)`` unit direction of the fitted line, pointing from start to end.
        endpoints: ``(K, 2, 2)`` first and last point projected onto the line (m).
        slope: ``(K,)`` angle of the line to the first axis, ``[0, pi/2]`` (rad).
        roughness: ``(K,)`` RMS perpendicular distance of the points to the line (m).
        height_change: ``(K,)`` ``|second coordinate of end - start|`` on the line (m).
        length: ``(K,)`` distance between the projected end points (m).
        point_segment: ``(N,)`` segment slot of each scan point (-1: invalid / dropped). A
            split point shared by two segments gets the later one here ...
        point_segment_alt: ``(N,)`` ... and the earlier one here (else equal to
            ``point_segment``).
        n_valid: ``()`` number of valid points.
        truncated: ``()`` more than ``K`` segments were found; the extra ones were dropped.
    """

    valid: Bool[Array, "K"]
    start: Int[Array, "K"]
    end: Int[Array, "K"]
    n_points: Int[Array, "K"]
    centroid: Float[Array, "K 2"]
    direction: Float[Array, "K 2"]
    endpoints: Float[Array, "K 2 2"]
    slope: Float[Array, "K"]
    roughness: Float[Array, "K"]
    height_change: Float[Array, "K"]
    length: Float[Array, "K"]
    point_segment: Int[Array, "N"]
    point_segment_alt: Int[Array, "N"]
    n_valid: Int[Array, ""]
    truncated: Bool[Array, ""]


def _compact(mask):
    """Stable permutation putting ``mask`` entries first: ``order[j]`` = source index."""
    n = mask.shape[0]
    idx = jnp.arange(n)
    cm = jnp.cumsum(mask)
    dest = jnp.where(mask, cm - 1, cm[-1] + jnp.cumsum(~mask) - 1)
    return jnp.zeros(n, dtype=idx.dtype).at[dest].set(idx, unique_indices=True), cm[-1]


def _chord_distance(p, a, b):
    """Distance (m) of points ``p`` to the chord line through ``a``, ``b`` (all ``(N, 2)``)."""
    ab = b - a
    ap = p - a
    cross = ab[:, 0] * ap[:, 1] - ab[:, 1] * ap[:, 0]
    L2 = jnp.sum(ab * ab, axis=-1)
    ok = L2 > 0
    d_line = jnp.abs(cross) / jnp.sqrt(jnp.where(ok, L2, 1.0))
    d_point = jnp.sqrt(jnp.sum(ap * ap, axis=-1) + 1e-300)
    return jnp.where(ok, d_line, d_point)


def _line_fit(m):
    """Total-least-squares line from moments ``m = [n, sx, sy, sxx, sxy, syy]`` (..., 6).

    Returns (centroid (...,2), unit direction (...,2), lambda_min = sum of squared
    perpendicular distances).
    """
    n = jnp.maximum(m[..., 0], 1.0)
    cx, cy = m[..., 1] / n, m[..., 2] / n
    sxx = m[..., 3] - n * cx * cx
    sxy = m[..., 4] - n * cx * cy
    syy = m[..., 5] - n * cy * cy
    theta = 0.5 * jnp.arctan2(2.0 * sxy, sxx - syy)
    d = jnp.stack([jnp.cos(theta), jnp.sin(theta)], -1)
    half = 0.5 * (sxx - syy)
    lam_min = 0.5 * (sxx + syy) - jnp.sqrt(half * half + sxy * sxy)
    return jnp.stack([cx, cy], -1), d, jnp.maximum(lam_min, 0.0)


def split_and_merge(points: Float[Array, "N 2"], valid: Bool[Array, "N"] | None = None,
                    config: SplitMergeConfig = SplitMergeConfig()) -> Segments:
    """Split-and-merge line segments of one ordered scan (see the module docstring).

    Args:
        points: ``(N, 2)`` scan points in scan order (m); non-finite rows are invalid.
        valid: optional ``(N,)`` mask (e.g. ``False`` for max-range returns).
        config: tolerances and the static ``max_segments``.

    A scan with fewer than two valid points has no segments. Jit- and vmap-able
    (:func:`split_and_merge_batch` is the vmapped form).
    """
    points = jnp.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[-1] != 2:
        raise ValueError(f"split_and_merge expects points of shape (N, 2), got {points.shape}")
    N = points.shape[0]
    K = int(config.max_segments)
    finite = jnp.all(jnp.isfinite(points), axis=-1)
    if valid is None:
        valid = finite
    else:
        valid = jnp.asarray(valid, dtype=bool)
        if valid.shape != (N,):
            raise ValueError(f"split_and_merge: valid has shape {valid.shape}, expected ({N},)")
        valid = valid & finite
    order, n = _compact(valid)
    idx = jnp.arange(N)
    inside = idx < n
    # Centre the scan for well-conditioned moments; zero the padding (keeps NaN out).
    p_raw = jnp.where(inside[:, None], points[order], 0.0)
    centre = jnp.sum(p_raw, axis=0) / jnp.maximum(n, 1)
    p = jnp.where(inside[:, None], p_raw - centre[None, :], 0.0)
    has_line = n >= 2

    # Initial break points: first and last valid point, both sides of every gap.
    step = jnp.sqrt(jnp.sum((p[1:] - p[:-1]) ** 2, axis=-1) + 1e-300)
    gap_after = jnp.concatenate([(step > config.max_gap) & (idx[1:] < n), jnp.zeros(1, bool)])
    gap_before = jnp.concatenate([jnp.zeros(1, bool), gap_after[:-1]])
    is_break = ((idx == 0) | (idx == n - 1) | gap_after | gap_before) & inside & has_line

    def neighbours(brk):
        prev_b = jax.lax.cummax(jnp.where(brk, idx, -1))
        next_b = jax.lax.cummin(jnp.where(brk, idx, N), reverse=True)
        return prev_b, next_b

    def split_step(state):
        # prev_b / next_b: the break at or before / at or after each point (a break is its
        # own). Each set gains at most one break per pass, so they are updated in place
        # instead of re-scanned.
        brk, prev_b, next_b, _, it = state
        pa = p[jnp.clip(prev_b, 0, N - 1)]
        pb = p[jnp.clip(next_b, 0, N - 1)]
        d = _chord_distance(p, pa, pb)
        interior = inside & ~brk & (prev_b >= 0) & (next_b < n) & ~gap_after[jnp.clip(prev_b, 0)]
        d = jnp.where(interior, d, -1.0)
        seg = jnp.clip(prev_b, 0, N - 1)
        dmax = jax.ops.segment_max(d, seg, num_segments=N, indices_are_sorted=True)
        cand = interior & (d > config.split_tol) & (d >= dmax[seg])
        first = jax.ops.segment_min(jnp.where(cand, idx, N), seg, num_segments=N,
                                    indices_are_sorted=True)[seg]
        # Too long and straight: split at the middle point.
        chord = jnp.sqrt(jnp.sum((pb - pa) ** 2, axis=-1) + 1e-300)
        mid = (prev_b + next_b) // 2
        long_ok = interior & (chord > config.max_length)
        q = jnp.where(first < N, first, jnp.where(long_ok, mid, -1))  # the set's new break
        q = jnp.where(interior, q, -1)
        new = idx == q
        prev_b = jnp.where((q >= 0) & (q <= idx), q, prev_b)
        next_b = jnp.where((q >= 0) & (q >= idx), q, next_b)
        return brk | new, prev_b, next_b, jnp.any(new), it + 1

    prev0, next0 = neighbours(is_break)
    is_break, _, _, _, _ = jax.lax.while_loop(
        lambda s: s[3] & (s[4] < N), split_step,
        (is_break, prev0, next0, jnp.array(True), jnp.array(0)))

    # Prefix moments of the valid points: moments of [s, e] = P[e + 1] - P[s].
    w = inside.astype(float)
    x, y = p[:, 0], p[:, 1]
    mom = jnp.stack([w, w * x, w * y, w * x * x, w * x * y, w * y * y], -1)
    P = jnp.concatenate([jnp.zeros((1, 6)), jnp.cumsum(mom, axis=0)], axis=0)

    def moments(s, e):
        return P[e + 1] - P[s]

    def break_list(brk):
        """The first K + 1 break indices in order (padded with n - 1) and their count."""
        pos = jnp.cumsum(brk) - 1
        lst = jnp.full(K + 1, jnp.maximum(n - 1, 0)).at[jnp.where(brk, pos, K + 1)].set(
            idx, mode="drop")
        return lst, jnp.sum(brk)

    # Greedy left-to-right merge of collinear neighbours (over the first K + 1 breaks).
    blist, m = break_list(is_break)

    def merge_step(s, k):
        b = blist[k]
        e = blist[k + 1]
        interior = k + 1 < m
        c, d, _ = _line_fit(moments(s, e))
        normal = jnp.stack([-d[1], d[0]])
        dist = jnp.abs((p - c[None, :]) @ normal)
        in_union = (idx >= s) & (idx <= e)
        worst = jnp.max(jnp.where(in_union, dist, 0.0))
        no_gap = ~gap_after[s] & ~gap_after[b] & ~gap_before[b]
        short = jnp.sum((p[e] - p[s]) ** 2) <= config.max_length ** 2
        merge = interior & no_gap & short & (worst <= config.merge_tol)
        return jnp.where(merge, s, b), merge

    # Slots k >= m - 1 never merge, so the loop stops there (under vmap: at the batch's
    # largest m, typically far below K; same result as scanning all K - 1 slots).
    def merge_body(state):
        k, s, merged = state
        s, mk = merge_step(s, k)
        return k + 1, s, merged.at[k - 1].set(mk)

    _, _, merged = jax.lax.while_loop(lambda st: (st[0] < K) & (st[0] + 1 < m), merge_body,
                                      (jnp.array(1), blist[0], jnp.zeros(K - 1, bool)))
    # merged[k - 1] says break slot k is removed.
    drop_idx = jnp.where(merged, blist[1:K], N)
    is_break = is_break & ~jnp.zeros(N, bool).at[drop_idx].set(True, mode="drop")

    # Final segments.
    blist, m = break_list(is_break)
    n_seg_total = jnp.maximum(m - 1, 0)
    truncated = n_seg_total > K
    s_idx = blist[:K]
    e_idx = blist[1:]
    slot = jnp.arange(K)
    seg_valid = (slot < n_seg_total) & has_line & ~gap_after[s_idx]
    M = moments(s_idx, e_idx)
    centroid, d, lam = _line_fit(M)
    # Orient the direction from the start point to the end point.
    flip = jnp.sum((p[e_idx] - p[s_idx]) * d, axis=-1) < 0
    d = jnp.where(flip[:, None], -d, d)
    proj = lambda q: centroid + jnp.sum((q - centroid) * d, axis=-1, keepdims=True) * d
    e0, e1 = proj(p[s_idx]), proj(p[e_idx])
    npts = (e_idx - s_idx + 1)
    vz = jnp.where(seg_valid[:, None], 1.0, 0.0)
    slope = jnp.arctan2(jnp.abs(d[:, 1]), jnp.abs(d[:, 0]))
    length = jnp.sqrt(jnp.sum((e1 - e0) ** 2, axis=-1) + 1e-300)

    # Point -> segment slot (compacted order), then back to scan order.
    nb = jnp.cumsum(is_break)  # breaks at or before j
    seg_of = jnp.clip(nb - 1, 0, None)
    seg_of = jnp.where(is_break & (nb == m), seg_of - 1, seg_of)  # last point ends the last
    alt = jnp.where(is_break & (nb > 1), nb - 2, seg_of)
    ok = inside & has_line
    slot_ok = lambda q: jnp.where(ok & (q < K) & (q >= 0), q, -1)
    seg_of, alt = slot_ok(seg_of), slot_ok(alt)
    seg_of = jnp.where(seg_of >= 0, jnp.where(seg_valid[jnp.clip(seg_of, 0, K - 1)], seg_of, -1), -1)
    alt = jnp.where(alt >= 0, jnp.where(seg_valid[jnp.clip(alt, 0, K - 1)], alt, -1), -1)
    seg_of = jnp.where(seg_of < 0, alt, seg_of)
    alt = jnp.where(alt < 0, seg_of, alt)
    # Roughness from a second pass over the points (exact; the moments lose digits).
    def sq_dist(q):
        qc = jnp.clip(q, 0, K - 1)
        nrm = jnp.stack([-d[qc, 1], d[qc, 0]], -1)
        r = jnp.sum((p - centroid[qc]) * nrm, axis=-1)
        return jnp.where(q >= 0, r * r, 0.0)

    ss = (jax.ops.segment_sum(sq_dist(seg_of), jnp.clip(seg_of, 0, K - 1), num_segments=K)
          + jax.ops.segment_sum(jnp.where(alt != seg_of, sq_dist(alt), 0.0),
                                jnp.clip(alt, 0, K - 1), num_segments=K))
    safe_ss = jnp.where(ss > 0, ss, 1.0)
    rough = jnp.where(ss > 0, jnp.sqrt(safe_ss / jnp.maximum(M[:, 0], 1.0)), 0.0)
    point_segment = jnp.full(N, -1).at[order].set(seg_of)
    point_segment_alt = jnp.full(N, -1).at[order].set(alt)

    zero_i = jnp.zeros(K, dtype=order.dtype)
    return Segments(
        valid=seg_valid,
        start=jnp.where(seg_valid, order[s_idx], zero_i),
        end=jnp.where(seg_valid, order[e_idx], zero_i),
        n_points=jnp.where(seg_valid, npts, 0),
        centroid=(centroid + centre[None, :]) * vz,
        direction=d * vz,
        endpoints=jnp.stack([e0, e1], 1) * vz[:, :, None] + centre[None, None, :] * vz[:, :, None],
        slope=slope * vz[:, 0],
        roughness=rough * vz[:, 0],
        height_change=jnp.abs(e1[:, 1] - e0[:, 1]) * vz[:, 0],
        length=length * vz[:, 0],
        point_segment=point_segment,
        point_segment_alt=point_segment_alt,
        n_valid=n,
        truncated=truncated,
    )


def split_and_merge_batch(points: Float[Array, "B N 2"], valid: Bool[Array, "B N"] | None = None,
                          config: SplitMergeConfig = SplitMergeConfig()) -> Segments:
    """:func:`split_and_merge` over a batch of scans (``vmap``); fields gain a leading ``B``."""
    points = jnp.asarray(points, dtype=float)
    if points.ndim != 3 or points.shape[-1] != 2:
        raise ValueError(f"split_and_merge_batch expects points of shape (B, N, 2), "
                         f"got {points.shape}")
    if valid is None:
        valid = jnp.ones(points.shape[:2], dtype=bool)
    valid = jnp.asarray(valid, dtype=bool)
    if valid.shape != points.shape[:2]:
        raise ValueError(f"split_and_merge_batch: valid has shape {valid.shape}, "
                         f"expected {points.shape[:2]}")
    return jax.vmap(split_and_merge, in_axes=(0, 0, None))(points, valid, config)

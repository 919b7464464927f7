"""Split-and-merge against a plain recursive NumPy reference and known polylines."""

import jax
import numpy as np
import pytest

from jaxsam.grids import SplitMergeConfig, split_and_merge, split_and_merge_batch

_sm = jax.jit(split_and_merge)
sm_batch = jax.jit(split_and_merge_batch)
N_PAD = 181


def sm(pts, valid, cfg):
    """split_and_merge on the scan padded to N_PAD points with NaN (invalid) rows, so one
    compiled function serves every test scan; per-point outputs cut back to the scan."""
    n = len(pts)
    P = np.full((N_PAD, 2), np.nan)
    P[:n] = pts
    V = np.zeros(N_PAD, bool)
    V[:n] = True if valid is None else valid
    seg = _sm(P, V, cfg)
    return seg._replace(point_segment=seg.point_segment[:n],
                        point_segment_alt=seg.point_segment_alt[:n])
INF = float("inf")


def Cfg(split_tol=0.03, merge_tol=0.03, max_gap=INF, max_length=INF, max_segments=48):
    return SplitMergeConfig(split_tol, merge_tol, max_gap, max_length, max_segments)


# ----------------------------------------------------------------------- NumPy reference
def _chord_dist(q, a, b):
    ab = b - a
    L = np.hypot(*ab)
    if L == 0:
        return np.hypot(*(q - a).T)
    return np.abs(ab[0] * (q[:, 1] - a[1]) - ab[1] * (q[:, 0] - a[0])) / L


def _tls(q):
    c = q.mean(0)
    _, s, vt = np.linalg.svd(q - c, full_matrices=False)
    d = vt[0]
    normal = np.array([-d[1], d[0]])
    return c, d, np.abs((q - c) @ normal)


def ref_split_merge(P, valid, split_tol, merge_tol, max_gap=np.inf, max_length=np.inf):
    """Recursive split (chord test), then greedy left-to-right merge; returns
    [(orig_start, orig_end)] of the non-gap segments."""
    keep = np.flatnonzero(valid & np.all(np.isfinite(P), axis=1))
    q = P[keep]
    n = len(q)
    if n < 2:
        return []
    segs = []

    def split(s, e):
        if e - s >= 2:
            d = _chord_dist(q[s + 1:e], q[s], q[e])
            j = int(np.argmax(d))
            if d[j] > split_tol:
                split(s, s + 1 + j)
                split(s + 1 + j, e)
                return
            if np.hypot(*(q[e] - q[s])) > max_length:
                m = (s + e) // 2
                split(s, m)
                split(m, e)
                return
        segs.append((s, e, False))

    bounds = [0] + [i for i in range(1, n) if np.hypot(*(q[i] - q[i - 1])) > max_gap] + [n]
    for k in range(len(bounds) - 1):
        s, e = bounds[k], bounds[k + 1] - 1
        if k > 0:
            segs.append((s - 1, s, True))  # the gap itself
        if e > s:
            split(s, e)
    out = []
    cur = segs[0]
    for nxt in segs[1:]:
        if not cur[2] and not nxt[2] and np.hypot(*(q[nxt[1]] - q[cur[0]])) <= max_length:
            _, _, dist = _tls(q[cur[0]:nxt[1] + 1])
            if dist.max() <= merge_tol:
                cur = (cur[0], nxt[1], False)
                continue
        out.append(cur)
        cur = nxt
    out.append(cur)
    return [(int(keep[s]), int(keep[e])) for s, e, g in out if not g]


def jax_segments(seg):
    v = np.asarray(seg.valid)
    return list(zip(np.asarray(seg.start)[v].tolist(), np.asarray(seg.end)[v].tolist()))


def polyline(vertices, counts):
    """Points along a polyline: ``counts[k]`` points on edge k (end vertex excluded,
    except the last); returns points and the indices of the vertices."""
    pts, corners = [], [0]
    for k, c in enumerate(counts):
        a, b = np.asarray(vertices[k], float), np.asarray(vertices[k + 1], float)
        t = np.arange(c) / c
        pts.append(a + t[:, None] * (b - a))
        corners.append(corners[-1] + c)
    pts.append(np.asarray(vertices[-1], float)[None])
    return np.concatenate(pts), corners


# ----------------------------------------------------------------------- tests
POLYS = {
    "corner": ([(-2, 0), (0, 0), (0.3, 0.8)], [40, 12]),
    "curb": ([(-3, 0), (1, 0), (1, 0.12), (3, 0.12)], [80, 6, 40]),
    "zigzag": ([(0, 0), (1, 0.5), (2, 0), (3, 0.5), (4, 0)], [20, 20, 20, 20]),
    "post": ([(-2, 0), (0, 0), (0, 0.4), (0.2, 0.4), (0.2, 0), (2, 0)], [40, 1, 4, 1, 36]),
}


@pytest.mark.parametrize("name", sorted(POLYS))
def test_noise_free_polyline_breaks_at_corners(name):
    verts, counts = POLYS[name]
    pts, corners = polyline(verts, counts)
    seg = sm(pts, None, Cfg(split_tol=0.02, merge_tol=0.02))
    got = jax_segments(seg)
    want = list(zip(corners[:-1], corners[1:]))
    assert got == want
    assert got == ref_split_merge(pts, np.ones(len(pts), bool), 0.02, 0.02)
    v = np.asarray(seg.valid)
    for k, (a, b) in enumerate(zip(verts[:-1], verts[1:])):
        d = np.subtract(b, a)
        true_slope = np.arctan2(abs(d[1]), abs(d[0]))
        np.testing.assert_allclose(np.asarray(seg.slope)[v][k], true_slope, atol=1e-9)
        np.testing.assert_allclose(np.asarray(seg.endpoints)[v][k], [a, b], atol=1e-9)
        np.testing.assert_allclose(np.asarray(seg.height_change)[v][k], abs(d[1]), atol=1e-9)
        np.testing.assert_allclose(np.asarray(seg.roughness)[v][k], 0.0, atol=1e-6)


def test_collinear_run_is_one_segment():
    # Three collinear edges with different point spacing, then a corner.
    pts, _ = polyline([(0, 0), (1, 0.1), (2.5, 0.25), (3, 0.3), (3.2, 1.0)], [10, 30, 7, 9])
    got = jax_segments(sm(pts, None, Cfg(split_tol=0.01, merge_tol=0.01)))
    assert got == [(0, 47), (47, 56)]


@pytest.mark.parametrize("seed", range(6))
def test_noisy_scans_match_numpy_reference(seed):
    rng = np.random.default_rng(seed)
    name = sorted(POLYS)[seed % len(POLYS)]
    pts, corners = polyline(*POLYS[name])
    pts = pts + rng.normal(0, 0.004, pts.shape)
    valid = rng.random(len(pts)) > 0.1
    cfg = Cfg(split_tol=0.015, merge_tol=0.03 if seed % 2 else 0.015)
    seg = sm(pts, valid, cfg)
    assert jax_segments(seg) == ref_split_merge(pts, valid, 0.015, float(cfg.merge_tol))
    # Statistics of each segment against an SVD line fit of its valid points.
    v = np.asarray(seg.valid)
    for s, e, slope, rough, n in zip(np.asarray(seg.start)[v], np.asarray(seg.end)[v],
                                     np.asarray(seg.slope)[v], np.asarray(seg.roughness)[v],
                                     np.asarray(seg.n_points)[v]):
        q = pts[s:e + 1][valid[s:e + 1]]
        assert len(q) == n
        _, d, dist = _tls(q)
        np.testing.assert_allclose(slope, np.arctan2(abs(d[1]), abs(d[0])), atol=1e-8)
        np.testing.assert_allclose(rough, np.sqrt(np.mean(dist ** 2)), atol=1e-8)


def test_noise_over_splits_then_merge_rejoins():
    rng = np.random.default_rng(3)
    u = np.linspace(-3, 3, 181)
    pts = np.stack([u, 0.2 * u + rng.normal(0, 0.01, u.shape)], -1)
    split_only = sm(pts, None, Cfg(split_tol=0.025, merge_tol=1e-9))
    merged = sm(pts, None, Cfg(split_tol=0.025, merge_tol=0.05))
    assert int(split_only.valid.sum()) > 3
    assert jax_segments(merged) == [(0, 180)]
    assert jax_segments(split_only) == ref_split_merge(pts, np.ones(181, bool), 0.025, 1e-9)
    np.testing.assert_allclose(float(merged.slope[0]), np.arctan(0.2), atol=0.01)
    np.testing.assert_allclose(float(merged.roughness[0]), 0.01 / np.sqrt(1.04), rtol=0.15)


def test_max_gap_separates_and_matches_reference():
    pts, _ = polyline([(-2, 0), (-0.5, 0)], [20])
    pts2, _ = polyline([(0.5, 0), (2, 0)], [20])
    P = np.concatenate([pts, pts2])
    cfg = Cfg(split_tol=0.02, merge_tol=0.02, max_gap=0.5)
    got = jax_segments(sm(P, None, cfg))
    assert got == [(0, 20), (21, 41)]
    assert got == ref_split_merge(P, np.ones(len(P), bool), 0.02, 0.02, max_gap=0.5)
    # Without the gap rule the jump is a 2-point segment (here collinear: merged into one).
    assert jax_segments(sm(P, None, Cfg(0.02, 0.02))) == [(0, 41)]


def test_point_segment_labels():
    pts, corners = polyline(*POLYS["curb"])
    seg = sm(pts, None, Cfg(0.02, 0.02))
    ps, alt = np.asarray(seg.point_segment), np.asarray(seg.point_segment_alt)
    want = np.searchsorted(np.asarray(corners[1:-1]), np.arange(len(pts)), side="right")
    np.testing.assert_array_equal(ps[:-1], want[:-1])
    assert ps[-1] == 2
    # A shared corner belongs to both neighbours.
    for k, c in enumerate(corners[1:-1]):
        assert (alt[c], ps[c]) == (k, k + 1)


@pytest.mark.parametrize("case", ["all_nan", "one_point", "two_points", "inf_and_mask",
                                  "max_range"])
def test_malformed_scans_do_not_crash(case):
    pts, _ = polyline(*POLYS["corner"])
    valid = np.ones(len(pts), bool)
    if case == "all_nan":
        pts = np.full_like(pts, np.nan)
        n_seg = 0
    elif case == "one_point":
        valid[:] = False
        valid[7] = True
        n_seg = 0
    elif case == "two_points":
        valid[:] = False
        valid[[3, 9]] = True
        n_seg = 1
    elif case == "inf_and_mask":
        pts[5] = np.inf
        pts[6, 1] = np.nan
        valid[10:15] = False
        n_seg = 2
    else:  # max-range returns masked out, on both sides of the corner
        valid[::3] = False
        n_seg = 2
    seg = sm(pts, valid, Cfg(0.02, 0.02))
    assert int(seg.valid.sum()) == n_seg
    assert int(seg.n_valid) == int((valid & np.isfinite(pts).all(1)).sum())
    assert not bool(seg.truncated)
    bad = ~(valid & np.isfinite(pts).all(1))
    assert np.all(np.asarray(seg.point_segment)[bad] == -1)
    for f in seg:
        assert np.all(np.isfinite(np.asarray(f, dtype=float)))
    assert jax_segments(seg) == ref_split_merge(pts, valid, 0.02, 0.02)


def test_truncation_flagged():
    pts, _ = polyline([(i * 0.5, 0.5 * (i % 2)) for i in range(12)], [5] * 11)
    seg = sm(pts, None, Cfg(0.02, 0.02, max_segments=4))
    assert bool(seg.truncated) and int(seg.valid.sum()) == 4
    assert np.all(np.asarray(seg.point_segment)[25:] == -1)


def test_batch_equals_single_and_bad_shapes():
    rng = np.random.default_rng(0)
    scans = []
    for name in sorted(POLYS):
        pts, _ = polyline(*POLYS[name])
        scans.append(pts[:41] + rng.normal(0, 0.003, (41, 2)))
    P = np.stack(scans)
    valid = rng.random(P.shape[:2]) > 0.05
    cfg = Cfg(0.02, 0.02)
    batch = sm_batch(P, valid, cfg)
    for b in range(len(P)):
        single = sm(P[b], valid[b], cfg)
        for fb, fs in zip(batch, single):
            np.testing.assert_allclose(np.asarray(fb)[b], np.asarray(fs), rtol=1e-9, atol=1e-12)
    with pytest.raises(ValueError, match="shape"):
        split_and_merge(np.zeros((10, 3)))
    with pytest.raises(ValueError, match="valid"):
        split_and_merge(np.zeros((10, 2)), np.ones(9, bool))
    with pytest.raises(ValueError, match="split_tol"):
        SplitMergeConfig(split_tol=-1.0)


@pytest.mark.parametrize("seed", range(3))
def test_max_length_splits_long_lines_like_reference(seed):
    rng = np.random.default_rng(10 + seed)
    name = sorted(POLYS)[seed]
    pts, _ = polyline(*POLYS[name])
    pts = pts + rng.normal(0, 0.003, pts.shape)
    valid = rng.random(len(pts)) > 0.05
    seg = sm(pts, valid, Cfg(0.02, 0.02, max_length=0.7))
    got = jax_segments(seg)
    assert got == ref_split_merge(pts, valid, 0.02, 0.02, max_length=0.7)
    chords = np.hypot(*(pts[[e for _, e in got]] - pts[[s for s, _ in got]]).T)
    assert np.all(chords <= 0.7 + 1e-12) and len(got) > len(POLYS[name][1])

"""Traversability grids: classes on simple worlds, sub-grids anchored to poses, sharing."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsam import grids as G
from jaxsam.simulation import terrain as tr
from jaxsam.simulation.scans import simulate_scans

ANGLES = np.deg2rad(np.linspace(-45, 45, 91))
MOUNTS = (G.LaserMount(offset=(0.3, 0.0, 0.6), tilt=np.deg2rad(15.0), angles=ANGLES, max_range=6.0),
          G.LaserMount(offset=(0.3, 0.0, 0.5), tilt=np.deg2rad(25.0), angles=ANGLES, max_range=6.0))
SPEC = G.GridSpec(cell=0.1, nx=60, ny=60, x0=-1.0, y0=-3.0, keep_box=(-0.5, 1.5, -1.0, 1.0),
                  max_grids=6)
MAP = G.MapSpec(x0=-1.0, y0=-3.0, cell=0.1, nx=100, ny=60)
T = 80

pipeline = jax.jit(G.scans_to_subgrids)
merge = jax.jit(G.merge_subgrids)
sm = jax.jit(G.split_and_merge)
classify = jax.jit(G.classify_segments)


def straight_poses(T=T, length=6.0, y=0.0):
    x = np.linspace(0.0, length, T)
    return np.stack([x, np.full(T, y), np.zeros(T), np.zeros(T), np.zeros(T)], -1)


def run(terrain, poses, seed=0, est=None):
    keys = jax.random.split(jax.random.PRNGKey(seed), len(MOUNTS))
    ranges = tuple(simulate_scans(k, terrain, poses, m).ranges for k, m in zip(keys, MOUNTS))
    est = poses if est is None else est
    grids = pipeline(est, ranges, MOUNTS, SPEC)
    return grids, ranges


def step_terrain(res=0.02):
    return tr.Terrain(np.where(np.arange(-3.0, 3.0 + 1e-9, res) >= 1.0 - 1e-9, 0.12, 0.0)[None, :]
                      * np.ones((int(round(13.0 / res)) + 1, 1)), (-2.0, -3.0), res)


@pytest.fixture(scope="module")
def flat_run():
    terrain = tr.flat((-2.0, 11.0, -3.0, 3.0), 0.05)
    poses = straight_poses()
    grids, ranges = run(terrain, poses)
    return terrain, poses, grids, ranges


@pytest.fixture(scope="module")
def step_run():
    terrain = step_terrain()
    poses = straight_poses()
    grids, _ = run(terrain, poses, seed=1)
    return terrain, poses, grids


def test_flat_plane_is_all_traversable(flat_run):
    _, poses, grids, _ = flat_run
    m = merge(grids, SPEC, G.anchor_poses(grids, jnp.asarray(poses)), MAP)
    cls = np.asarray(m.classes)
    known = cls != G.UNKNOWN
    assert known.sum() > 2000
    assert np.all(cls[known] == G.TRAVERSABLE)
    np.testing.assert_allclose(np.asarray(m.z)[known], 0.0, atol=0.01)
    assert int(grids.dropped) == 0 and not bool(grids.overflow)


def test_curb_height_step_is_obstacle(step_run):
    terrain, poses, grids = step_run
    m = merge(grids, SPEC, G.anchor_poses(grids, jnp.asarray(poses)), MAP)
    cls = np.asarray(m.classes)
    ys = MAP.y0 + (np.arange(MAP.ny) + 0.5) * MAP.cell
    xs = MAP.x0 + (np.arange(MAP.nx) + 0.5) * MAP.cell
    seen = cls != G.UNKNOWN
    edge = np.abs(ys - 1.0) < 0.1  # the two cell rows next to the step
    rows = seen[:, edge].any(1) & (xs > 1.5) & (xs < 7.0)
    hit = (cls[:, edge] == G.OBSTACLE).any(1)
    assert rows.sum() > 30
    assert hit[rows].mean() >= 0.95
    far = np.abs(ys - 1.0) > 0.25
    assert np.all(cls[:, far][seen[:, far]] != G.OBSTACLE)


def test_segment_classes_of_steps():
    u = np.linspace(-2, 2, 81)
    cfg = G.SplitMergeConfig()
    for h, want in ((0.12, G.OBSTACLE), (0.03, G.ROUGH)):
        z = np.where(u >= 0.5, h, 0.0)
        pts = np.stack([u, z], -1)
        seg = sm(pts, None, cfg)
        cls, cost = classify(seg, G.TraversabilityConfig(step_height=0.06))
        pcls, _ = G.label_points(seg, cls, cost)
        at_step = np.asarray(pcls)[np.abs(u - 0.5) < 0.03]
        # A step below the split tolerance stays inside a segment (at most max_length long)
        # and makes it rough; the line segments beyond it are traversable.
        away = np.asarray(pcls)[np.abs(u - 0.5) > (0.2 if h > cfg.split_tol else cfg.max_length)]
        assert np.all(at_step == want)
        assert np.all(away == G.TRAVERSABLE)


def test_step_ahead_found_against_stored_heights():
    # A 0.12 m ledge across the road at x = 4: flat in every scan, found by the grid test.
    res = 0.02
    xs = np.arange(-2.0, 11.0 + 1e-9, res)
    h = np.where(xs >= 4.0 - 1e-9, 0.12, 0.0)[:, None] * np.ones((1, int(round(6.0 / res)) + 1))
    terrain = tr.Terrain(h, (-2.0, -3.0), res)
    poses = straight_poses(length=2.5)
    grids, _ = run(terrain, poses, seed=2)
    m = merge(grids, SPEC, G.anchor_poses(grids, jnp.asarray(poses)), MAP)
    cls, step = np.asarray(m.classes), np.asarray(m.step_votes)
    cx = MAP.x0 + (np.arange(MAP.nx) + 0.5) * MAP.cell
    cy = MAP.y0 + (np.arange(MAP.ny) + 0.5) * MAP.cell
    ledge = (np.abs(cx - 4.0) < 0.1)[:, None] & (np.abs(cy) < 1.0)[None, :]
    assert (cls[ledge] != G.UNKNOWN).mean() > 0.9
    # Every column across the road has an obstacle cell at the ledge (either side of it).
    cols = (cls[np.abs(cx - 4.0) < 0.1] == G.OBSTACLE).any(0)[np.abs(cy) < 1.0]
    assert cols.mean() > 0.95
    assert step[ledge].sum() > 0 and np.asarray(m.votes)[..., 2][ledge].sum() == 0
    away = (np.abs(cx - 4.0) > 0.3)[:, None] & (cls != G.UNKNOWN)
    assert np.all(cls[away] != G.OBSTACLE)


def assign_reference(poses, box, max_grids, can=None):
    can = np.ones(len(poses), bool) if can is None else can
    anchors, gs, a, last = [0], [], poses[0], 0
    for t, p in enumerate(poses):
        if can[t]:
            last = t
        c, s = np.cos(a[2]), np.sin(a[2])
        lx, ly = c * (p[0] - a[0]) + s * (p[1] - a[1]), -s * (p[0] - a[0]) + c * (p[1] - a[1])
        if (not (box[0] <= lx <= box[1] and box[2] <= ly <= box[3]) and len(anchors) < max_grids
                and last > anchors[-1]):
            anchors.append(last)
            a = poses[last]
        gs.append(len(anchors) - 1)
    return gs, anchors


def test_assign_subgrids_matches_reference_and_flags_overflow():
    rng = np.random.default_rng(0)
    t = np.linspace(0, 8, 120)
    poses = np.stack([3 * np.cos(0.4 * t), 2 * np.sin(0.5 * t) + 0.1 * t, 0.3 * t,
                      rng.normal(0, 0.01, 120), rng.normal(0, 0.01, 120)], -1)
    gs, anchors, over = G.assign_subgrids(poses, SPEC)
    want_gs, want_anchors = assign_reference(poses, SPEC.keep_box, SPEC.max_grids)
    np.testing.assert_array_equal(np.asarray(gs), want_gs)
    a = np.asarray(anchors)
    np.testing.assert_array_equal(a[a >= 0], want_anchors)
    small = G.GridSpec(cell=0.1, nx=60, ny=60, x0=-1.0, y0=-3.0,
                       keep_box=(-0.5, 1.5, -1.0, 1.0), max_grids=2)
    assert bool(G.assign_subgrids(poses, small)[2])
    assert not bool(over) or len(want_anchors) == SPEC.max_grids
    # Anchors only at SAM poses (every 7th scan-rate pose): the latest one before leaving.
    can = np.arange(120) % 7 == 0
    gs, anchors, _ = G.assign_subgrids(poses, SPEC, jnp.asarray(can))
    want_gs, want_anchors = assign_reference(poses, SPEC.keep_box, SPEC.max_grids, can)
    np.testing.assert_array_equal(np.asarray(gs), want_gs)
    a = np.asarray(anchors)
    np.testing.assert_array_equal(a[a >= 0], want_anchors)
    assert len(want_anchors) >= 3 and np.all(a[a >= 0] % 7 == 0)
    with pytest.raises(ValueError, match="anchor_steps"):
        G.assign_subgrids(poses, SPEC, jnp.ones(10, bool))


@pytest.mark.parametrize("kind", ["translate", "rotate90", "one_grid"])
def test_subgrids_move_with_their_anchor(flat_run, kind):
    _, poses, grids, _ = flat_run
    # Content to track: the Z layer (per-cell mean height) is NaN where unseen.
    sym = G.MapSpec(x0=-8.0, y0=-8.0, cell=0.1, nx=160, ny=160)
    anchors = G.anchor_poses(grids, jnp.asarray(poses))
    base = merge(grids, SPEC, anchors, sym)
    seen = np.asarray(base.count) > 0
    if kind == "translate":
        moved = anchors.at[:, 0].add(1.0).at[:, 1].add(-0.5)
        m = merge(grids, SPEC, moved, sym)
        np.testing.assert_array_equal(np.asarray(m.count)[10:, :-5], np.asarray(base.count)[:-10, 5:])
        np.testing.assert_array_equal(np.asarray(m.classes)[10:, :-5], np.asarray(base.classes)[:-10, 5:])
    elif kind == "rotate90":
        # Rotating every anchor by +90 deg about the map origin rotates the map.
        moved = G.anchors_in_frame(anchors, jnp.array([0.0, 0.0, np.pi / 2]))
        m = merge(grids, SPEC, moved, sym)
        np.testing.assert_array_equal(np.asarray(m.count), np.rot90(np.asarray(base.count)))
    else:
        # Moving one anchor moves only that grid's cells (grids overlap, so compare counts).
        k = 1
        moved = anchors.at[k, 1].add(2.0)
        m = merge(grids, SPEC, moved, sym)
        only_k = grids.__class__(**{f: (getattr(grids, f) * (np.arange(SPEC.max_grids) == k).reshape(
            (-1,) + (1,) * (getattr(grids, f).ndim - 1)) if f in ("count",) else getattr(grids, f))
            for f in grids.__dataclass_fields__})
        ck = np.asarray(merge(only_k, SPEC, anchors, sym).count)
        ck_moved = np.asarray(merge(only_k, SPEC, moved, sym).count)
        np.testing.assert_array_equal(ck_moved[:, 20:], ck[:, :-20])
        np.testing.assert_allclose(np.asarray(m.count) - ck_moved, np.asarray(base.count) - ck)
    assert seen.sum() > 2000


def test_shared_map_in_other_frame_matches_own_map(step_run):
    terrain, poses, _ = step_run
    # The same drive recorded by vehicle Q in its own frame: T_PQ = Q's origin in P's frame.
    T_PQ = np.array([0.7, -0.4, 0.3])
    c, s = np.cos(T_PQ[2]), np.sin(T_PQ[2])
    dx, dy = poses[:, 0] - T_PQ[0], poses[:, 1] - T_PQ[1]
    poses_q = poses.copy()
    poses_q[:, 0], poses_q[:, 1] = c * dx + s * dy, -s * dx + c * dy
    poses_q[:, 2] = poses[:, 2] - T_PQ[2]
    keys = jax.random.split(jax.random.PRNGKey(1), len(MOUNTS))
    ranges = tuple(simulate_scans(k, terrain, poses, m).ranges for k, m in zip(keys, MOUNTS))
    grids_p = pipeline(jnp.asarray(poses), ranges, MOUNTS, SPEC)
    grids_q = pipeline(jnp.asarray(poses_q), ranges, MOUNTS, SPEC)
    own = merge(grids_p, SPEC, G.anchor_poses(grids_p, jnp.asarray(poses)), MAP)
    shared = merge(grids_q, SPEC, G.anchors_in_frame(G.anchor_poses(grids_q, jnp.asarray(poses_q)),
                                                     jnp.asarray(T_PQ)), MAP)
    frac, n = G.cell_agreement(own.classes, shared.classes)
    assert int(n) > 1500 and float(frac) > 0.99
    # A wrong alignment disagrees on the curb cells.
    wrong = merge(grids_q, SPEC, G.anchors_in_frame(G.anchor_poses(grids_q, jnp.asarray(poses_q)),
                                                    jnp.asarray(T_PQ + np.array([0, 0.5, 0]))), MAP)
    own_obs = np.asarray(own.classes) == G.OBSTACLE
    assert (np.asarray(wrong.classes)[own_obs] == G.OBSTACLE).mean() < 0.2


def test_features_layer_from_landmarks(flat_run):
    _, poses, grids, _ = flat_run
    lm = jnp.array([[1.05, 0.25], [3.0, -1.0], [np.nan, 0.0], [100.0, 0.0]])
    m = merge(grids, SPEC, G.anchor_poses(grids, jnp.asarray(poses)), MAP, G.TraversabilityConfig(), lm)
    f = np.asarray(m.features)
    assert f[20, 32] == 0 and f[40, 20] == 1 and (f >= 0).sum() == 2


def test_malformed_scans_do_not_crash(flat_run):
    _, poses, _, ranges = flat_run
    r = [np.array(x) for x in ranges]
    r[0][5] = np.nan                       # a NaN scan
    r[0][6] = float(MOUNTS[0].max_range)   # all max-range returns
    r[1][7, 2:] = np.inf                   # only two valid points
    r[1][8, :-1] = np.nan                  # one valid point
    r[1][9, ::2] = -1.0                    # negative ranges
    est = np.array(poses)
    est[10] = np.nan                       # a NaN pose
    grids = pipeline(jnp.asarray(est), tuple(jnp.asarray(x) for x in r), MOUNTS, SPEC)
    for f in ("count", "z_sum", "votes", "step_votes", "cost_sum"):
        assert np.all(np.isfinite(np.asarray(getattr(grids, f))))
    clean = pipeline(jnp.asarray(poses), ranges, MOUNTS, SPEC)
    np.testing.assert_array_equal(np.asarray(grids.anchor_index), np.asarray(clean.anchor_index))
    # Only the malformed scans' points are missing.
    assert 0 < float(clean.count.sum() - grids.count.sum()) <= 2 * 6 * len(ANGLES)
    m = merge(grids, SPEC, G.anchor_poses(grids, jnp.asarray(poses)), MAP)
    cls = np.asarray(m.classes)
    assert np.all(cls[cls != G.UNKNOWN] == G.TRAVERSABLE)
    with pytest.raises(ValueError, match="poses"):
        G.scans_to_subgrids(jnp.zeros((T, 3)), ranges, MOUNTS, SPEC)
    with pytest.raises(ValueError, match="ranges"):
        G.scans_to_subgrids(jnp.asarray(poses), (ranges[0][:, :10], ranges[1]), MOUNTS, SPEC)
    with pytest.raises(ValueError, match="lasers"):
        G.scans_to_subgrids(jnp.asarray(poses), ranges[:1], MOUNTS, SPEC)
    with pytest.raises(ValueError, match="keep_box"):
        G.GridSpec(keep_box=(1.0, 2.0, -1.0, 1.0))


@pytest.mark.parametrize("sam_every", [1, 4])
def test_build_subgrids_equals_step_by_step_insertion(sam_every):
    rng = np.random.default_rng(5)
    Tn, P = 40, 400
    t = np.linspace(0, 6, Tn)
    poses = np.stack([t, 0.3 * np.sin(t), 0.2 * np.sin(0.5 * t), np.zeros(Tn), np.zeros(Tn)], -1)
    fwd = rng.uniform(0.5, 1.5, (Tn, P))
    lat = rng.uniform(-1.5, 1.5, (Tn, P))
    c, s = np.cos(poses[:, 2:3]), np.sin(poses[:, 2:3])
    px = poses[:, :1] + c * fwd - s * lat
    pts = np.stack([px, poses[:, 1:2] + s * fwd + c * lat,
                    np.where((lat > 1.0) | (px > 3.0), 0.12, 0.0) + rng.normal(0, 0.01, (Tn, P))], -1)
    valid = rng.random((Tn, P)) > 0.1
    cls = rng.integers(0, 4, (Tn, P))
    cost = rng.random((Tn, P))
    spec = G.GridSpec(cell=0.1, nx=40, ny=60, x0=-1.0, y0=-3.0, keep_box=(-0.5, 1.0, -0.5, 0.5),
                      max_grids=8)
    can = jnp.asarray(np.arange(Tn) % sam_every == 0)  # poses that may anchor (SAM poses)
    fast = jax.jit(G.build_subgrids, static_argnums=5)(poses, pts, valid, cls, cost, spec,
                                                       G.TraversabilityConfig(), can)
    gs, anchors, _ = G.assign_subgrids(poses, spec, can)
    assert np.all(np.asarray(anchors)[np.asarray(anchors) >= 0] % sam_every == 0)
    slow = G.empty_subgrids(spec)
    slow = slow.__class__(**{**{f: getattr(slow, f) for f in slow.__dataclass_fields__},
                             "anchor_index": anchors})
    ins = jax.jit(G.insert_points, static_argnums=1)
    for k in range(Tn):
        a = poses[int(anchors[int(gs[k])])]
        slow = ins(slow, spec, gs[k], a, poses[k], pts[k], valid[k], cls[k], cost[k])
    assert int(np.asarray(anchors >= 0).sum()) >= 3
    assert float(fast.step_votes.sum()) > 10
    for f in ("count", "votes", "step_votes", "dropped", "anchor_index"):
        np.testing.assert_array_equal(np.asarray(getattr(fast, f)), np.asarray(getattr(slow, f)))
    for f in ("z_sum", "z_sq", "z_min", "z_max", "cost_sum"):
        np.testing.assert_allclose(np.asarray(getattr(fast, f)), np.asarray(getattr(slow, f)),
                                   atol=1e-12)

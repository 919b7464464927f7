"""The traversability experiment end to end with tiny settings, and the library pieces it
drives (:mod:`jaxsam.simulation.traversability`, :mod:`jaxsam.simulation.road_csam`,
:func:`jaxsam.grids.map_metrics`, :mod:`jaxsam.plotting.traversability`)."""

import json

import numpy as np
import pytest

from jaxsam import grids as G
from jaxsam.cli import main

KEYS = ("obstacle_precision", "obstacle_recall", "traversable_accuracy",
        "shared_map_cell_agreement", "scans_per_s")


def test_traversability_command_is_registered(capsys):
    with pytest.raises(SystemExit) as e:
        main(["traversability", "--help"])
    assert e.value.code == 0
    assert "--scenario" in capsys.readouterr().out


@pytest.mark.slow  # ~36 s of CPU, mostly compiling the vertical EKF and the grid pipeline
def test_traversability_command_writes_metrics_and_maps(tmp_path):
    out = tmp_path / "trav"
    rc = main(["traversability", "--out", str(out), "--duration", "7", "--dt", "0.1",
               "--beams", "61", "--bench-batch", "64"])
    assert rc == 0
    env = json.loads((out / "metrics.json").read_text())
    assert env["command"] == "traversability" and env["args"]["beams"] == 61
    m = env["metrics"]
    for k in KEYS:
        assert k in m, k
    # Reference run (seed 0, CPU, x64): precision 1.000, recall 1.000, traversable accuracy
    # 0.803 over 2091 cells, shared-map agreement 0.907 (0.880 before the joint solve).
    assert m["obstacle_precision"] > 0.95 and m["obstacle_recall"] > 0.95
    assert m["traversable_accuracy"] == pytest.approx(0.803, abs=0.03)
    assert m["pose_sources"]["ekf"]["n_cells"] == pytest.approx(2091, rel=0.05)
    assert m["shared_map_cell_agreement"] == pytest.approx(0.907, abs=0.03)
    # The joint solve improves the shared map over the first rendezvous' alignment.
    assert m["shared_map_cell_agreement"] > m["shared_map_cell_agreement_before_resolve"]
    # The vertical EKF's pitch places obstacles better than flat ground (0.685) and the
    # IMU alone (0.151).
    assert m["obstacle_precision"] > m["obstacle_precision_flat"] + 0.2
    assert m["obstacle_precision_flat"] > m["obstacle_precision_imu"] + 0.2
    assert m["scans_per_s"] > 1000  # 15k measured on a loaded 2-core machine
    assert set(m["pose_sources"]) == {"ekf", "flat", "imu", "truth"}
    # x, y, psi from C-SAM; sub-grids anchored to SAM poses and moved by the re-solve.
    assert m["csam"]["joint_status"] == 0 and m["resolve"]["anchor_steps_are_sam_poses"]
    assert 0.7 < m["csam"]["joint_chi2"] / m["csam"]["joint_dof"] < 1.4  # 149 / 139
    for png in ("maps.png", "shared_map.png", "z_layer.png"):
        assert (out / png).stat().st_size > 10_000


def test_interpolate_sam_is_sam_pose_plus_odometry():
    import jax.numpy as jnp

    from jaxsam.simulation.road_csam import interpolate_sam
    from jaxsam.geometry import between, compose

    rng = np.random.default_rng(0)
    T, r = 23, 5
    odo = np.cumsum(rng.normal(0, 0.1, (T, 3)), 0)
    sam_index = np.arange(0, T, r)
    sam = odo[sam_index] + rng.normal(0, 0.2, (sam_index.size, 3))
    got = np.asarray(interpolate_sam(jnp.asarray(sam), jnp.asarray(odo), sam_index))
    np.testing.assert_allclose(got[sam_index], sam, atol=1e-12)  # SAM steps: the SAM pose
    for k in (3, 7, 22):
        j = k // r
        want = np.asarray(compose(jnp.asarray(sam[j]), between(jnp.asarray(odo[j * r]), jnp.asarray(odo[k]))))
        np.testing.assert_allclose(got[k], want, atol=1e-12)
    # Relative motion between scans of one SAM interval is the odometry's.
    np.testing.assert_allclose(np.asarray(between(jnp.asarray(got[11]), jnp.asarray(got[14]))),
                               np.asarray(between(jnp.asarray(odo[11]), jnp.asarray(odo[14]))), atol=1e-12)


@pytest.mark.slow  # three LM compiles (~20 s CPU)
def test_simulate_csam_on_a_straight_drive():
    import jax

    from jaxsam.simulation.road_csam import ROAD_SENSOR, simulate_csam
    from jaxsam.simulation.traversability import roadside_landmarks

    T, dt = 400, 0.05
    x = 0.5 * np.arange(T) * dt
    P = np.stack([x, np.zeros(T), np.zeros(T)], 1)
    Q = np.stack([x + 1.5, np.full(T, -0.7), np.zeros(T)], 1)
    cs = simulate_csam(jax.random.PRNGKey(0), [P, Q], dt, 20, roadside_landmarks(jax.random.PRNGKey(1)),
                       ROAD_SENSOR)
    info = cs.info
    assert info["joint_status"] == 0 and info["sam_poses_per_vehicle"] == 20
    # chi2 of a consistent simulation: inside a wide band around its dof.
    assert 0.7 < info["joint_chi2"] / info["joint_dof"] < 1.4
    np.testing.assert_allclose(np.asarray(cs.true_alignment), [1.5, -0.7, 0.0], atol=1e-12)
    err = np.asarray(cs.alignment - cs.true_alignment)
    assert np.all(np.abs(err[:2]) < 0.1) and abs(err[2]) < np.deg2rad(1.0)
    assert info["pose_rmse_m"]["P_joint"] < 0.1 and info["pose_rmse_m"]["Q_joint"] < 0.15
    np.testing.assert_allclose(np.asarray(cs.joint[0][0]), 0.0, atol=1e-12)  # P's origin fixed


MS = G.MapSpec(x0=0.0, y0=0.0, cell=0.1, nx=10, ny=8)


def test_map_metrics_counts_against_hand_made_maps():
    truth = np.full((10, 8), G.TRAVERSABLE)
    truth[5, :] = G.OBSTACLE  # a wall across x = 0.5 m
    observed = np.ones((10, 8), bool)
    observed[:, 6:] = False  # two rows never seen
    pred = truth.copy()
    pred[5, 0:3] = G.TRAVERSABLE  # 3 obstacle cells missed
    pred[6, 5] = G.OBSTACLE  # one cell off the wall (within one cell of it)
    pred[0, 0] = G.OBSTACLE  # one false obstacle far from it
    pred[9, 5] = G.UNKNOWN  # not counted
    m = G.map_metrics(pred, truth, observed)
    assert m["n_cells"] == 10 * 6 - 1 and m["n_true_obstacle_cells"] == 6
    assert m["n_pred_obstacle_cells"] == 3 + 2
    assert m["obstacle_precision"] == pytest.approx(4 / 5)  # (0, 0) is 5 cells off
    assert m["obstacle_recall"] == pytest.approx(4 / 6)  # (5, 0), (5, 1) have no obstacle next to them
    assert m["traversable_accuracy"] == pytest.approx((59 - 3 - 2) / 59)
    strict = G.map_metrics(pred, truth, observed, tol=0)
    assert strict["obstacle_precision"] == pytest.approx(3 / 5)
    assert strict["obstacle_recall"] == pytest.approx(3 / 6)
    none = G.map_metrics(np.full((10, 8), G.UNKNOWN), truth, observed)  # an all-unknown map
    assert none["n_cells"] == 0 and np.isnan(none["obstacle_precision"])
    assert np.isnan(none["traversable_accuracy"]) and none["obstacle_recall"] == 0.0


def test_observed_cells_bins_valid_points_only():
    pts = np.array([[0.05, 0.05, 0.0], [0.95, 0.75, 1.0], [0.55, 0.35, 0.0], [5.0, 5.0, 0.0],
                    [0.25, 0.25, 0.0]])
    valid = np.array([True, True, True, True, False])
    m = G.observed_cells(pts, valid, MS)
    assert m.shape == (10, 8) and m.sum() == 3  # one point outside the map, one invalid
    assert m[0, 0] and m[9, 7] and m[5, 3] and not m[2, 2]


def test_ground_truth_marks_a_curb_and_nothing_on_level_ground():
    import jax.numpy as jnp

    from jaxsam.simulation import terrain as tr
    from jaxsam.simulation.traversability import ground_truth

    ter = tr.flat((0.0, 4.0, 0.0, 2.0), 0.05)
    h = np.zeros(ter.heights.shape)
    h[:, 21:] = 0.12  # a 0.12 m curb at y = 1.05 m
    ter = tr.Terrain(jnp.asarray(h), ter.origin, 0.05)
    ms = G.MapSpec(x0=0.0, y0=0.0, cell=0.1, nx=40, ny=20)
    cls = ground_truth(ter, ms, step_height=0.08, max_slope=np.deg2rad(20.0))
    obst_rows = np.nonzero((cls == G.OBSTACLE).any(axis=0))[0]
    np.testing.assert_array_equal(obst_rows, [10])  # the cell row holding y = 1.0-1.1 m
    assert (cls[:, 10] == G.OBSTACLE).all()
    assert (cls[:, :9] == G.TRAVERSABLE).all() and (cls[:, 12:] == G.TRAVERSABLE).all()


def test_pivot_pose_and_mounts_on_level_ground():
    import jax.numpy as jnp

    from jaxsam.simulation.traversability import mounts_for, pivot_pose
    from jaxsam.vertical import Vehicle

    v = Vehicle()
    b = float(v.wheel_dist)
    T = 4
    x_front = jnp.linspace(1.0, 2.5, T)
    pose = np.asarray(pivot_pose(v, x_front, jnp.full(T, 0.3), jnp.zeros(T), jnp.zeros(T), -0.7))
    np.testing.assert_allclose(pose[:, 0], np.asarray(x_front) - 0.5 * b)  # mid-wheelbase
    np.testing.assert_allclose(pose[:, 1:], np.tile([-0.7, 0.0, 0.3, 0.0], (T, 1)))
    # nose up by theta: the pivot sits behind and above the front axle
    th = 0.1
    up = np.asarray(pivot_pose(v, x_front, jnp.zeros(T), jnp.full(T, th), jnp.zeros(T), 0.0))
    np.testing.assert_allclose(up[:, 0], np.asarray(x_front) - 0.5 * b * np.cos(th))
    np.testing.assert_allclose(up[:, 3], 0.5 * b * np.sin(th))
    mounts = mounts_for(v, 31)
    assert len(mounts) == len(np.asarray(v.laser_tilt)) and mounts[0].n_beams == 31
    np.testing.assert_allclose(mounts[0].offset[0], 0.5 * b + float(np.asarray(v.laser_mount)[0, 0]))


def test_subgrid_polygons_follow_their_anchors():
    from jaxsam.plotting.traversability import subgrid_polygons

    spec = G.GridSpec(cell=0.1, nx=20, ny=10, x0=-1.0, y0=-0.5)
    anchors = np.array([[0.0, 0.0, 0.0], [3.0, 1.0, np.pi / 2], [np.nan, 0.0, 0.0]])
    polys = subgrid_polygons(anchors, spec)
    assert len(polys) == 2  # the NaN anchor is skipped
    np.testing.assert_allclose(polys[0], [[-1.0, -0.5], [1.0, -0.5], [1.0, 0.5], [-1.0, 0.5]])
    np.testing.assert_allclose(polys[1], [[3.5, 0.0], [3.5, 2.0], [2.5, 2.0], [2.5, 0.0]], atol=1e-12)

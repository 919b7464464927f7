"""The traversability experiment end to end with tiny settings."""

import json

import pytest

pytest.importorskip("jaxsam.simulation.vertical")

from jaxsam.cli import main  # noqa: E402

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
    m = json.loads((out / "metrics.json").read_text())
    for k in KEYS:
        assert k in m, k
    for k in KEYS[:4]:
        assert m[k] is None or 0.0 <= m[k] <= 1.0, (k, m[k])
    assert m["scans_per_s"] > 0
    assert set(m["pose_sources"]) == {"ekf", "flat", "imu", "truth"}
    # x, y, psi from C-SAM; sub-grids anchored to SAM poses and moved by the re-solve.
    assert m["csam"]["joint_status"] == 0 and m["resolve"]["anchor_steps_are_sam_poses"]
    assert 0 <= m["shared_map_cell_agreement_before_resolve"] <= 1
    for png in ("maps.png", "shared_map.png", "z_layer.png"):
        assert (out / png).stat().st_size > 10_000


def test_interpolate_sam_is_sam_pose_plus_odometry():
    import jax.numpy as jnp
    import numpy as np

    from jaxsam.experiments.traversability import interpolate_sam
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
    import numpy as np

    from jaxsam.experiments.traversability import ROAD_SENSOR, roadside_landmarks, simulate_csam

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

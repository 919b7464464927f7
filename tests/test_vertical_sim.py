"""The vertical-problem simulator against the model's closed forms, and the experiment."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsam import vertical as V
from jaxsam.simulation import terrain as T
from jaxsam.simulation import vertical as SV
from jaxsam.vertical import _model as M


@pytest.fixture(scope="module")
def drive():
    vehicle = V.Vehicle()
    cfg = SV.DriveConfig(duration=30.0)
    sim = jax.jit(lambda k: SV.simulate_drive(k, T.corridor(), vehicle, cfg))
    return vehicle, cfg, sim(jax.random.PRNGKey(5)), sim(jax.random.PRNGKey(6)), sim


def test_truth_satisfies_eq22_and_eq23(drive):
    vehicle, cfg, (truth, inputs), _, _ = drive
    xt = SV.truth_states(truth)
    b = vehicle.wheel_dist
    # eq. 23 holds exactly for the true contacts
    np.testing.assert_allclose(truth.z_rear - truth.z_front,
                               b * jnp.sin(truth.theta_r - truth.theta_s), atol=1e-9)
    np.testing.assert_allclose(jnp.hypot(truth.x_front - truth.x_rear,
                                         truth.z_front - truth.z_rear), b, atol=1e-9)
    # eq. 22 at the true state gives [range, 0, 0] (eq. 17 is first order: < 1 mm)
    for i in range(vehicle.n_lasers):
        l = jax.vmap(lambda x: M.laser_vector(vehicle, x[0], x[2], x[M.i_d(i)], x[M.i_h(i)], i))(xt)
        np.testing.assert_allclose(l[:, 0], truth.ranges[:, i], atol=1e-3)
        np.testing.assert_allclose(l[:, 2], 0.0, atol=1e-3)
        # the hit is on the terrain
        np.testing.assert_allclose(truth.hit_z[:, i],
                                   SV.ground_height_along(T.corridor(), truth.hit_x[:, i], cfg.y),
                                   atol=1e-6)
    # the drive climbs the corridor: pitch goes negative (uphill) by about the slopes
    assert float(jnp.min(truth.alpha)) < -2.0 * M.DEG


def test_sensor_noise_statistics_and_seeding(drive):
    vehicle, cfg, (truth, inputs), (truth2, inputs2), sim = drive
    noise = SV.SensorNoise()
    r_err = np.asarray(inputs.ranges - truth.ranges).ravel()
    assert np.std(r_err) == pytest.approx(noise.range, rel=0.1)
    moving = np.asarray(inputs.dx) > 0
    imu_err = np.asarray(inputs.imu_pitch - truth.theta_r)
    assert np.mean(imu_err) == pytest.approx(float(truth.bias), abs=0.1 * M.DEG)
    assert np.std(imu_err[moving]) == pytest.approx(noise.imu, rel=0.1)
    assert np.std(imu_err[~moving]) == pytest.approx(noise.imu_rest, rel=0.25)
    assert np.std(np.asarray(inputs.gyro_rate - truth.omega_r)) == pytest.approx(noise.gyro, rel=0.1)
    np.testing.assert_allclose(jnp.sum(inputs.dx), truth.x_front[-1] - truth.x_init, atol=0.05)
    assert not np.allclose(inputs.ranges, inputs2.ranges)
    again = sim(jax.random.PRNGKey(5))[1]
    np.testing.assert_array_equal(np.asarray(again.ranges), np.asarray(inputs.ranges))


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["corridor", "curb", "rough"])
def test_experiment_writes_metrics_and_figures(tmp_path, scenario):
    from jaxsam.cli import main
    out = tmp_path / scenario
    assert main(["vertical", "--scenario", scenario, "--runs", "2", "--duration", "8",
                 "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())["metrics"]
    for k in ("ground_rmse_ekf", "ground_rmse_flat", "ground_rmse_imu", "pitch_rmse_ekf",
              "pitch_rmse_imu", "anees", "anees_bounds", "lost_track_fraction",
              "nees_by_state", "start_tilt_sigma_deg"):
        assert k in m, k
    assert set(m["nees_by_state"]) == set(V.state_names(2)) and m["start_tilt_sigma_deg"] == 0.0
    assert len(m["anees_bounds"]) == 2 and m["anees_bounds"][0] < 1.0 < m["anees_bounds"][1]
    assert m["pitch_rmse_ekf"] < m["pitch_rmse_imu"]
    assert m["lost_track_fraction"] == 0.0
    for f in ("fig16_pitch.png", "fig17_ground_profile.png", "anees.png"):
        assert (out / f).stat().st_size > 10_000


def test_cli_noise_override_replaces_one_sigma_and_names_bad_input():
    from jaxsam.experiments.vertical import _override_noise
    base = V.NoiseParams()
    p = _override_noise(base, ["slope=0.011", "gyro=0.02"])
    assert p.slope == 0.011 and p.gyro == 0.02
    assert p._replace(slope=base.slope, gyro=base.gyro) == base
    for spec, msg in [("slop=0.1", "NAME one of"), ("slope", "NAME one of"),
                      ("slope=abc", "not a number"), ("slope=-1", "> 0"), ("slope=nan", "> 0")]:
        with pytest.raises(SystemExit, match=msg):
            _override_noise(base, [spec])


def test_tilted_world_moves_the_start_pitch_and_keeps_the_sensor_draws(drive):
    # terrain.tilted shears the corridor by -tan(d) x about the start: the start patch is level,
    # so the wheel line, the body at rest and the IMU at rest all move by exactly d; the
    # ground-relative geometry (ranges, suspension) is that of the level world to O(d^2)
    vehicle, cfg, (truth, inputs), _, _ = drive
    d = 0.3 * M.DEG
    t2, i2 = jax.jit(lambda k: SV.simulate_drive(
        k, T.tilted(T.corridor(), d, cfg.x_start), vehicle, cfg))(jax.random.PRNGKey(5))
    rest = np.asarray(inputs.dx) == 0
    np.testing.assert_allclose(np.asarray(t2.alpha - truth.alpha)[rest], d, atol=1e-9)
    np.testing.assert_allclose(np.asarray(t2.theta_r - truth.theta_r)[rest], d, atol=1e-9)
    np.testing.assert_allclose(np.asarray(i2.imu_pitch - inputs.imu_pitch)[rest], d, atol=1e-9)
    np.testing.assert_allclose(np.asarray(t2.theta_s), np.asarray(truth.theta_s), atol=1e-4 * M.DEG)
    np.testing.assert_allclose(np.asarray(i2.ranges), np.asarray(inputs.ranges), atol=2e-4)
    assert float(t2.bias) == float(truth.bias)
    np.testing.assert_allclose(
        T.height_gradient(T.tilted(T.flat(), d), jnp.array([[3.0, 0.0]]))[0, 0], -np.tan(d),
        atol=1e-12)


def test_cli_start_tilt_takes_the_prior_sigma_or_degrees_and_names_bad_input():
    from jaxsam.experiments.vertical import _start_tilt_sigma
    vehicle = V.Vehicle()
    prior = V.default_prior(vehicle)
    np.testing.assert_allclose(_start_tilt_sigma("prior", prior),
                               np.arctan(np.sqrt(2.0) * 0.002 / vehicle.wheel_dist), rtol=1e-12)
    assert _start_tilt_sigma("0.5", prior) == pytest.approx(0.5 * M.DEG)
    assert _start_tilt_sigma("0", prior) == 0.0
    for spec, msg in [("abc", "degrees or 'prior'"), ("-1", ">= 0"), ("nan", ">= 0")]:
        with pytest.raises(SystemExit, match=msg):
            _start_tilt_sigma(spec, prior)


def test_prior_ground_follows_the_start_patch_as_a_tilted_world_does():
    # default_prior(ground_follows_patch=True): h_i and s_i regress on the wheel line alpha
    # with -d_i and -1, as the simulated truth of a tilted world does at the first step (the
    # sensitivities by central differences in the tilt); their marginals are those of the
    # independent prior plus alpha's share, and without the option the cross terms vanish
    vehicle = V.Vehicle()
    drive = SV.DriveConfig(duration=0.5)
    d = 0.2 * M.DEG

    def first_state(tilt):
        tr, _ = SV.simulate_drive(jax.random.PRNGKey(2), T.tilted(T.corridor(), tilt, drive.x_start),
                                  vehicle, drive, SV.SensorNoise(range=0.0, body=0.0))
        x = SV.truth_states(tr)[0]
        return x, tr.alpha[0]

    (xp, ap), (xm, am) = jax.jit(first_state)(d), jax.jit(first_state)(-d)
    sens = np.asarray((xp - xm) / (ap - am))
    prior = V.default_prior(vehicle)
    cov = np.asarray(prior.cov)
    va = cov[M.I_THETA_R, M.I_THETA_R] - cov[M.I_THETA_S, M.I_THETA_S]
    for i in range(vehicle.n_lasers):
        for j in (M.i_h(i), M.i_s(i)):
            assert cov[j, M.I_THETA_R] / va == pytest.approx(sens[j], rel=0.02, abs=1e-3)
            assert cov[j, M.I_THETA_S] == 0.0
    assert abs(sens[M.i_d(0)]) < 0.05 and cov[M.i_d(0), M.I_THETA_R] == 0.0
    old = np.asarray(V.default_prior(vehicle, ground_follows_patch=False).cov)
    h = [M.i_h(i) for i in range(vehicle.n_lasers)]
    np.testing.assert_allclose(np.diag(cov)[h], np.diag(old)[h], rtol=1e-12)
    assert np.count_nonzero(old - np.diag(np.diag(old))) == 4   # (theta_r, theta_s), (omega_r, omega_s)
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_default_slope_walk_is_the_corridors_slope_change_per_metre():
    """Issue 15, eleventh pass: ``NoiseParams.slope`` is the corridor's slope variogram per
    metre, ``E[(s(x + D) - s(x))^2] / D`` at D = 1 m (beyond the kinks' 0.3 m blend), from the
    terrain the simulator ray-casts; and, in closed form, the profile's squared slope changes
    (two of 2 deg, two of 5 deg) over the 38 m path. The walk before (0.1) was 25x that
    variance."""
    from jaxsam.simulation.terrain import height_gradient
    xs = np.arange(0.0, 36.0, 0.01)
    s = np.asarray(height_gradient(T.corridor(), jnp.stack([xs, 0.0 * xs], -1))[..., 0])
    q_1m = np.sqrt(np.mean((s[100:] - s[:-100]) ** 2) / 1.0)
    steps = np.tan(np.deg2rad([2.0, 2.0, 5.0, 5.0]))
    q_closed = np.sqrt(np.sum(steps ** 2) / 38.0)
    assert q_1m == pytest.approx(q_closed, rel=0.05)
    assert V.NoiseParams().slope == pytest.approx(q_1m, rel=0.1)

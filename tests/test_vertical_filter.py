"""The vertical EKF: exact Kalman filter on a linear special case, gating on a ground step,
NLL gradients against finite differences, bad inputs, and a consistency smoke test."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsam import vertical as V
from jaxsam.simulation import terrain as T
from jaxsam.simulation import vertical as SV
from jaxsam.vertical import _model as M

DEG = np.pi / 180
DRIVE = SV.DriveConfig(duration=16.0)  # 320 steps: standstill, ramp, ~6.5 m
STEP_X = 7.0


@pytest.fixture(scope="module")
def setup():
    vehicle = V.Vehicle()
    prior = V.default_prior(vehicle)
    extent = (-2.0, 16.0, -1.0, 1.0)
    flat = T.flat(extent, 0.05)
    xs, _ = T.node_coordinates(flat)
    step = T.Terrain(jnp.broadcast_to(jnp.where(xs >= STEP_X, 0.1, 0.0)[:, None],
                                      flat.heights.shape), flat.origin, flat.resolution)
    sim = jax.jit(lambda key, ter: SV.simulate_drive(key, ter, vehicle, DRIVE))
    runs = {name: sim(jax.random.PRNGKey(3), ter) for name, ter in (("flat", flat), ("step", step))}
    cfg = V.config_for(runs["flat"][1], vehicle, prior)
    filt = jax.jit(lambda p, inputs, truth: V.vertical_filter(p, inputs, vehicle, prior, cfg,
                                                              truth=truth))
    return dict(vehicle=vehicle, prior=prior, cfg=cfg, runs=runs, filt=filt, terrain=step)


def test_filter_runs_and_is_consistent_on_flat_ground(setup):
    truth, inputs = setup["runs"]["flat"]
    xt = SV.truth_states(truth)
    out = setup["filt"](V.NoiseParams(), inputs, xt)
    n = xt.shape[1]
    assert out.mean.shape == (DRIVE.n_steps, n) and bool(jnp.all(jnp.isfinite(out.mean)))
    assert out.grid.z.shape == (setup["cfg"].n_cells,)
    # single-run NEES averaged over time: chi2(n) per step; a broken filter is orders off
    assert 0.2 < float(jnp.mean(out.nees)) / n < 3.0
    # ground heights near zero, pitch far better than the raw IMU
    assert float(jnp.max(jnp.abs(out.ground_z))) < 0.03
    err_ekf = float(jnp.sqrt(jnp.mean((out.mean[:, 0] - truth.theta_r) ** 2)))
    err_imu = float(jnp.sqrt(jnp.mean((inputs.imu_pitch - truth.theta_r) ** 2)))
    assert err_ekf < 0.5 * err_imu
    # per-step NLL terms are the Gaussian innovation terms: finite
    assert bool(jnp.isfinite(out.nll)) and out.nll_steps.shape == (DRIVE.n_steps,)
    # the sensor-row NLL leaves out the rear-wheel / grid rows, which were used here
    used = np.asarray(out.flags.used)
    assert used[:, n_sensor_groups(setup["vehicle"]):].any()
    assert bool(jnp.isfinite(out.nll_sensors)) and abs(float(out.nll_sensors - out.nll)) > 1.0


def n_sensor_groups(vehicle):
    return vehicle.n_lasers + 2  # laser i, IMU, gyro come first (measurement_groups)


def test_gating_fires_on_a_step_and_not_on_flat_ground(setup):
    labels = V.group_labels(setup["vehicle"].n_lasers)
    ground_groups = [j for j, lab in enumerate(labels) if lab.startswith(("laser", "grid"))]
    res = {}
    for name in ("flat", "step"):
        truth, inputs = setup["runs"][name]
        out = setup["filt"](V.NoiseParams(), inputs, SV.truth_states(truth))
        res[name] = (truth, out)
    _, out_flat = res["flat"]
    assert int(jnp.sum(out_flat.flags.irregular)) == 0
    assert int(jnp.sum(out_flat.flags.gated[:, ground_groups])) == 0
    truth, out = res["step"]
    irr = np.asarray(out.flags.irregular)
    assert irr.sum() >= 1
    # every flagged irregularity is a beam meeting the step
    k, i = np.nonzero(irr)
    hit_x = np.asarray(truth.hit_x)[k, i]
    assert np.all(np.abs(hit_x - STEP_X) < 0.3), hit_x
    # and the filter is not lost after it: the map beyond the step is at the step height
    gx, gz, w = (np.asarray(a) for a in V.grid_profile(out.grid))
    beyond = w & (gx > STEP_X + 0.2) & (gx < float(truth.hit_x[-1, 0]))
    assert beyond.sum() > 5
    np.testing.assert_allclose(gz[beyond], 0.1, atol=0.03)


def test_bad_inputs_are_flagged_or_rejected(setup):
    truth, inputs = setup["runs"]["flat"]
    rng = np.array(inputs.ranges)
    rng[100:110, 0] = np.nan        # no return
    rng[150:155, 1] = np.inf        # beam met nothing
    rng[200, 0] = -1.0              # nonsense
    imu = np.array(inputs.imu_pitch)
    imu[50] = np.nan
    bad = inputs._replace(ranges=jnp.asarray(rng), imu_pitch=jnp.asarray(imu))
    out = setup["filt"](V.NoiseParams(), bad, SV.truth_states(truth))
    inv, used = np.asarray(out.flags.invalid), np.asarray(out.flags.used)
    assert inv[100:110, 0].all() and not used[100:110, 0].any()
    assert inv[150:155, 1].all() and inv[200, 0] and inv[50, 2]
    assert not inv[60:90, :4].any()
    assert bool(jnp.all(jnp.isfinite(out.mean))) and bool(jnp.isfinite(out.nll))

    T_ = inputs.dx.shape[0]
    with pytest.raises(ValueError, match="mismatched lengths"):
        V.make_inputs(inputs.dx, inputs.ranges[:-1], inputs.imu_pitch, inputs.gyro_rate, 0.05)
    with pytest.raises(ValueError, match="imu_pitch"):
        V.make_inputs(inputs.dx, inputs.ranges, inputs.imu_pitch[:-2], inputs.gyro_rate, 0.05)
    with pytest.raises(ValueError, match="dt"):
        V.make_inputs(inputs.dx, inputs.ranges, inputs.imu_pitch, inputs.gyro_rate, 0.0)
    with pytest.raises(ValueError, match="odometry"):
        V.make_inputs(jnp.full(T_, jnp.nan), inputs.ranges, inputs.imu_pitch, inputs.gyro_rate, 0.05)
    with pytest.raises(ValueError, match="lasers"):
        V.make_inputs(inputs.dx, inputs.ranges[:, :1], inputs.imu_pitch, inputs.gyro_rate, 0.05,
                      n_lasers=2)
    with pytest.raises(ValueError, match="expected"):
        V.vertical_filter(V.NoiseParams(), inputs._replace(ranges=inputs.ranges[:, :1]),
                          setup["vehicle"], setup["prior"], setup["cfg"])
    with pytest.raises(ValueError, match="NoiseParams.gyro"):
        V.vertical_filter(V.NoiseParams(gyro=0.0), inputs, setup["vehicle"], setup["prior"],
                          setup["cfg"])
    with pytest.raises(ValueError, match="unknown group"):
        V.vertical_filter(V.NoiseParams(), inputs, setup["vehicle"], setup["prior"],
                          V.FilterConfig(disabled=("lidar",)))


def _numpy_kf(vehicle, params, prior_mean, prior_cov, dt, imu, gyro):
    """Exact linear Kalman filter of the robot block at rest (written from the model)."""
    k, c = vehicle.spring, vehicle.damping
    F = np.array([[1, dt, -dt * dt * k, -dt * dt * c, 0],
                  [0, 1, -dt * k, -dt * c, 0],
                  [0, dt, 1 - dt * dt * k, -dt * dt * c, 0],
                  [0, 1, -dt * k, -dt * c, 0],
                  [0, 0, 0, 0, 1.0]])
    G = np.array([[dt, 0, 0], [1, 0, 0], [dt, -dt, 0], [1, -1, 0], [0, 0, 1.0]])
    Qw = np.diag([params.body ** 2 * dt, params.alpha_rate ** 2, params.bias ** 2 * dt])
    H = np.array([[1, 0, 0, 0, 1.0], [0, 1, 0, 0, 0]])
    R = np.diag([params.imu_rest ** 2, params.gyro ** 2])
    x, P, nll, xs, Ps = prior_mean.copy(), prior_cov.copy(), 0.0, [], []
    for y in np.stack([imu, gyro], axis=1):
        x = F @ x
        P = F @ P @ F.T + G @ Qw @ G.T
        S = H @ P @ H.T + R
        nu = y - H @ x
        K = P @ H.T @ np.linalg.inv(S)
        x = x + K @ nu
        P = (np.eye(5) - K @ H) @ P + 1e-12 * np.eye(5)  # the filter's round-off guard
        nll += 0.5 * (nu @ np.linalg.solve(S, nu) + np.log(np.linalg.det(2 * np.pi * S)))
        xs.append(x)
        Ps.append(P)
    return np.array(xs), np.array(Ps), nll


def test_linear_special_case_equals_exact_kalman_filter(setup):
    vehicle, prior = setup["vehicle"], setup["prior"]
    params = V.NoiseParams(imu_rest=1.0 * DEG, gyro=1.0 * DEG)  # the data below is N(0, 0.01)
    Tn, dt = 40, 0.05
    rng = np.random.default_rng(7)
    imu = rng.normal(0.0, 0.01, Tn)
    gyro = rng.normal(0.0, 0.01, Tn)
    inputs = V.make_inputs(np.zeros(Tn), np.full((Tn, 2), np.nan), imu, gyro, dt)
    cfg = V.FilterConfig(n_cells=50, keep_covariance=True, disabled=("rear_wheel", "grid"),
                         gate_prob=0.999999)
    out = V.vertical_filter(params, inputs, vehicle, prior, cfg)
    r = slice(0, M.N_ROBOT)
    xs, Ps, nll = _numpy_kf(vehicle, params, np.asarray(prior.mean)[r],
                            np.asarray(prior.cov)[r, r], dt, imu, gyro)
    np.testing.assert_allclose(np.asarray(out.mean)[:, r], xs, rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(np.asarray(out.cov)[:, r, r], Ps, rtol=1e-6, atol=1e-11)
    assert float(out.nll) == pytest.approx(nll, rel=1e-9)
    assert float(out.nll_sensors) == pytest.approx(nll, rel=1e-9)  # IMU and gyro: all sensor rows
    assert np.asarray(out.flags.used)[:, 2:4].all() and not np.asarray(out.flags.used)[:, :2].any()
    assert not np.asarray(out.flags.gated).any()


@pytest.mark.slow
def test_nll_gradient_wrt_log_sigmas_matches_finite_differences(setup):
    vehicle, prior = setup["vehicle"], setup["prior"]
    truth, inputs = setup["runs"]["flat"]
    short = jax.tree.map(lambda a: a[100:160] if a.ndim else a, inputs)  # moving, 60 steps
    cfg = setup["cfg"]

    def nll(logp):
        return V.innovation_nll(V.NoiseParams.from_log(logp), short, vehicle, prior, cfg)

    logp = V.NoiseParams().log()
    g = jax.jit(jax.grad(nll))(logp)
    assert all(bool(jnp.isfinite(v)) for v in g)
    f = jax.jit(nll)
    eps = 1e-4
    for name in ("range", "imu", "body", "slope"):
        j = V.NoiseParams._fields.index(name)
        up = logp._replace(**{name: logp[j] + eps})
        dn = logp._replace(**{name: logp[j] - eps})
        fd = (float(f(up)) - float(f(dn))) / (2 * eps)
        assert float(g[j]) == pytest.approx(fd, rel=1e-4, abs=1e-6), name
    assert abs(float(g.range)) > 1.0  # the range noise really matters to the likelihood

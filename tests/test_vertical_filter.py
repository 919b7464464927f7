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
    # the prior of the pinned figures' time: level ground ahead, independent of the start pitch
    prior_old = V.default_prior(vehicle, ground_follows_patch=False)
    return dict(vehicle=vehicle, prior=prior, prior_old=prior_old, cfg=cfg, runs=runs, filt=filt,
                terrain=step, flat=flat, sim=sim)


def test_filter_runs_and_is_consistent_on_flat_ground(setup):
    truth, inputs = setup["runs"]["flat"]
    xt = SV.truth_states(truth)
    out = setup["filt"](V.NoiseParams(), inputs, xt)
    n = xt.shape[1]
    assert out.mean.shape == (DRIVE.n_steps, n) and bool(jnp.all(jnp.isfinite(out.mean)))
    assert out.grid.z.shape == (setup["cfg"].n_cells,)
    # single-run NEES averaged over time: chi2(n) per step; a broken filter is orders off
    assert 0.2 < float(jnp.mean(out.nees)) / n < 3.0
    # ground heights near zero (the absolute height is dead-reckoned: 3.04 cm at the end of
    # this run since the cell-crossing noise of issue 15; below 3 cm before), pitch far better
    # than the raw IMU
    assert float(jnp.max(jnp.abs(out.ground_z))) < 0.035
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
    # at rest (dx = 0) the wheel line cannot turn: no wheel-line rate noise
    Qw = np.diag([params.body ** 2 * dt, 0.0, params.bias ** 2 * dt])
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


# --- issue 15: robust lasers, an IMU never dropped, a smooth gate, a rough-terrain regression


def test_grazing_intersection_is_refused_at_low_incidence(setup):
    """The beam-ground intersection refuses incidences below ``min_incidence`` (was: any
    denominator above 1e-6); the incidence against the angle between the two directions."""
    vehicle = setup["vehicle"]
    i = 1                                     # the 15 deg laser
    tilt = float(vehicle.laser_tilt[i])
    for inc_deg in (3.0, 5.5, 6.5, 12.0):
        slope = np.tan(inc_deg * DEG - tilt)  # ground rising towards the level vehicle
        beam = np.array([np.cos(tilt), -np.sin(tilt)])
        line = np.array([1.0, slope]) / np.hypot(1.0, slope)
        ref = np.arcsin(abs(beam[0] * line[1] - beam[1] * line[0]))  # angle between them
        assert float(M.incidence(vehicle, 0.0, slope, i)) == pytest.approx(ref, rel=1e-12)
        *_, ok = M.beam_ground_intersection(vehicle, 0.0, 0.0, 0.0, -0.05, slope, i)
        assert bool(ok) == (inc_deg > 6.0), inc_deg


def test_grazing_laser_is_rejected_and_the_run_does_not_diverge(setup):
    """With the acceptance angle above laser 1's tilt every moving range of it grazes:
    rejected (flagged, element reacquired), laser 0 still used, pitch still tracked."""
    truth, inputs = setup["runs"]["flat"]
    cfg = V.FilterConfig(grid_origin=setup["cfg"].grid_origin, n_cells=setup["cfg"].n_cells,
                         min_incidence=16.0 * DEG)
    out = jax.jit(lambda i: V.vertical_filter(V.NoiseParams(), i, setup["vehicle"],
                                              setup["prior"], cfg))(inputs)
    fl = jax.tree.map(np.asarray, out.flags)
    moving = np.asarray(truth.theta_r) * 0 + (np.asarray(inputs.dx) > 0)
    late = np.flatnonzero(moving)[20:]
    assert fl.grazing[late, 1].mean() > 0.9            # (the rest: pitched nose down > 1 deg)
    assert not fl.used[late[fl.grazing[late, 1]], 1].any() and fl.used[late, 1].mean() < 0.05
    assert fl.skipped[late, 1].mean() > 0.9            # a valid range, rejected
    assert fl.used[late, 0].mean() > 0.9               # the 25 deg laser is unaffected
    err = np.rad2deg(np.asarray(out.mean[:, 0] - truth.theta_r))
    assert np.all(np.isfinite(err)) and np.max(np.abs(err)) < 1.0
    assert float(jnp.max(jnp.abs(out.ground_z))) < 0.05


def test_imu_outlier_is_inflated_not_dropped(setup):
    truth, inputs = setup["runs"]["flat"]
    k = 150                                           # moving
    assert float(inputs.dx[k]) > 0
    imu = np.array(inputs.imu_pitch)
    imu[k] += 20.0 * DEG
    bad = inputs._replace(imu_pitch=jnp.asarray(imu))
    xt = SV.truth_states(truth)
    clean = setup["filt"](V.NoiseParams(), inputs, xt)
    out = setup["filt"](V.NoiseParams(), bad, xt)
    g_imu = setup["vehicle"].n_lasers
    fl = jax.tree.map(np.asarray, out.flags)
    assert fl.used[k, g_imu] and fl.inflated[k, g_imu] and not fl.skipped[k, g_imu]
    # inflated to the gate: the final NIS is (just under) the 1-dof chi-square gate
    k1 = setup["cfg"].gates[0]
    assert 0.9 * k1 < float(out.nis[k, g_imu]) <= k1
    # bounded influence: the 20 deg outlier moves the pitch by well under a degree, and
    # the run is back on the clean one within 2 s
    dth = np.rad2deg(np.abs(np.asarray(out.mean[:, 0] - clean.mean[:, 0])))
    assert 0.0 < dth[k] < 0.5 and dth[k + 40:].max() < 0.03
    assert not fl.reinit.any()


def test_lost_track_detector_counts_long_excursions_only():
    dt = 0.05
    err = np.zeros((3, 100))
    err[0, 10:30] = 3.0 * DEG        # 20 steps = 1.0 s beyond 2 deg: not more than 1 s
    err[1, 10:32] = 3.0 * DEG        # 22 steps: lost, from step 10
    err[2, 50:80] = 0.5 * DEG        # 30 steps beyond 3 sigma (sigma 0.1 deg): lost
    sd = np.full((3, 100), 0.1 * DEG)
    sd[:2] = 10.0 * DEG              # runs 0, 1: only the 2 deg rule can fire
    lt = V.lost_track(err, sd, dt)
    np.testing.assert_array_equal(np.asarray(lt.lost), [False, True, True])
    np.testing.assert_array_equal(np.asarray(lt.first), [-1, 10, 50])
    np.testing.assert_allclose(np.asarray(lt.longest), [1.0, 1.1, 1.5])


def test_smooth_gate_nll_gradient_matches_fd_across_a_former_gate_flip():
    """A gyro outlier whose NIS crosses the gate as the gyro sigma varies: the old hard gate
    made the all-rows NLL jump there; the smooth gate's gradient matches central FD."""
    vehicle = V.Vehicle()
    drive = SV.DriveConfig(duration=3.0, standstill=0.5, accel_time=0.5)
    _, inputs = jax.jit(lambda k: SV.simulate_drive(k, T.flat(), vehicle, drive, n_steps_ray=64))(
        jax.random.PRNGKey(0))
    gyro = np.array(inputs.gyro_rate)
    gyro[40] += 10.0 * DEG           # 20 true sigmas
    inputs = inputs._replace(gyro_rate=jnp.asarray(gyro))
    prior = V.default_prior(vehicle)
    cfg = V.config_for(inputs, vehicle, prior)
    g_gyro = vehicle.n_lasers + 1

    def run(lg):
        out = V.vertical_filter(V.NoiseParams(gyro=jnp.exp(lg)), inputs, vehicle, prior, cfg)
        return out.nll, out.flags.inflated[40, g_gyro]

    f = jax.jit(run)
    vg = jax.jit(jax.value_and_grad(lambda lg: run(lg)[0]))
    base = np.log(0.5 * DEG)
    fac = np.geomspace(0.7, 10.0, 20)
    flags = [bool(f(base + np.log(a))[1]) for a in fac]
    assert flags[0] and not flags[-1]                 # the gate flips inside the range
    j = flags.index(False)
    eps = 1e-5
    for a in (fac[j - 1], 0.5 * (fac[j - 1] + fac[j]), fac[j]):
        lg = base + np.log(a)
        _, g = vg(lg)
        fd = (float(f(lg + eps)[0]) - float(f(lg - eps)[0])) / (2 * eps)
        assert float(g) == pytest.approx(fd, rel=1e-4, abs=1e-4), a
    # and the NLL has no jump: consecutive steps of the scan differ smoothly
    nll = np.array([float(f(base + np.log(a))[0]) for a in np.linspace(fac[j - 1], fac[j], 5)])
    d2 = np.diff(nll, 2)
    assert np.max(np.abs(d2)) < 0.5, d2


def test_rough_terrain_regression():
    """Seeded rough ground (sigma 3 cm, length 0.3 m): the pre-issue-15 filter lost the pitch
    here (4-6 deg in the first 10 s on this terrain, then tens of degrees); with the robust
    lasers and the roughness prior the error stays below 1 deg RMS and track is kept."""
    vehicle = V.Vehicle()
    ter = T.rough(jax.random.PRNGKey(1), extent=(-2.0, 14.0, -1.0, 1.0), sigma=0.03,
                  correlation_length=0.3)
    drive = SV.DriveConfig(duration=16.0)
    truth, inputs = jax.jit(lambda k: SV.simulate_drive(k, ter, vehicle, drive))(
        jax.random.PRNGKey(2))
    z0 = float(T.height_at(ter, jnp.array([0.0, 0.0])))
    prior = V.default_prior(vehicle, z_front=z0, **V.roughness_prior_sigmas(vehicle, 0.03, 0.3))
    cfg = V.config_for(inputs, vehicle, prior, **V.roughness_config(0.03, 0.3))
    out = jax.jit(lambda i: V.vertical_filter(V.roughness_noise(0.03, 0.3), i, vehicle, prior,
                                              cfg))(inputs)
    err = np.asarray(out.mean[:, 0] - truth.theta_r)
    sd = np.sqrt(np.asarray(out.var[:, 0]))
    assert np.rad2deg(np.sqrt(np.mean(err ** 2))) < 1.0
    assert np.rad2deg(np.max(np.abs(err))) < 2.0
    assert not bool(V.lost_track(err, sd, drive.dt).lost)
    # 0.940 deg RMS, 1.365 max (0.639 / 1.102 with the matched height walk, height_gain=1,
    # before issue 15's fourth pass: this drive is worse, the 200 rough runs better)
    fl = jax.tree.map(np.asarray, out.flags)
    assert not fl.used[fl.jump[:, 1] | fl.grazing[:, 1], 1].any()
    # the shallow laser's jump test: with the matched height walk it fires here (4 times);
    # with the calibrated walk (x5) the element's hit-distance sigma is larger and the same
    # hit shifts stay inside its 3 sigma + 3 cm (0 jumps), a jumped range is never used
    # (and with the gaps bridged, seventh pass, it does not fire with the matched walk either:
    # the jump path is checked with the gaps dead-reckoned level, as before)
    cfg1 = V.config_for(inputs, vehicle, prior, gap_cells=0, **V.roughness_config(0.03, 0.3))
    out1 = jax.jit(lambda i: V.vertical_filter(V.roughness_noise(0.03, 0.3, height_gain=1.0), i,
                                               vehicle, prior, cfg1))(inputs)
    fl1 = jax.tree.map(np.asarray, out1.flags)
    assert fl1.jump[:, 1].sum() >= 3
    assert not fl1.used[fl1.jump[:, 1] | fl1.grazing[:, 1], 1].any()


@pytest.fixture(scope="module")
def rough_six():
    """Six seeded 20 s drives, each on its own rough terrain (sigma 3 cm, length 0.3 m),
    filtered once with the library defaults (shared by the two tests below)."""
    vehicle = V.Vehicle()
    drive = SV.DriveConfig(duration=20.0)
    sig, ell = 0.03, 0.3

    def one(k):
        kt, kd = jax.random.split(k)
        ter = T.rough(kt, extent=(-2.0, 14.0, -1.0, 1.0), sigma=sig, correlation_length=ell)
        truth, inputs = SV.simulate_drive(kd, ter, vehicle, drive)
        return ter, truth, inputs, SV.ground_height_along(ter, 0.0, 0.0)

    ter, truth, inputs, z0 = jax.jit(jax.vmap(one))(jax.random.split(jax.random.PRNGKey(15), 6))
    prior = V.default_prior(vehicle, **V.roughness_prior_sigmas(vehicle, sig, ell))
    cfg = V.config_for(jax.tree.map(lambda a: a[0], inputs), vehicle, prior,
                       **V.roughness_config(sig, ell))
    params = V.roughness_noise(sig, ell)
    out = jax.jit(jax.vmap(lambda i, z: V.vertical_filter(
        params, i, vehicle, prior._replace(z_front=z), cfg)))(inputs, z0)
    return drive, ter, truth, out


def test_rough_terrain_regression_six_drives(rough_six):
    """Six seeded 20 s drives, each on its own rough terrain (sigma 3 cm, length 0.3 m).

    Before the second issue-15 pass (5f59ec2) five of the six lost track (pitch error
    beyond 3 sigma for 3.5-12 s; RMS 1.22 deg over all, max 2.9 deg): crossing from one grid
    cell to the next moved the front-wheel height, and every relative ground height with
    it, by the difference of two independently written cells with no variance added. Now
    one is lost (drive 4: its IMU bias is -0.88 deg, 1.8 sigma, on a start that is not
    level, so the rest phase cannot estimate it; the filter's pitch sigma falls to
    0.42 deg, below the bias sigma of 0.49 deg, which no sensor justifies: the map re-read
    as independent information, left for later). Since consecutive cells of one laser's
    track are taken as correlated where the front wheel crosses them
    (``FilterConfig.track_window``), that lost drive is worse (RMS 1.15 -> 1.45 deg, max
    1.64 -> 2.12 deg) and the other five are unchanged (RMS 0.62 deg, max 1.37 deg).
    Fourth pass: with the height walk calibrated (``roughness_noise(height_gain=5)``) none is
    lost (drive 4: RMS 1.45 -> 0.69 deg, largest |error| / sigma 5.6 -> 2.3); all six: RMS
    0.598 deg, max 1.27 deg."""
    drive, _, truth, out = rough_six
    err = np.asarray(out.mean[..., 0] - truth.theta_r)
    sd = np.sqrt(np.asarray(out.var[..., 0]))
    lost = np.asarray(V.lost_track(err, sd, drive.dt).lost)
    np.testing.assert_array_equal(np.flatnonzero(lost), [])      # was [4], before [0, 1, 2, 4, 5]
    assert np.rad2deg(np.sqrt(np.mean(err ** 2))) < 0.7          # 0.596 (0.598 before the gap bridge)
    assert np.rad2deg(np.max(np.abs(err))) < 1.5                 # 1.31 (1.27; was 2.90)


def test_rough_ground_profile_bridges_the_never_written_cells(rough_six):
    """The six rough drives' final ground profile against the truth on the written cells.
    Before issue 15's seventh pass the front wheel was dead-reckoned level over the cells the
    lasers never wrote (the start gap up to the first laser hit, the lee of the crests) and
    never re-aligned with the cell it entered: profile RMS 0.169 m (median drive 0.165), the
    front-wheel height error at the end up to 0.69 m (``gap_cells=0, own_drift=False``).
    Bridged by the line between the written cells around each gap
    (``FilterConfig.gap_cells``): 0.073 m (median 0.072; what is left is mostly the IMU bias
    error, unobservable on a rough start, tilting the whole profile), at most 0.18 m."""
    _, ter, truth, out = rough_six
    gx = np.asarray(out.grid.x)
    zt = np.asarray(jax.vmap(lambda t, x: SV.ground_height_along(t, x, 0.0))(ter, jnp.asarray(gx)))
    cells = (np.asarray((out.grid.writer >= 0) & (out.grid.step >= 0)) & (gx >= 0.0)
             & (gx <= np.asarray(out.x_front[:, -1:])))
    err = np.where(cells, np.asarray(out.grid.z) - zt, 0.0)
    per_drive = np.sqrt(np.sum(err ** 2, axis=1) / np.sum(cells, axis=1))
    assert np.sqrt(np.sum(err ** 2) / np.sum(cells)) < 0.11          # 0.073 (was 0.169)
    assert np.median(per_drive) < 0.11                                 # 0.072 (was 0.165)
    assert np.max(np.abs(np.asarray(out.z_front[:, -1] - truth.z_front[:, -1]))) < 0.35  # 0.18 (was 0.69)
    assert np.all(np.isfinite(np.asarray(out.mean)))


#: the flat run's NLLs from the two-factorisation implementation at 0c02cda
NLL_SENSORS_FLAT_0C02CDA = -6611.819729530647
NLL_FLAT_0C02CDA = -7043.407889158692


def test_vertical_sensor_row_nll_is_the_marginal_of_the_leading_rows():
    """``kalman.condition`` returns the Cholesky factor of S; its leading block factors S's
    leading block, which is how the vertical filter's sensor-row NLL (the marginal density of
    the leading laser / IMU / gyro rows) is computed without a second factorisation (issue
    15, fourth pass). Reference: the Gaussian log-density of the leading rows, by a dense
    solve and slogdet."""
    from jaxsam.filters.kalman import condition
    rng = np.random.default_rng(0)
    n, q, k = 7, 9, 6
    A = rng.normal(size=(n, n))
    P = A @ A.T + 0.1 * np.eye(n)
    H = rng.normal(size=(q, n))
    B = rng.normal(size=(q, q))
    R = 0.1 * (B @ B.T) + 0.05 * np.eye(q)
    nu = rng.normal(size=q)
    S = H @ P @ H.T + R
    up = condition(jnp.zeros(n), jnp.asarray(P), jnp.asarray(P @ H.T), jnp.asarray(S),
                   jnp.asarray(nu), H=jnp.asarray(H), R=jnp.asarray(R))
    L = np.asarray(up.chol)
    np.testing.assert_allclose(L @ L.T, S, rtol=1e-10, atol=1e-10)
    w = np.linalg.solve(L[:k, :k], nu[:k])
    nll_k = 0.5 * (w @ w + 2 * np.sum(np.log(np.diag(L[:k, :k]))) + k * np.log(2 * np.pi))
    Sk = S[:k, :k]
    ref = 0.5 * (nu[:k] @ np.linalg.solve(Sk, nu[:k]) + np.linalg.slogdet(Sk)[1]
                 + k * np.log(2 * np.pi))
    assert nll_k == pytest.approx(ref, rel=1e-12)


def test_vertical_nees_and_sensor_nll_unchanged_by_the_cholesky_rewrite(setup):
    """The step's NEES is ``e^T P^-1 e`` (now by a Cholesky factor, was ``eigh``): equal to a
    dense solve on the returned covariances; and the sensor-row NLL of the flat run equals
    the value of the two-factorisation implementation (0c02cda): the fourth pass made both
    faster (200 runs x 15 s: 1.85 s -> 1.03 s) without changing a number. (With the
    footprint of that time, ``NoiseParams.pseudo`` a step: ``FilterConfig(footprint=None)``,
    and the crossings of that time: ``gap_cells=0, own_drift=False``, and its prior:
    ``ground_follows_patch=False``; and its slope walk: ``NoiseParams(slope=0.1)``, issue 15's
    eleventh pass.)"""
    truth, inputs = setup["runs"]["flat"]
    xt = SV.truth_states(truth)
    vehicle, prior = setup["vehicle"], setup["prior_old"]
    cfg = V.config_for(inputs, vehicle, prior, keep_covariance=True, footprint=None,
                       gap_cells=0, own_drift=False, map_tilt=False, alpha_rate_share=1.0)
    out = jax.jit(lambda i, t: V.vertical_filter(V.NoiseParams(slope=0.1), i, vehicle, prior,
                                                 cfg, truth=t))(inputs, xt)
    e = np.asarray(out.mean - xt)
    P = np.asarray(out.cov)
    ref = np.einsum("ti,ti->t", e, np.linalg.solve(P, e[..., None])[..., 0])
    np.testing.assert_allclose(np.asarray(out.nees), ref, rtol=1e-7)
    assert float(out.nll_sensors) == pytest.approx(NLL_SENSORS_FLAT_0C02CDA, rel=1e-9)
    assert float(out.nll) == pytest.approx(NLL_FLAT_0C02CDA, rel=1e-9)


def test_footprint_is_its_own_small_term_not_the_pseudo_sigma(setup):
    """Issue 15, sixth pass: the element point's along-ground offset from the centre beam
    per step is ``FilterConfig.footprint`` (4e-5 rad) times the beam's range / sin(incidence),
    no longer ``NoiseParams.pseudo`` (3 mm), which counted the range's spot a second time in
    the direction each laser measures. ``process_noise_std`` takes it per laser; on the
    seeded flat drive the filter's time-mean NEES/n rises from OLD to NEW (below 1: the
    walks of the states the flat truth does not have) and the pitch error stays within 2%.
    (The crossings of that time: ``gap_cells=0, own_drift=False``, issue 15's seventh pass;
    the prior of that time: ``ground_follows_patch=False``, the ninth; its front-wheel bias
    coefficient and wheel-line rate error: ``map_tilt=False, alpha_rate_share=1.0``, the
    tenth; its slope walk ``NoiseParams(slope=0.1)``, the eleventh.)"""
    assert V.FilterConfig().footprint == 4e-5
    params = V.NoiseParams(slope=0.1)
    u = M.StepInput(dt=0.05, dx=0.025, dz_front=0.0, alpha_rate=0.0)
    moved = jnp.full(2, 0.025)
    std_new = M.process_noise_std(params, u, moved, 0.0, 0.0, jnp.array([1e-4, 4e-4]))
    std_old = M.process_noise_std(params, u, moved, 0.0, 0.0)
    np.testing.assert_allclose(std_new[-2:], [1e-4, 4e-4])
    np.testing.assert_allclose(std_old[-2:], params.pseudo)
    np.testing.assert_array_equal(std_new[:-2], std_old[:-2])
    # the spot lengths on level ground, vehicle level: laser 0 at 25 deg, laser 1 at 15 deg
    vehicle = setup["vehicle"]
    spot = [float(M.laser_vector(vehicle, 0.0, 0.0, d, 0.0, i)[0]
                  / np.sin(M.incidence(vehicle, 0.0, 0.0, i)))
            for i, d in enumerate(vehicle.nominal_hit_distance())]
    np.testing.assert_allclose(spot, [0.6 / np.sin(25 * DEG) ** 2, 0.7 / np.sin(15 * DEG) ** 2])
    truth, inputs = setup["runs"]["flat"]
    xt = SV.truth_states(truth)
    prior = setup["prior_old"]
    res = {}
    for fp in (None, 4e-5):
        cfg = V.config_for(inputs, vehicle, prior, footprint=fp, gap_cells=0, own_drift=False,
                           map_tilt=False, alpha_rate_share=1.0)
        out = jax.jit(lambda i, t: V.vertical_filter(params, i, vehicle, prior, cfg, truth=t))(
            inputs, xt)
        res[fp] = (float(jnp.mean(out.nees)) / xt.shape[1],
                   float(jnp.sqrt(jnp.mean((out.mean[:, 0] - truth.theta_r) ** 2))))
    assert res[None][0] == pytest.approx(FOOTPRINT_OLD_ANEES, rel=1e-6)
    assert res[4e-5][0] == pytest.approx(FOOTPRINT_NEW_ANEES, rel=1e-6)
    assert res[4e-5][1] == pytest.approx(res[None][1], rel=0.02)


FOOTPRINT_OLD_ANEES = 0.4804646223800676
FOOTPRINT_NEW_ANEES = 0.5294467560671597


def test_nees_leaves_out_the_states_without_a_truth():
    """A NaN truth (a beam that meets nothing) is left out: the NEES is the marginal
    ``e_S^T P_SS^-1 e_S`` over the defined states (NumPy reference), and the truth of such a
    step is NaN in exactly its laser's three ground states."""
    from jaxsam.vertical._filter import _nees

    rng = np.random.default_rng(3)
    A = rng.normal(size=(11, 11))
    P = A @ A.T + 0.1 * np.eye(11)
    x, truth = rng.normal(size=11), rng.normal(size=11)
    S = np.array([0, 1, 2, 3, 4, 8, 9, 10])
    e = (x - truth)[S]
    ref = e @ np.linalg.solve(P[np.ix_(S, S)], e)
    t_nan = truth.copy()
    t_nan[5:8] = np.nan
    assert float(_nees(jnp.asarray(x), jnp.asarray(P), jnp.asarray(t_nan))) == pytest.approx(ref, rel=1e-10)
    full = (x - truth) @ np.linalg.solve(P, x - truth)
    assert float(_nees(jnp.asarray(x), jnp.asarray(P), jnp.asarray(truth))) == pytest.approx(full, rel=1e-10)

    truth_run, _ = SV.simulate_drive(jax.random.PRNGKey(0), T.flat(), V.Vehicle(),
                                     SV.DriveConfig(duration=1.0), n_steps_ray=64)
    no_hit = truth_run._replace(ranges=truth_run.ranges.at[3, 1].set(jnp.inf))
    xt = np.asarray(SV.truth_states(no_hit))
    assert np.isnan(xt[3, [M.i_d(1), M.i_h(1), M.i_s(1)]]).all()
    assert np.isfinite(np.delete(xt, [M.i_d(1), M.i_h(1), M.i_s(1)], axis=1)).all()
    assert np.isfinite(np.delete(xt, 3, axis=0)).all()


def test_front_wheel_bias_coefficient_follows_the_map_tilt(setup):
    """Issue 15, tenth pass (``FilterConfig.map_tilt``): the lasers write the ground with the
    filter's pitch, so a world tilted by ``phi`` about the start (the same sensor draws) is
    mapped tilted with the pitch error, and the dead-reckoned front-wheel height error grows
    with the distance. Its sensitivity to the bias error, by central differences over
    ``phi = +-0.1 deg`` of the simulated truth, is the reference for the filter's own
    coefficient ``acc[:, 2]``: 7.57 m/rad after 6.5 m against the filter's 6.08 (the old
    coefficient, the cells' relative ones differenced, ``map_tilt=False``: 0.03). The
    coefficient grows as about 0.94 of the distance (the filter's ``-P_rb / P_bb``)."""
    vehicle, flat, x0 = setup["vehicle"], setup["flat"], DRIVE.x_start
    d = 0.1 * DEG
    errs = []
    for phi in (d, -d):
        truth, inputs = setup["sim"](jax.random.PRNGKey(3), T.tilted(flat, phi, x0))
        xt = SV.truth_states(truth)
        out = setup["filt"](V.NoiseParams(), inputs, xt)
        errs.append((np.asarray(out.z_front - truth.z_front),
                     np.asarray(out.mean[:, M.I_BIAS] - xt[:, M.I_BIAS]), np.asarray(out.acc[:, 2]),
                     np.asarray(out.x_front)))
    (zp, bp, ap, x), (zm, bm, am, _) = errs
    k = np.flatnonzero(x > 3.0)          # moving, past the start gap
    ref = (zp - zm)[k] / (bp - bm)[k]    # the truth's d e_zf / d e_b along the tilt
    assert np.all(np.abs(bp - bm)[k] > 0.5 * 2 * d)   # the tilt reaches the bias error
    coef = 0.5 * (ap + am)[k]
    assert np.all(np.abs(coef / ref - 1.0) < 0.25), (coef / ref).min()
    # and the coefficient grows with the distance travelled, as the truth's does
    slope_f = np.polyfit(x[k], coef, 1)[0]
    slope_t = np.polyfit(x[k], ref, 1)[0]
    assert 0.85 < slope_f < 1.05 and slope_t > 0.9 and abs(slope_f / slope_t - 1.0) < 0.25

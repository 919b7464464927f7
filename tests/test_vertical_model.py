"""Vertical EKF model: geometry (eq. 15-23) against closed forms and the simulator,
Jacobians against finite differences, and input checks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsam import vertical as V
from jaxsam.vertical import _model as M

DEG = np.pi / 180


@pytest.fixture(scope="module")
def vehicle():
    return V.Vehicle()


def _state(vehicle, th_r=0.02, th_s=-0.01, slope=0.03):
    """A state whose ground elements are where the beams meet a line of ``slope`` through
    the front wheel."""
    x = np.zeros(M.state_size(vehicle.n_lasers))
    x[M.I_THETA_R], x[M.I_OMEGA_R], x[M.I_THETA_S], x[M.I_OMEGA_S] = th_r, 0.05, th_s, -0.02
    x[M.I_BIAS] = 0.004
    for i in range(vehicle.n_lasers):
        d, h, _, ok = M.beam_ground_intersection(vehicle, th_r, th_s, 0.0, 0.0, slope, i)
        assert bool(ok)
        x[M.i_d(i)], x[M.i_h(i)], x[M.i_s(i)] = d, h, slope
    return jnp.asarray(x)


def test_rot_pitch_closed_form():
    t = 0.3
    R = np.asarray(M.rot_pitch(jnp.asarray(t)))
    np.testing.assert_allclose(R, [[np.cos(t), 0, np.sin(t)], [0, 1, 0], [-np.sin(t), 0, np.cos(t)]])
    # positive pitch turns the forward axis nose down
    assert (R @ [1.0, 0, 0])[2] < 0


def test_laser_vector_of_a_true_hit_is_range_and_zero(vehicle):
    x = _state(vehicle)
    for i in range(vehicle.n_lasers):
        _, _, rng, _ = M.beam_ground_intersection(vehicle, x[0], x[2], 0.0, 0.0, 0.03, i)
        l = M.laser_vector(vehicle, x[0], x[2], x[M.i_d(i)], x[M.i_h(i)], i)
        np.testing.assert_allclose(np.asarray(l), [float(rng), 0.0, 0.0], atol=1e-12)
    # level vehicle on level ground: range = laser height / sin(tilt) (eq. 15-22 closed form)
    m, tilt = np.asarray(vehicle.laser_mount[0]), float(vehicle.laser_tilt[0])
    _, _, rng, _ = M.beam_ground_intersection(vehicle, 0.0, 0.0, 0.0, 0.0, 0.0, 0)
    assert float(rng) == pytest.approx(m[1] / np.sin(tilt), rel=1e-12)


def test_measure_rows_closed_form(vehicle):
    x = _state(vehicle)
    h = np.asarray(M.measure(vehicle, x))
    nl = vehicle.n_lasers
    assert h.shape == (M.measurement_size(nl),)
    np.testing.assert_allclose(h[1::2][:nl], 0.0, atol=1e-12)  # pseudo rows at the true hits
    assert h[2 * nl] == pytest.approx(float(x[0] + x[M.I_BIAS]))  # IMU
    assert h[2 * nl + 1] == pytest.approx(float(x[M.I_OMEGA_R]))  # gyro
    assert h[2 * nl + 2] == pytest.approx(vehicle.wheel_dist * np.sin(float(x[0] - x[2])))  # eq. 23
    np.testing.assert_allclose(h[2 * nl + 3:], [float(x[M.i_h(i)]) for i in range(nl)])


def _fd_jac(f, x, eps=1e-6):
    cols = []
    for j in range(x.shape[0]):
        e = jnp.zeros_like(x).at[j].set(eps)
        cols.append((f(x + e) - f(x - e)) / (2 * eps))
    return jnp.stack(cols, axis=1)


def test_measurement_jacobian_matches_finite_differences(vehicle):
    x = _state(vehicle) + jnp.asarray(np.random.default_rng(0).normal(0, 0.01, 11))
    f = lambda xx: M.measure(vehicle, xx)  # noqa: E731
    np.testing.assert_allclose(jax.jacfwd(f)(x), _fd_jac(f, x), atol=1e-8)


def test_process_jacobians_match_finite_differences(vehicle):
    x = _state(vehicle)
    u = M.StepInput(dt=jnp.asarray(0.05), dx=jnp.asarray(0.025), dz_front=jnp.asarray(0.0007),
                    alpha_rate=jnp.asarray(0.01), dz_bias=jnp.asarray(0.01),
                    alpha_rate_bias=jnp.asarray(-0.2), rate_share=jnp.asarray(0.6))
    w0 = jnp.zeros(M.process_noise_size(vehicle.n_lasers))
    fx = lambda xx: M.predict_state(vehicle, xx, u, w0)[0]  # noqa: E731
    fw = lambda ww: M.predict_state(vehicle, x, u, ww)[0]  # noqa: E731
    np.testing.assert_allclose(jax.jacfwd(fx)(x), _fd_jac(fx, x), atol=1e-7)
    np.testing.assert_allclose(jax.jacfwd(fw)(w0), _fd_jac(fw, w0), atol=1e-7)
    # the predicted element lies on the predicted beam: the pseudo-measurement is zero
    x2, ok = M.predict_state(vehicle, x, u, w0)
    assert bool(jnp.all(ok))
    np.testing.assert_allclose(np.asarray(M.measure(vehicle, x2))[1:4:2], 0.0, atol=1e-12)


def test_wheel_line_rate_error_moves_the_angle_by_all_and_the_rate_by_its_share(vehicle):
    """``StepInput.rate_share`` (``FilterConfig.alpha_rate_share``): the wheel-line rate
    error ``w[1]`` moves ``omega_s`` by ``-share`` and ``theta_s`` by ``-dt`` (all of it),
    the body states not at all; share 1 is the plain rate noise (``theta_s`` by
    ``-dt``, ``omega_s`` by ``-1``)."""
    x = _state(vehicle)
    w0 = jnp.zeros(M.process_noise_size(vehicle.n_lasers))
    for share in (1.0, 0.6):
        u = M.StepInput(dt=0.05, dx=0.025, dz_front=0.0, alpha_rate=0.01, rate_share=share)
        J = jax.jacfwd(lambda ww: M.predict_state(vehicle, x, u, ww)[0])(w0)[:, 1]
        np.testing.assert_allclose(np.asarray(J)[[M.I_THETA_R, M.I_OMEGA_R, M.I_BIAS]], 0.0,
                                   atol=1e-15)
        assert float(J[M.I_OMEGA_S]) == pytest.approx(-share, rel=1e-12)
        assert float(J[M.I_THETA_S]) == pytest.approx(-0.05, rel=1e-12)
    with pytest.raises(ValueError, match="alpha_rate_share"):
        V.FilterConfig(alpha_rate_share=0.0)


def test_eq17_mount_matches_the_simulators_rigid_body(vehicle):
    from jaxsam.simulation.vertical import _laser_world
    th_s, alpha = 1.0 * DEG, -2.0 * DEG
    th_r = alpha + th_s
    for i in range(vehicle.n_lasers):
        lx, lz, beta = _laser_world(vehicle, 0.0, 0.0, alpha, th_r, i)
        p = M.laser_origin(vehicle, th_r, th_s, i)
        # eq. 17 is first order in the suspension angle: sub-millimetre here
        assert abs(float(lx) - float(p[0])) < 1e-4 and abs(float(lz) - float(p[2])) < 1e-4
        assert float(beta) == pytest.approx(th_r + float(vehicle.laser_tilt[i]))


def test_vehicle_and_noise_checks():
    with pytest.raises(ValueError, match="laser_tilt"):
        V.Vehicle(laser_tilt=np.array([-0.1, 0.2]))  # points up: never meets level ground
    with pytest.raises(ValueError, match="laser_tilt"):
        V.Vehicle(laser_tilt=np.array([0.2, 0.3, 0.4]))
    with pytest.raises(ValueError, match="laser_mount"):
        V.Vehicle(laser_mount=np.zeros(3))
    with pytest.raises(ValueError, match="wheel_dist"):
        V.Vehicle(wheel_dist=-1.0)
    with pytest.raises(ValueError, match="NoiseParams.range"):
        V.NoiseParams(range=-0.01).check()
    with pytest.raises(ValueError, match="NoiseParams.imu"):
        V.NoiseParams(imu=float("nan")).check()
    p = V.NoiseParams()
    back = V.NoiseParams.from_log(p.log())
    np.testing.assert_allclose([float(v) for v in back], [float(v) for v in p])

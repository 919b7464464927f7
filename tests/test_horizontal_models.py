"""Models and factors: closed forms, the omega -> 0 limit, Jacobians against finite differences."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsam import horizontal as hz
from jaxsam.horizontal import factors as F
from jaxsam.horizontal.motion import body_increment, motion_covariance, motion_edge, predict


def _fd(f, x, h=1e-6):
    x = np.asarray(x, dtype=float)
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e.flat[i] = h
        cols.append((np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2 * h))
    return np.stack(cols, -1)


def test_body_increment_closed_form():
    v, vlat, w, dt = 0.7, 0.1, 0.4, 1.5
    th = w * dt
    want = [(v * np.sin(th) - vlat * (1 - np.cos(th))) / w, (v * (1 - np.cos(th)) + vlat * np.sin(th)) / w, th]
    np.testing.assert_allclose(body_increment(jnp.array([v, vlat, w]), dt), want, rtol=1e-13)


@pytest.mark.parametrize("w", [0.0, 1e-9, -3e-5, 1e-3])
def test_body_increment_small_omega_limit_and_gradient(w):
    v, vlat, dt = 0.7, 0.1, 1.5
    u = jnp.array([v, vlat, w])
    U = np.asarray(body_increment(u, dt))
    if w == 0.0:
        np.testing.assert_allclose(U, [v * dt, vlat * dt, 0.0], atol=1e-15)
    else:  # high-precision closed form via the series of sin and cos to many terms
        th = w * dt
        s = sum((-1) ** k * th ** (2 * k + 1) / math.factorial(2 * k + 1) for k in range(8))
        c1 = sum((-1) ** (k + 1) * th ** (2 * k) / math.factorial(2 * k) for k in range(1, 8))
        want = [(v * s - vlat * c1) / w, (v * c1 + vlat * s) / w, th]
        np.testing.assert_allclose(U, want, rtol=1e-12, atol=1e-15)
    J = np.asarray(jax.jacfwd(body_increment)(u, dt))
    assert np.all(np.isfinite(J))
    np.testing.assert_allclose(J, _fd(lambda x: body_increment(jnp.asarray(x), dt), u, 1e-6), atol=1e-8)
    g = jax.grad(lambda uu: jnp.sum(body_increment(uu, dt) ** 2))(u)
    assert np.all(np.isfinite(np.asarray(g)))


@pytest.mark.parametrize("w", [0.0, 0.3])
def test_motion_edge_equals_world_frame_mahalanobis_of_eq7(w):
    """Eq. 1 with Lambda of eq. 7 (world frame) equals the g2o-form factor's whitened norm."""
    rng = np.random.default_rng(1)
    sig = jnp.array([0.05, 0.02, 0.01])
    for _ in range(5):
        x_prev = jnp.asarray(rng.normal(size=3) * [2, 2, 2])
        u = jnp.array([0.5, 0.0, w])
        x_i = predict(x_prev, u, 1.0) + jnp.asarray(rng.normal(size=3) * 0.02)
        e_w = predict(x_prev, u, 1.0) - x_i
        e_w = e_w.at[2].set(hz.motion.wrap_angle(e_w[2]))
        Lam = motion_covariance(x_prev, u, 1.0, sig)
        want = float(e_w @ jnp.linalg.solve(Lam, e_w))
        z, W = motion_edge(u, 1.0, sig)
        g = F.between_factors([0], [1], z[None], sqrt_info=W[None])
        got = float(jnp.sum(g.whitened(jnp.stack([x_prev, x_i]), jnp.zeros((0, 2))) ** 2))
        assert got == pytest.approx(want, rel=1e-10)


def test_observation_covariance_eq11():
    r, b, sr, sb = 3.0, 0.7, 0.1, 0.02
    S = np.asarray(hz.observation_covariance(jnp.asarray(r), jnp.asarray(b), sr, sb))
    R = np.array([[np.cos(b), -np.sin(b)], [np.sin(b), np.cos(b)]])
    np.testing.assert_allclose(S, R @ np.diag([sr ** 2, r ** 2 * sb ** 2]) @ R.T, rtol=1e-13)
    # first-order propagation of (r, b) -> (r cos b, r sin b) gives the same matrix
    Jp = np.array([[np.cos(b), -r * np.sin(b)], [np.sin(b), r * np.cos(b)]])
    np.testing.assert_allclose(S, Jp @ np.diag([sr ** 2, sb ** 2]) @ Jp.T, rtol=1e-12)


_linearize = eqx.filter_jit(lambda g, p, l: g.linearize(p, l))


def _random_groups(rng):
    k = 4
    W3 = np.triu(rng.normal(size=(k, 3, 3))) + 3 * np.eye(3)
    W2 = np.triu(rng.normal(size=(k, 2, 2))) + 3 * np.eye(2)
    ip = lambda n: rng.integers(0, n, size=k)  # noqa: E731
    return [
        F.between_factors(ip(6), ip(6), rng.normal(size=(k, 3)), sqrt_info=W3),
        F.motion_factors(ip(6), ip(6), np.c_[rng.uniform(0.2, 1, k), np.zeros(k), [0.0, 0.0, 0.3, -0.2]],
                         0.8, [0.05, 0.02, 0.01]),
        F.prior_factors(ip(6), rng.normal(size=(k, 3)), sqrt_info=W3),
        F.point_factors(ip(6), ip(5), rng.normal(size=(k, 2)), sqrt_info=W2),
        F.range_bearing_factors(ip(6), ip(5), rng.uniform(1, 4, k), rng.uniform(-2, 2, k), 0.05, 0.02),
        F.anchored_range_bearing_factors(ip(6), ip(6), ip(5), rng.uniform(1, 4, k), rng.uniform(-2, 2, k), 0.05, 0.02),
        F.rendezvous_factors(ip(6), ip(6), ip(6), ip(6), rng.uniform(1, 4, k), rng.uniform(-2, 2, k), 0.05, 0.02),
        F.point_prior_factors(ip(5), rng.normal(size=(k, 2)), sqrt_info=W2),
    ]


def test_every_factor_jacobian_against_central_differences():
    """Per-factor blocks, scattered into the group's dense Jacobian, equal central differences."""
    rng = np.random.default_rng(3)
    poses = jnp.asarray(rng.normal(size=(6, 3)) * [3, 3, 1])
    points = jnp.asarray(rng.normal(size=(5, 2)) * 3)
    x0 = np.concatenate([np.asarray(poses).ravel(), np.asarray(points).ravel()])
    for g in _random_groups(rng):
        fn = jax.jit(lambda x, g=g: g.whitened(x[:18].reshape(6, 3), x[18:].reshape(5, 2)).reshape(-1))
        num = _fd(fn, x0)
        r, J = _linearize(g, poses, points)
        np.testing.assert_allclose(r.reshape(-1), fn(x0), atol=1e-12)
        dense = np.zeros((g.size * g.dim, x0.size))
        for s, (slot, idx) in enumerate(zip(g.slots, g.indices)):
            d = 3 if slot == F.POSE else 2
            assert J[s].shape == (g.size, g.dim, d)
            for k in range(g.size):
                c0 = 3 * int(idx[k]) if slot == F.POSE else 18 + 2 * int(idx[k])
                dense[k * g.dim:(k + 1) * g.dim, c0:c0 + d] += np.asarray(J[s][k])
        np.testing.assert_allclose(dense, num, atol=1e-6, err_msg=g.kind)


def test_factor_constructors_reject_bad_input():
    with pytest.raises(ValueError, match="shape"):
        F.between_factors([0], [1], np.zeros((1, 2)))
    with pytest.raises(ValueError, match="non-finite"):
        F.point_factors([0], [0], np.array([[np.nan, 1.0]]))
    with pytest.raises(ValueError, match="sigma"):
        F.motion_factors([0], [1], np.array([[1.0, 0, 0]]), 1.0, [0.1, -0.1, 0.1])
    with pytest.raises(ValueError, match="sigma_r"):
        F.range_bearing_factors([0], [0], [1.0], [0.0], -0.1, 0.01)
    with pytest.raises(ValueError, match="negative range"):
        F.range_bearing_factors([0], [0], [-1.0], [0.0], 0.1, 0.01)
    with pytest.raises(ValueError, match="differ in length"):
        F.range_bearing_factors([0], [0], [1.0, 2.0], [0.0], 0.1, 0.01)
    with pytest.raises(ValueError, match="positive definite"):
        F.between_factors([0], [1], np.zeros((1, 3)), information=-np.eye(3))
    with pytest.raises(ValueError, match="expected 2 indices"):
        F.between_factors([0, 1], [1], np.zeros((2, 3)))
    with pytest.raises(ValueError, match="negative index"):
        F.prior_factors([-1], np.zeros((1, 3)))

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsam import geometry as G


def _np_compose(a, b):
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1],
                     np.angle(np.exp(1j * (a[2] + b[2])))])


def test_wrap_angle_interval_and_derivative():
    a = jnp.array([-3 * np.pi, -np.pi, -1.0, 0.0, np.pi, 2.5 * np.pi, 7.0])
    w = np.asarray(G.wrap_angle(a))
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    np.testing.assert_allclose(np.exp(1j * w), np.exp(1j * np.asarray(a)), atol=1e-12)
    assert w[1] == pytest.approx(np.pi) and w[4] == pytest.approx(np.pi)
    g = jax.vmap(jax.grad(G.wrap_angle))(a)
    np.testing.assert_allclose(g, 1.0)


def test_compose_inverse_between_against_numpy():
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = rng.normal(size=3) * [3, 3, 2]
        b = rng.normal(size=3) * [3, 3, 2]
        np.testing.assert_allclose(G.compose(a, b), _np_compose(a, b), atol=1e-12)
        ident = G.compose(a, G.inverse(a))
        np.testing.assert_allclose(ident, np.zeros(3), atol=1e-12)
        np.testing.assert_allclose(G.compose(a, G.between(a, b)), np.r_[b[:2], np.angle(np.exp(1j * b[2]))],
                                   atol=1e-12)
        p = rng.normal(size=2)
        np.testing.assert_allclose(G.inverse_transform_point(a, G.transform_point(a, p)), p, atol=1e-12)


def test_batched_shapes():
    a = jnp.zeros((4, 5, 3))
    assert G.compose(a, a).shape == (4, 5, 3)
    assert G.rotation(jnp.zeros((4, 5))).shape == (4, 5, 2, 2)

"""Simulated tilted scans against closed forms on planes, and their points on the terrain."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsam import grids as G
from jaxsam.simulation import terrain as tr
from jaxsam.simulation.scans import simulate_scans, true_ranges

ANGLES = np.deg2rad(np.linspace(-50, 50, 51))
MOUNT = G.LaserMount(offset=(0.3, 0.1, 0.5), tilt=np.deg2rad(20.0), angles=ANGLES, max_range=8.0)
FLAT = tr.flat((-3.0, 12.0, -6.0, 6.0), 0.1, height=0.2)
sim = jax.jit(simulate_scans, static_argnames=("n_steps", "batch_size", "range_sigma", "dropout"))
truth = jax.jit(true_ranges, static_argnames=("n_steps", "batch_size"))
points = jax.jit(jax.vmap(G.scan_points, in_axes=(0, 0, None)))


def poses():
    return jnp.array([[0.0, 0.0, 0.0, 0.2, 0.0],
                      [1.0, -0.5, 0.7, 0.25, 0.05],
                      [2.0, 1.0, -2.0, 0.2, -0.08]])


def test_ranges_on_a_plane_match_closed_form():
    P = poses()
    r = np.asarray(truth(FLAT, P, MOUNT))
    for k, p in enumerate(np.asarray(P)):
        # Laser origin height above the plane, and the beam's downward component.
        ox = MOUNT.offset
        origin_z = p[3] + (-np.sin(p[4]) * ox[0] + np.cos(p[4]) * ox[2])
        down = np.sin(p[4] + float(MOUNT.tilt)) * np.cos(ANGLES)
        np.testing.assert_allclose(r[k], (origin_z - 0.2) / down, rtol=1e-9)


def test_points_lie_on_the_terrain():
    # A curb, a post and gravel-like bumps, built in NumPy (the builders are tested elsewhere).
    xs, ys = np.arange(-1.0, 6.0 + 1e-9, 0.05), np.arange(-3.0, 3.0 + 1e-9, 0.05)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    h = np.where(Y >= 1.0, 0.12, 0.0) + np.where(np.hypot(X - 1.5, Y - 0.3) < 0.1, 1.0, 0.0)
    h = h + np.where(Y < -1.0, 0.01 * np.random.default_rng(0).standard_normal(X.shape), 0.0)
    terrain = tr.Terrain(h, (-1.0, -3.0), 0.05)
    P = poses().at[:, 3].set(0.0)
    r = truth(terrain, P, MOUNT)
    pts, valid = points(r, P, MOUNT)
    pts, valid = np.asarray(pts), np.asarray(valid)
    assert valid.mean() > 0.9
    h = np.asarray(jax.jit(tr.height_at)(terrain, jnp.asarray(pts[valid][:, :2])))
    np.testing.assert_allclose(pts[valid][:, 2], h, atol=1e-6)


def test_noise_dropout_and_misses():
    P = jnp.tile(poses()[:1], (100, 1))
    data = sim(jax.random.PRNGKey(3), FLAT, P, MOUNT, range_sigma=0.01, dropout=0.1)
    err = np.asarray(data.ranges - data.true_ranges)[np.asarray(data.hit)]
    n = err.size
    # Sample variance against chi-square bounds (99.9 %, normal approximation).
    s2 = np.mean(err ** 2) / 0.01 ** 2
    assert abs(s2 - 1.0) < 3.3 * np.sqrt(2.0 / n)
    drop = 1.0 - np.asarray(data.hit).mean()
    assert abs(drop - 0.1) < 3.3 * np.sqrt(0.09 / data.hit.size)
    assert np.all(np.asarray(data.ranges)[~np.asarray(data.hit)] == 8.0)
    # A laser tilted up never meets the ground: every reading is max range.
    up = G.LaserMount(offset=(0.3, 0.0, 0.5), tilt=-0.2, angles=ANGLES, max_range=8.0)
    d_up = sim(jax.random.PRNGKey(4), FLAT, P, up, range_sigma=0.01, dropout=0.1)
    assert not np.any(np.asarray(d_up.hit))
    assert np.all(np.isinf(np.asarray(d_up.true_ranges)))
    _, valid = points(d_up.ranges, P, up)
    assert not np.any(np.asarray(valid))


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="poses"):
        simulate_scans(jax.random.PRNGKey(0), FLAT, jnp.zeros((3, 4)), MOUNT)
    with pytest.raises(ValueError, match="range_sigma"):
        simulate_scans(jax.random.PRNGKey(0), FLAT, poses(), MOUNT, range_sigma=-1.0)
    with pytest.raises(ValueError, match="dropout"):
        simulate_scans(jax.random.PRNGKey(0), FLAT, poses(), MOUNT, dropout=1.0)
    with pytest.raises(ValueError, match="offset"):
        G.LaserMount(offset=(0.0, 0.0))
    with pytest.raises(ValueError, match="max_range"):
        G.LaserMount(max_range=0.01)
    with pytest.raises(ValueError, match="NaN"):
        G.LaserMount(tilt=np.nan)

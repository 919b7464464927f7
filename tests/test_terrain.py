"""Tests of jaxsam.simulation.terrain: interpolation, slopes, ray casting, builders."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsam.simulation import terrain as T


def _plane(a=0.3, b=-0.2, c=0.5, extent=(-1.0, 4.0, -2.0, 3.0), res=0.1):
    t = T.flat(extent, res)
    xs, ys = T.node_coordinates(t)
    h = a * xs[:, None] + b * ys[None, :] + c
    return T.Terrain(h, t.origin, t.resolution), (a, b, c)


def test_bilinear_reproduces_plane_and_gradient():
    t, (a, b, c) = _plane()
    pts = jax.random.uniform(jax.random.key(0), (50, 2), minval=jnp.array([-1.0, -2.0]),
                             maxval=jnp.array([4.0, 3.0]))
    np.testing.assert_allclose(T.height_at(t, pts), a * pts[:, 0] + b * pts[:, 1] + c, atol=1e-12)
    g = T.height_gradient(t, pts)
    np.testing.assert_allclose(g, np.broadcast_to([a, b], (50, 2)), atol=1e-10)
    heading = jnp.linspace(-3.0, 3.0, 50)
    np.testing.assert_allclose(T.ground_truth_slope(t, pts, heading),
                               a * np.cos(heading) + b * np.sin(heading), atol=1e-10)


def test_bilinear_closed_form_in_one_cell_and_clamping():
    h = jnp.array([[0.0, 1.0], [2.0, 5.0]])
    t = T.Terrain(h, (1.0, 2.0), 0.5)
    u, v = 0.3, 0.8  # fractions in the cell
    xy = jnp.array([1.0 + 0.5 * u, 2.0 + 0.5 * v])
    expected = (1 - u) * (1 - v) * 0 + u * (1 - v) * 2 + (1 - u) * v * 1 + u * v * 5
    assert float(T.height_at(t, xy)) == pytest.approx(expected, abs=1e-14)
    # d/dx = ((1-v)(2-0) + v(5-1)) / 0.5
    gx = ((1 - v) * 2 + v * 4) / 0.5
    np.testing.assert_allclose(T.height_gradient(t, xy)[0], gx, atol=1e-12)
    # outside: border extension
    assert float(T.height_at(t, jnp.array([10.0, 10.0]))) == pytest.approx(5.0)
    assert float(T.height_at(t, jnp.array([-10.0, 2.0]))) == pytest.approx(0.0)


def test_height_at_jit_vmap_and_grad_wrt_heights():
    t, _ = _plane()
    pts = jnp.array([[0.05, 0.05], [1.23, -0.77]])
    f = jax.jit(jax.vmap(T.height_at, in_axes=(None, 0)))
    np.testing.assert_allclose(f(t, pts), T.height_at(t, pts), atol=1e-14)
    # d h(p) / d heights = bilinear weights, summing to one
    w = jax.grad(lambda hh: T.height_at(T.Terrain(hh, t.origin, t.resolution), pts[1]))(t.heights)
    assert float(jnp.sum(w)) == pytest.approx(1.0)
    assert int(jnp.sum(w > 0)) == 4


def test_raycast_against_plane_closed_form():
    t, (a, b, c) = _plane(a=0.1, b=0.05, c=0.0, extent=(-1.0, 12.0, -3.0, 3.0), res=0.1)
    key = jax.random.key(1)
    n = 40
    o = jnp.concatenate([jax.random.uniform(key, (n, 2), minval=-0.5, maxval=0.5),
                         jnp.full((n, 1), 1.0)], axis=1)
    ang = jnp.linspace(0.15, 1.2, n)  # depression angles
    d = jnp.stack([jnp.cos(ang), 0.3 * jnp.sin(3 * ang), -jnp.sin(ang)], axis=1)
    r = T.raycast(t, o, d, 10.0)
    dn = d / jnp.linalg.norm(d, axis=1, keepdims=True)
    # plane: z = a x + b y + c;  o_z + r d_z = a (o_x + r d_x) + b (o_y + r d_y) + c
    r_true = (a * o[:, 0] + b * o[:, 1] + c - o[:, 2]) / (dn[:, 2] - a * dn[:, 0] - b * dn[:, 1])
    np.testing.assert_allclose(r, r_true, atol=1e-9)


def test_raycast_step_and_miss_and_below_ground():
    t = T.flat((0.0, 10.0, -1.0, 1.0), 0.05)
    xs, _ = T.node_coordinates(t)
    h = jnp.where(xs >= 5.0, 0.5, 0.0)[:, None] * jnp.ones((1, t.shape[1]))
    t = T.Terrain(h, t.origin, t.resolution)
    o = jnp.array([[0.0, 0.0, 0.3], [0.0, 0.0, 0.3], [0.0, 0.0, -0.1]])
    d = jnp.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    r = T.raycast(t, o, d, 8.0)
    # horizontal ray at z = 0.3 meets the ramp between x = 4.95 (h=0) and 5.0 (h=0.5)
    assert float(r[0]) == pytest.approx(4.95 + 0.05 * 0.3 / 0.5, abs=1e-9)
    assert np.isinf(float(r[1]))  # straight up: never hits
    assert float(r[2]) == 0.0  # starts below the ground
    r2 = T.raycast(t, o, d, 8.0, miss_value=8.0)
    assert float(r2[1]) == 8.0


def test_raycast_gradient_matches_finite_differences():
    t, _ = _plane(a=0.1, b=0.0, c=0.0, extent=(-1.0, 8.0, -1.0, 1.0), res=0.1)
    o = jnp.array([[0.0, 0.02, 0.8]])
    d = jnp.array([[jnp.cos(0.3), 0.0, -jnp.sin(0.3)]])

    def f(z0):
        return T.raycast(T.Terrain(t.heights + z0, t.origin, t.resolution), o, d, 6.0)[0]

    g = jax.grad(f)(0.0)
    eps = 1e-5
    fd = (f(eps) - f(-eps)) / (2 * eps)
    assert float(g) == pytest.approx(float(fd), rel=1e-5)
    assert abs(float(g)) > 0.5


def test_raycast_bad_shapes():
    t = T.flat()
    with pytest.raises(ValueError, match="origins"):
        T.raycast(t, jnp.zeros((3, 2)), jnp.zeros((3, 2)), 5.0)
    with pytest.raises(ValueError, match="directions"):
        T.raycast(t, jnp.zeros((3, 3)), jnp.zeros((2, 3)), 5.0)


def test_terrain_constructor_errors():
    with pytest.raises(ValueError, match="shape"):
        T.Terrain(jnp.zeros(5))
    with pytest.raises(ValueError, match="NaN"):
        T.Terrain(jnp.array([[0.0, jnp.nan], [0.0, 0.0]]))
    with pytest.raises(ValueError, match="resolution"):
        T.Terrain(jnp.zeros((3, 3)), resolution=-1.0)
    with pytest.raises(ValueError, match="grid shape"):
        T.combine(T.flat((0, 1, 0, 1)), T.flat((0, 2, 0, 1)))


def test_terrain_built_inside_jit_from_a_captured_terrain():
    # A Terrain made under jit from a captured (concrete) one, e.g. the corridor tilted by a
    # traced angle per Monte Carlo run: the origin check must not turn a traced value into a
    # bool (it raised TracerBoolConversionError); the result equals the eager construction.
    base = T.Terrain(jnp.zeros((5, 3)), jnp.array([-1.0, -1.0]), 0.5)
    xs, _ = T.node_coordinates(base)

    def tilted(angle):
        heights = base.heights - jnp.tan(angle) * xs[:, None]
        return T.height_at(T.Terrain(heights, base.origin, base.resolution), jnp.array([[0.7, 0.0]]))

    got = jax.jit(jax.vmap(tilted))(jnp.array([0.0, 0.01, -0.02]))
    np.testing.assert_allclose(np.asarray(got)[:, 0], -np.tan([0.0, 0.01, -0.02]) * 0.7, atol=1e-12)
    with pytest.raises(ValueError, match="origin contains NaN"):
        T.Terrain(jnp.zeros((5, 3)), jnp.array([np.nan, 0.0]), 0.5)


def test_corridor_profile_shape():
    x = jnp.linspace(-2.0, 38.0, 4001)
    z = T.corridor_profile(x)
    s1, s2 = np.tan(np.deg2rad(2.0)), np.tan(np.deg2rad(5.0))
    assert float(z[0]) == 0.0
    np.testing.assert_allclose(float(T.corridor_profile(8.0)), 2.0 * s1, atol=1e-12)  # mid-ramp
    np.testing.assert_allclose(float(T.corridor_profile(13.0)), 4.0 * s1, atol=1e-12)  # plateau
    np.testing.assert_allclose(float(T.corridor_profile(30.0)), 4.0 * s1 + 3.0 * s2, atol=1e-12)
    slope = np.diff(np.asarray(z)) / np.diff(np.asarray(x))
    assert slope.max() == pytest.approx(s2, rel=1e-3) and slope.min() >= -1e-12
    t = T.corridor()
    np.testing.assert_allclose(T.height_at(t, jnp.array([13.0, 0.7])), 4.0 * s1, atol=1e-12)


def test_curb_road_rough_posts_ditch_and_mask():
    key = jax.random.key(3)
    road = T.curb_road(key)
    assert float(T.height_at(road, jnp.array([5.0, 0.0]))) == 0.0
    assert float(T.height_at(road, jnp.array([5.0, 3.0]))) == pytest.approx(0.12)
    xs, ys = T.node_coordinates(road)
    gravel = road.heights[:, np.asarray(ys) <= -2.5]
    assert 0.005 < float(jnp.std(gravel)) < 0.02
    m = T.obstacle_mask(road, max_step=0.08)
    # the curb line is an obstacle along all x, the asphalt is not
    j_curb = int(np.argmin(np.abs(np.asarray(ys) - 2.0)))
    assert bool(jnp.all(m[:, j_curb]))
    assert not bool(jnp.any(m[:, np.abs(np.asarray(ys)) < 1.0]))

    r = T.rough(key, (0.0, 10.0, 0.0, 10.0), 0.05, sigma=0.03, correlation_length=0.3)
    assert float(jnp.std(r.heights)) == pytest.approx(0.03, rel=1e-6)

    posts = T.posts_and_trees(jnp.array([[3.0, 1.0], [6.0, -1.0]]), jnp.array([0.01, 0.2]),
                              jnp.array([1.5, 3.0]), extent=(0.0, 10.0, -2.0, 2.0))
    assert float(T.height_at(posts, jnp.array([3.0, 1.0]))) == pytest.approx(1.5)
    assert float(T.height_at(posts, jnp.array([6.1, -1.1]))) == pytest.approx(3.0)
    assert float(T.height_at(posts, jnp.array([5.0, 0.0]))) == 0.0
    n_tree = int(jnp.sum(posts.heights == 3.0))
    assert abs(n_tree * 0.05 ** 2 - np.pi * 0.2 ** 2) < 0.02  # rasterised disc area

    dt = T.ditch((1.0, 0.0), (9.0, 0.0), width=0.6, depth=0.3, bottom_width=0.2,
                 extent=(0.0, 10.0, -2.0, 2.0))
    assert float(T.height_at(dt, jnp.array([5.0, 0.0]))) == pytest.approx(-0.3)
    assert float(T.height_at(dt, jnp.array([5.0, 0.2]))) == pytest.approx(-0.15)
    assert float(T.height_at(dt, jnp.array([5.0, 0.5]))) == 0.0
    both = T.combine(posts, dt)
    assert float(T.height_at(both, jnp.array([3.0, 1.0]))) == pytest.approx(1.5)
    assert float(T.height_at(both, jnp.array([5.0, 0.0]))) == pytest.approx(-0.3)
    top = T.combine(posts, dt, op="max")
    assert float(T.height_at(top, jnp.array([5.0, 0.0]))) == 0.0

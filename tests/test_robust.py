"""Robust kernels in the whitening of factor groups (jaxsam.association.robust)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

from jaxsam.association.robust import Cauchy, GemanMcClure, Huber
from jaxsam.horizontal import factors as F
from jaxsam.horizontal.linear import DenseCholesky, linearize
from jaxsam.horizontal.problem import Values, cost, make_problem, residuals, stack_problems
from jaxsam.horizontal.solver import GaussNewton, solve, solve_batch

S = np.array([0.0, 0.3, 1.0, 2.2, 2.25, 2.3, 4.0, 9.0, 100.0])


def test_huber_closed_form_quadratic_inside_linear_outside():
    k = 1.5
    h = Huber(k)
    rho = np.asarray(h.rho(jnp.asarray(S)))
    x = np.sqrt(S)
    inside = x <= k
    np.testing.assert_allclose(rho[inside], S[inside], rtol=1e-14)
    np.testing.assert_allclose(rho[~inside], 2 * k * x[~inside] - k * k, rtol=1e-14)
    # linear in |r| outside: equal increments of |r| give equal increments of rho
    xs = jnp.array([3.0, 4.0, 5.0])
    d = np.diff(np.asarray(h.rho(xs ** 2)))
    np.testing.assert_allclose(d, [2 * k, 2 * k], rtol=1e-13)


@pytest.mark.parametrize("kernel", [Huber(1.345), Cauchy(0.8), GemanMcClure(2.0)])
def test_weight_is_derivative_and_scale(kernel):
    s = jnp.asarray(S[1:])
    np.testing.assert_allclose(kernel.weight(s), jax.vmap(jax.grad(kernel.rho))(s), rtol=1e-10)
    np.testing.assert_allclose(kernel.scale(s) ** 2 * s, kernel.rho(s), rtol=1e-12)
    assert float(kernel.scale(jnp.asarray(0.0))) == 1.0
    assert np.isfinite(float(jax.grad(lambda r: kernel.scale(r * r) * r)(0.0)))


@pytest.mark.parametrize("name,k", [("Huber", 1.345), ("Cauchy", 0.9)])
def test_matches_gtsam_mestimators(name, k):
    gtsam = pytest.importorskip("gtsam")
    ref = getattr(gtsam.noiseModel.mEstimator, name)(k)
    ours = {"Huber": Huber, "Cauchy": Cauchy}[name](k)
    for x in np.sqrt(S[1:]):
        assert float(ours.rho(jnp.asarray(x * x))) == pytest.approx(2 * ref.loss(x), rel=1e-12)
        assert float(ours.weight(jnp.asarray(x * x))) == pytest.approx(ref.weight(x), rel=1e-12)


def test_bad_threshold_and_bad_kernel():
    with pytest.raises(ValueError, match="threshold"):
        Huber(-1.0)
    with pytest.raises(ValueError, match="robust"):
        F.point_prior_factors([0], jnp.zeros((1, 2)), robust="huber")


def _location_problem(robust, z):
    k = z.shape[0]
    g = F.point_factors(np.zeros(k, int), np.zeros(k, int), z, covariance=0.1 ** 2 * np.eye(2),
                        robust=robust)
    return make_problem(1, 1, [g], fixed_poses=[0])


Z = np.array([[1.02, 0.98], [0.97, 1.01], [1.01, 1.03], [0.99, 0.96], [1.0, 1.0],
              [1.03, 0.99], [0.98, 1.02], [4.0, -2.0]])  # last one: planted outlier


def test_none_is_quadratic_unchanged():
    p = _location_problem(None, Z)
    v = Values(jnp.zeros((1, 3)), jnp.array([[0.5, 0.2]]))
    r = residuals(p, v)
    np.testing.assert_allclose(r, ((np.array([0.5, 0.2]) - Z) / 0.1).reshape(-1), rtol=1e-12)
    assert float(cost(p, v)) == pytest.approx(float(np.sum(r ** 2)), rel=1e-14)


@pytest.mark.parametrize("kernel", [Huber(1.0), Cauchy(1.0)])
def test_robust_cost_and_reweighted_gradient(kernel):
    p = _location_problem(kernel, Z)
    v = Values(jnp.zeros((1, 3)), jnp.array([[0.7, 0.4]]))
    s = np.sum(((np.array([0.7, 0.4]) - Z) / 0.1) ** 2, 1)
    assert float(cost(p, v)) == pytest.approx(float(np.sum(kernel.rho(jnp.asarray(s)))), rel=1e-12)
    # normal-equation gradient J^T r equals half the autodiff gradient of the robust cost
    system = DenseCholesky().build(p, linearize(p, v))
    grad = jax.grad(lambda pts: cost(p, Values(v.poses, pts)))(v.points)
    np.testing.assert_allclose(system.g[3:], 0.5 * np.asarray(grad).reshape(-1), rtol=1e-10)


@pytest.mark.parametrize("kernel", [Huber(1.0), Cauchy(1.0)])
def test_robust_solve_downweights_planted_outlier(kernel):
    v0 = Values(jnp.zeros((1, 3)), jnp.array([[1.2, 0.8]]))
    quad = solve(_location_problem(None, Z), v0).values.points[0]
    rob = solve(_location_problem(kernel, Z), v0, GaussNewton(max_iters=100)).values.points[0]
    # independent reference: scipy minimiser of sum rho(||(l - z)/sigma||^2)
    def f(l):
        s = np.sum(((l - Z) / 0.1) ** 2, 1)
        return float(np.sum(kernel.rho(jnp.asarray(s))))
    ref = scipy.optimize.minimize(f, np.array([1.2, 0.8]), method="Nelder-Mead",
                                  options=dict(xatol=1e-10, fatol=1e-12, maxiter=4000)).x
    np.testing.assert_allclose(rob, ref, atol=1e-6)
    inlier_mean = Z[:-1].mean(0)
    np.testing.assert_allclose(quad, Z.mean(0), atol=1e-9)  # the quadratic one is pulled off
    assert np.linalg.norm(rob - inlier_mean) < 0.02 < np.linalg.norm(quad - inlier_mean)


def test_stack_problems_keeps_kernel():
    ps = [_location_problem(Huber(1.0), Z + 0.01 * i) for i in range(3)]
    st = stack_problems(ps)
    assert all(isinstance(g.robust, Huber) for g in st.groups)
    v0 = Values(jnp.zeros((3, 1, 3)), jnp.tile(jnp.array([[[1.2, 0.8]]]), (3, 1, 1)))
    sb = solve_batch(st, v0)
    for i, p in enumerate(ps):
        np.testing.assert_allclose(sb.values.points[i], solve(p, Values(v0.poses[i], v0.points[i])).values.points,
                                   atol=1e-8)

"""Levenberg-Marquardt damping updates: Nielsen's gain-ratio rule and the x10 rule reach the
optimum scipy finds; a chunked solve carries its damping from chunk to chunk."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import least_squares

import jaxsam.horizontal as hz
from jaxsam.datasets.g2o import solve_chunked
from jaxsam.geometry import compose
from jaxsam.horizontal import DenseCholesky, LevenbergMarquardt, Values, make_problem, solve
from jaxsam.horizontal.problem import residuals

N = 24


def _loop_problem(seed=5):
    """A ring of N poses, odometry plus three loop closures, initialised by composing noisy
    odometry with a large heading drift (a strongly nonlinear start)."""
    rng = np.random.default_rng(seed)
    ang = np.linspace(0, 2 * np.pi, N, endpoint=False)
    truth = np.stack([8 * np.cos(ang), 8 * np.sin(ang), ang + np.pi / 2], 1)
    i = np.concatenate([np.arange(N - 1), [N - 1, 0, 6]])
    j = np.concatenate([np.arange(1, N), [0, 12, 18]])
    z = np.stack([np.asarray(hz.factors.between(truth[a], truth[b])) for a, b in zip(i, j)])
    z = z + rng.normal(size=z.shape) * np.array([0.05, 0.05, 0.02])
    g = hz.between_factors(i, j, z, covariance=np.diag([0.05, 0.05, 0.02]) ** 2)
    p = make_problem(N, 0, [g], fixed_poses=[0])
    init = [truth[0]]
    for k in range(N - 1):          # odometry composed with an extra 0.12 rad per step
        zk = z[k] + np.array([0.0, 0.0, 0.12])
        init.append(np.asarray(compose(init[-1], zk)))
    return p, Values(jnp.asarray(np.stack(init)), jnp.zeros((0, 2)))


@pytest.fixture(scope="module")
def loop():
    p, init = _loop_problem()
    lay = p.layout
    free = np.asarray(p.free_mask()) > 0
    x0 = np.asarray(lay.flatten(init))

    def full(xf):
        x = x0.copy()
        x[free] = xf
        return jnp.asarray(x)

    res = jax.jit(lambda x: residuals(p, lay.unflatten(x)))
    jac = jax.jit(jax.jacfwd(lambda x: residuals(p, lay.unflatten(x))))
    ref = least_squares(lambda xf: np.asarray(res(full(xf))), x0[free],
                        jac=lambda xf: np.asarray(jac(full(xf)))[:, free],
                        xtol=1e-15, ftol=1e-15, gtol=1e-15, method="lm")
    return p, init, 2 * ref.cost, np.asarray(full(ref.x))


@pytest.mark.parametrize("rule", ["nielsen", "multiplicative"])
def test_damping_rules_reach_the_scipy_optimum(loop, rule):
    p, init, c_ref, x_ref = loop
    c0 = float(hz.problem.cost(p, init))
    assert c0 > 1e4 * c_ref          # a hard start: far from the optimum
    sol = solve(p, init, LevenbergMarquardt(damping_update=rule, linear_solver=DenseCholesky()), adjoint=None)
    assert int(sol.status) == 0
    np.testing.assert_allclose(float(sol.cost), c_ref, rtol=1e-9)
    x = np.asarray(p.layout.flatten(sol.values))
    d = x - x_ref
    d[2::3] = (d[2::3] + np.pi) % (2 * np.pi) - np.pi
    assert np.max(np.abs(d)) < 1e-6
    assert float(sol.damping) > 0.0


def test_chunked_solve_carries_the_damping(loop):
    """Chunks of one iteration each reach the optimum in at most twice the iterations of one
    solve (only Nielsen's ``nu`` restarts at a chunk, so runs of rejections grow slower). Before the damping carried over,
    every chunk restarted at the initial lambda, where this start's first steps are rejected, and
    the chunked solve never got past them."""
    p, init, c_ref, _ = loop
    lm = LevenbergMarquardt(max_iters=200, linear_solver=DenseCholesky())
    one = solve(p, init, lm, adjoint=None)
    assert int(one.status) == 0 and int(one.iterations) < 30
    chunked, _, _ = solve_chunked(p, init, lm, chunk_iters=1)
    assert int(chunked.status) == 0
    np.testing.assert_allclose(float(chunked.cost), c_ref, rtol=1e-9)
    assert int(chunked.iterations) <= 2 * int(one.iterations)


def test_unknown_damping_rule_is_named():
    with pytest.raises(ValueError, match="damping_update"):
        LevenbergMarquardt(damping_update="x10")


def test_warm_up_is_one_negligible_iteration(loop):
    """``warm_up`` runs the compiled solve once at ``WARMUP_LAMBDA``: one iteration whose step
    leaves the start unchanged to 1e-12 (so its cost is one iteration, whatever the problem),
    and the timed solve after it is the plain solve."""
    import dataclasses

    import equinox as eqx

    from jaxsam.datasets.g2o import WARMUP_LAMBDA, warm_up

    p, init, c_ref, _ = loop
    lm = LevenbergMarquardt(max_iters=50, linear_solver=DenseCholesky())
    lm = dataclasses.replace(lm, initial_lambda=jnp.asarray(1e-8))
    compiled = eqx.filter_jit(solve).lower(p, init, lm).compile()
    seen = []

    def run(s):
        seen.append(float(s.initial_lambda))
        out = compiled(p, init, s)
        seen.append(out)
        return out

    assert warm_up(run, lm) > 0.0
    lam, warm = seen
    assert lam == WARMUP_LAMBDA and int(warm.iterations) == 1
    np.testing.assert_allclose(np.asarray(warm.values.poses), np.asarray(init.poses), atol=1e-12)
    sol = compiled(p, init, lm)
    np.testing.assert_allclose(float(sol.cost), c_ref, rtol=1e-9)

"""The structured (chain + border) linear solve reproduces the dense Cholesky path."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _graphs import pose_graph

from jaxsam.horizontal.csam import joint_problem
from jaxsam.horizontal.linear import DenseCholesky, linearize
from jaxsam.horizontal.problem import Values, cost, stack_problems
from jaxsam.horizontal.solver import (LevenbergMarquardt, marginal_covariances, solve,
                                      solve_batch)
from jaxsam.horizontal.structured import ChainSchur, chain_structure
from jaxsam.simulation.two_vehicles import Scenario, make_layout, simulate

DENSE = DenseCholesky()


@pytest.fixture(scope="module")
def csam():
    sc = Scenario(num_steps=24)
    layout = make_layout(sc)
    sim = jax.jit(lambda key: simulate(key, sc, layout))
    cps = [joint_problem(sc, layout, sim(jax.random.PRNGKey(k))) for k in range(3)]
    return sc, layout, cps, ChainSchur(cps[0].problem)


def _loop_graph():
    """A pose graph with odometry, loop closures and a prior (g2o-like), no points."""
    rng = np.random.default_rng(0)
    N = 40
    t = np.linspace(0, 2 * np.pi, N, endpoint=False)
    truth = np.stack([3 * np.cos(t), 3 * np.sin(t), t + np.pi / 2], 1)
    i = np.concatenate([np.arange(N - 1), [0, 5, 10, 30]])
    j = np.concatenate([np.arange(1, N), [N - 1, 25, 35, 38]])
    return pose_graph(truth, i, j, rng)


def test_structure_is_chain_plus_border(csam):
    sc, layout, cps, ls = csam
    p = cps[0].problem
    st = chain_structure(p)
    T = sc.num_steps
    # anchor of Q couples to every Q pose: border; every rendezvous pair has one end in border
    assert 2 * T + 1 in st.border_poses
    for t in layout.rdv_time:
        assert (t in st.border_poses) or (T + t in st.border_poses)
    assert ls.num_chain + ls.num_border_poses == p.num_poses
    assert ls.num_border == 3 * ls.num_border_poses + 2 * p.num_points
    # chain + border is a permutation of all variables
    allc = np.sort(np.concatenate([st.chain_cols.reshape(-1), st.border_cols]))
    np.testing.assert_array_equal(allc, np.arange(p.num_variables))


@eqx.filter_jit
def _steps(ls, p, v, damping):
    """Dense and structured steps, gradients and diagonals: one compile for every damping."""
    lin = linearize(p, v)
    sd, ss = DENSE.build(p, lin), ls.build(p, lin)
    return DENSE.solve(p, sd, damping), ls.solve(p, ss, damping), sd, ss


@pytest.mark.parametrize("damping", [0.0, 1e-3, 10.0])
def test_step_matches_dense(csam, damping):
    _, _, cps, ls = csam
    p, v = cps[0].problem, cps[0].init
    a, b, sd, ss = _steps(ls, p, v, jnp.asarray(damping))
    np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-10 * float(jnp.max(jnp.abs(a))))
    # the gradient and diagonal agree with the dense normal equations
    np.testing.assert_allclose(ss.g, sd.g, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(ss.diag, jnp.diag(sd.H), rtol=1e-10, atol=1e-10)


@eqx.filter_jit
def _rhs_and_columns(ls, p, v, rhs, cols):
    lin = linearize(p, v)
    sd, ss = DENSE.build(p, lin), ls.build(p, lin)
    return (DENSE.solve_rhs(p, sd, rhs), ls.solve_rhs(p, ss, rhs),
            DENSE.covariance_columns(p, sd, cols), ls.covariance_columns(p, ss, cols))


def test_solve_rhs_and_covariance_columns_match_dense(csam):
    _, _, cps, ls = csam
    p, v = cps[1].problem, cps[1].init
    rhs = jax.random.normal(jax.random.PRNGKey(3), (p.num_variables,))
    cols = jnp.array([0, 3, 4, 5, 3 * (p.num_poses - 1) + 2, p.num_variables - 2, p.num_variables - 1])
    a, b, Cd, Cs = _rhs_and_columns(ls, p, v, rhs, cols)
    np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-12 * float(jnp.max(jnp.abs(a))))
    np.testing.assert_allclose(Cs, Cd, rtol=1e-9, atol=1e-12 * float(jnp.max(jnp.abs(Cd))))


def test_solution_cost_and_marginals_match_dense(csam):
    sc, _, cps, ls = csam
    p, v = cps[0].problem, cps[0].init
    sd = solve(p, v)
    ss = solve(p, v, LevenbergMarquardt(linear_solver=ls))
    assert int(ss.status) == 0
    assert abs(float(ss.cost) - float(sd.cost)) <= 1e-8 * float(sd.cost)
    np.testing.assert_allclose(ss.values.poses, sd.values.poses, atol=1e-7)
    np.testing.assert_allclose(ss.values.points, sd.values.points, atol=1e-7)
    ids = [1, sc.num_steps + 3, 2 * sc.num_steps + 1]
    pd, ld = marginal_covariances(p, sd.values, poses=ids, points=[0, 2])
    ps, lt = marginal_covariances(p, sd.values, poses=ids, points=[0, 2], linear_solver=ls)
    np.testing.assert_allclose(ps, pd, rtol=1e-8, atol=1e-14)
    np.testing.assert_allclose(lt, ld, rtol=1e-8, atol=1e-14)


def test_vmap_batch_matches_dense_per_problem(csam):
    _, _, cps, ls = csam
    stacked = stack_problems([c.problem for c in cps])
    init = Values(jnp.stack([c.init.poses for c in cps]), jnp.stack([c.init.points for c in cps]))
    sb = solve_batch(stacked, init, LevenbergMarquardt(linear_solver=ls), batch_size=None)  # one vmap
    for k, c in enumerate(cps):
        ref = solve(c.problem, c.init)
        assert abs(float(sb.cost[k]) - float(ref.cost)) <= 1e-8 * float(ref.cost)
        np.testing.assert_allclose(sb.values.poses[k], ref.values.poses, atol=1e-7)


def test_loop_closure_pose_graph_matches_dense():
    p, v = _loop_graph()
    ls = ChainSchur(p)
    st = chain_structure(p)
    assert st.border_poses.size >= 3     # one end of each non-consecutive closure
    # tolerances well past the defaults: at rtol 1e-10 the two stop at points 1e-8 apart
    # (rounding differs between machines), which is within that tolerance, not a bug
    sd = solve(p, v, LevenbergMarquardt(rtol=1e-15, atol=1e-15))
    ss = solve(p, v, LevenbergMarquardt(rtol=1e-15, atol=1e-15, linear_solver=ls))
    assert float(sd.cost) < 0.1 * float(cost(p, v))
    assert abs(float(ss.cost) - float(sd.cost)) <= 1e-8 * float(sd.cost)
    np.testing.assert_allclose(ss.values.poses, sd.values.poses, atol=1e-8)


def test_gradient_through_structured_solve_matches_dense(csam):
    _, _, cps, ls = csam
    p, v = cps[2].problem, cps[2].init
    lin = eqx.filter_jit(linearize)(p, v)
    rhs = jax.random.normal(jax.random.PRNGKey(5), (p.num_variables,))

    def f(solver, scale):
        lin2 = lin._replace(jacobians=tuple(tuple(scale * J for J in Js) for Js in lin.jacobians))
        return jnp.sum(solver.solve_rhs(p, solver.build(p, lin2), rhs) ** 2)

    gd = jax.jit(jax.grad(lambda s: f(DENSE, s)))(1.3)
    gs = jax.jit(jax.grad(lambda s: f(ls, s)))(1.3)
    np.testing.assert_allclose(gs, gd, rtol=1e-8)


def test_wrong_structure_is_rejected(csam):
    _, _, cps, ls = csam
    p, v = _loop_graph()
    with pytest.raises(ValueError, match="ChainSchur: built for"):
        ls.build(p, linearize(p, v))

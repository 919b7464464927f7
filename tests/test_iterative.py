"""Matrix-free PCG (BlockJacobiPCG) against the dense Cholesky path."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsam.horizontal import BlockJacobiPCG, ChainSchur
from jaxsam.horizontal.csam import joint_problem
from jaxsam.horizontal.linear import DenseCholesky, linearize
from jaxsam.horizontal.problem import Values, stack_problems
from jaxsam.horizontal.solver import LevenbergMarquardt, marginal_covariances, solve, solve_batch
from jaxsam.simulation.two_vehicles import Scenario, make_layout, simulate

from test_structured import _loop_graph

DENSE = DenseCholesky()
PCGS = [BlockJacobiPCG(rtol=1e-12), BlockJacobiPCG(rtol=1e-12, preconditioner="block_jacobi")]


@pytest.fixture(scope="module")
def csam():
    sc = Scenario(num_steps=24)
    layout = make_layout(sc)
    return [joint_problem(sc, layout, simulate(jax.random.PRNGKey(k), sc, layout)) for k in range(2)]


@pytest.mark.parametrize("which", ["csam-chain", "loops-chain", "loops-block_jacobi"])
def test_step_and_rhs_equal_dense(csam, which):
    p, v = (csam[0].problem, csam[0].init) if which.startswith("csam") else _loop_graph()
    ls = PCGS[0] if which.endswith("-chain") else PCGS[1]
    rhs = jnp.asarray(np.random.default_rng(1).normal(size=p.num_variables))
    lams = jnp.asarray([0.0, 1e-3, 1.0])

    @jax.jit
    def both(v):
        lin = linearize(p, v)
        out = []
        for solver in (DENSE, ls):
            sy = solver.build(p, lin)
            steps = jax.vmap(lambda lam: solver.solve(p, sy, lam))(lams)
            out.append((sy.g, steps, solver.solve_rhs(p, sy, rhs)))
        return out, jnp.diag(DENSE.build(p, lin).H), ls.build(p, lin).diag

    ((gd, xd, yd), (gp, xp, yp)), hd, hp = both(v)
    np.testing.assert_allclose(gp, gd, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(hp, hd, rtol=1e-12, atol=1e-9)
    for k in range(3):
        assert float(jnp.linalg.norm(xp[k] - xd[k]) / jnp.linalg.norm(xd[k])) < 1e-8, k
    assert float(jnp.linalg.norm(yp - yd) / jnp.linalg.norm(yd)) < 1e-8
    assert float(jnp.max(jnp.abs(yp * (1 - p.free_mask())))) == 0.0   # fixed variables stay 0


def test_lm_and_marginals_equal_dense(csam):
    p, v = csam[0].problem, csam[0].init
    sd = solve(p, v, LevenbergMarquardt())
    sp = solve(p, v, LevenbergMarquardt(linear_solver=BlockJacobiPCG()))
    assert sp.converged
    assert abs(float(sp.cost) - float(sd.cost)) <= 1e-10 * float(sd.cost)
    np.testing.assert_allclose(sp.values.poses, sd.values.poses, atol=1e-8)
    cd = marginal_covariances(p, sd.values, poses=[3, 30], points=[0, 2])
    cp = marginal_covariances(p, sd.values, poses=[3, 30], points=[0, 2],
                              linear_solver=BlockJacobiPCG(rtol=1e-12))
    for a, b in zip(cd, cp):
        np.testing.assert_allclose(b, a, rtol=1e-8, atol=1e-12)


@pytest.mark.slow
def test_batch_equals_loop_and_chain_solver(csam):
    ps = [c.problem for c in csam]
    sp = stack_problems(ps)
    sv = Values(jnp.stack([c.init.poses for c in csam]), jnp.stack([c.init.points for c in csam]))
    lm = LevenbergMarquardt(linear_solver=BlockJacobiPCG())
    batch = solve_batch(sp, sv, lm, batch_size=None)
    for k, c in enumerate(csam):
        ref = solve(c.problem, c.init, LevenbergMarquardt(linear_solver=ChainSchur(c.problem)))
        assert abs(float(batch.cost[k]) - float(ref.cost)) <= 1e-10 * float(ref.cost)


@pytest.mark.slow
def test_solve_rhs_is_differentiable(csam):
    """d/dtheta of a^T H(theta)^-1 b through the CG solve equals the dense Cholesky path."""
    p, v = csam[0].problem, csam[0].init
    rng = np.random.default_rng(2)
    a, b = (jnp.asarray(rng.normal(size=p.num_variables)) for _ in range(2))
    ls = BlockJacobiPCG(rtol=1e-13)

    def f(s, solver):
        lin = linearize(p, Values(v.poses * (1 + 0.01 * s), v.points))
        return a @ solver.solve_rhs(p, solver.build(p, lin), b)

    gd, gp = jax.jit(lambda s: (jax.grad(f)(s, DENSE), jax.grad(f)(s, ls)))(0.3)
    assert np.isfinite(gp) and abs(float(gp - gd)) <= 1e-7 * abs(float(gd))


def test_bad_options_raise():
    with pytest.raises(ValueError, match="preconditioner"):
        BlockJacobiPCG(preconditioner="ilu")
    with pytest.raises(ValueError, match="rtol"):
        BlockJacobiPCG(rtol=0.0)


def test_auto_picks_chain_then_pcg_by_cost(monkeypatch):
    from jaxsam.horizontal import auto as A
    p, _ = _loop_graph()
    monkeypatch.setattr(A, "SMALL", 10)
    assert type(A.make_solver("lm", 10, "auto", p).linear_solver).__name__ == "ChainSchur"
    # a chain step made dearer than PCG's: the cost model moves to the cheapest other candidate
    monkeypatch.setattr(A, "CHAIN_EASY", 0.0)
    monkeypatch.setattr(A, "CHAIN_RATE", 1e-3)
    monkeypatch.setattr(A, "PCG_ITERATIONS", 1)
    assert type(A.make_solver("lm", 10, "auto", p, dense=False).linear_solver).__name__ == "BlockJacobiPCG"
    assert type(A.make_solver("lm", 10, "pcg").linear_solver).__name__ == "BlockJacobiPCG"
    with pytest.raises(ValueError, match="unknown linear solver"):
        A.make_solver("lm", 10, "qr", p)

"""The CHOLMOD custom-call solver (CholmodCholesky) reproduces the dense Cholesky path."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _graphs import csam_trials, vmap_steps
from test_sparse import _close, _loop_graph, _with_group

from jaxsam.horizontal.cholmod import available
from jaxsam.horizontal.linear import DenseCholesky, linearize
from jaxsam.horizontal.problem import cost
from jaxsam.horizontal.solver import LevenbergMarquardt, marginal_covariances, solve
from jaxsam.tuning.losses import logdet_spd

pytestmark = pytest.mark.skipif(not available(), reason="CHOLMOD custom call not built (needs g++ and libsuitesparse-dev)")
DENSE = DenseCholesky()


@pytest.fixture(scope="module")
def csam():
    from jaxsam.horizontal.cholmod import CholmodCholesky

    sc, _, cps = csam_trials()
    return sc, cps, CholmodCholesky(cps[0].problem)


@pytest.fixture(scope="module")
def loop():
    from jaxsam.horizontal.cholmod import CholmodCholesky

    p, v = _loop_graph()
    return p, v, CholmodCholesky(p)


def _system(ls, p, v):
    return ls.build(p, linearize(p, v))


@pytest.mark.parametrize("which", ["loop", "csam"])
def test_step_solve_logdet_covariance_match_dense(which, csam, loop):
    p, v, ls = loop if which == "loop" else (csam[1][0].problem, csam[1][0].init, csam[2])
    rhs = jax.random.normal(jax.random.PRNGKey(3), (p.num_variables,))
    cols = jnp.array([0, 4, 3 * (p.num_poses - 1) + 2, p.num_variables - 1])
    blocks = 3 * jnp.array([1, p.num_poses // 2])[:, None] + jnp.arange(3)[None, :]

    @eqx.filter_jit
    def go(ls):
        s = _system(ls, p, v)
        ld = logdet_spd(s.H) if isinstance(ls, DenseCholesky) else ls.logdet(p, s)
        return (jnp.stack([ls.solve(p, s, d) for d in (0.0, 1e-3, 10.0)]), ls.solve_rhs(p, s, rhs), ld,
                ls.covariance_columns(p, s, cols), ls.covariance_columns(p, s, blocks.reshape(-1)))

    got, ref = go(ls), go(DENSE)
    for a, b in zip(got, ref):
        _close(a, b)
    fixed = np.asarray(p.free_mask()) == 0
    assert np.all(np.asarray(got[0])[:, fixed] == 0.0)
    C = eqx.filter_jit(lambda ls: ls.covariance_blocks(p, _system(ls, p, v), blocks))(ls)
    _close(C, np.asarray(got[4]).reshape(p.num_variables, *blocks.shape)[np.asarray(blocks),
                                                                          np.arange(2)[:, None], :])
    assert ls.nnz < p.num_variables * (p.num_variables + 1) // 2


def test_vmap_over_stacked_batch_matches_dense(csam):
    _, cps, ls = csam
    steps, dense = vmap_steps(ls, cps)
    for k, d in enumerate(dense):
        _close(steps[k], d)


def test_grad_through_steps_matches_dense_and_logdet_grad_is_refused(csam):
    """Reverse mode through ``x = H^-1 b`` (custom VJP: one more CHOLMOD solve) equals the
    dense path's autodiff; the gradient of ``logdet`` raises a clear error."""
    _, cps, ls = csam
    p, v = cps[2].problem, cps[2].init
    w = jax.random.normal(jax.random.PRNGKey(5), (p.num_variables,))
    gi = max(range(len(p.groups)), key=lambda i: p.groups[i].size)
    z0, S0 = p.groups[gi].measurement, p.groups[gi].sqrt_info

    def f(solver, z, S):
        q = _with_group(p, gi, z, S)
        s = _system(solver, q, v)
        return jnp.sum(w * solver.solve(q, s, 1e-2)) + jnp.sum(w * solver.solve_rhs(q, s, w))

    gd = jax.jit(jax.grad(lambda z, S: f(DENSE, z, S), argnums=(0, 1)))(z0, S0)
    gs = jax.jit(jax.grad(lambda z, S: f(ls, z, S), argnums=(0, 1)))(z0, S0)
    for a, b in zip(gs, gd):
        assert float(jnp.max(jnp.abs(b))) > 0
        _close(a, b, 1e-9)
    with pytest.raises(NotImplementedError, match="logdet is not differentiable"):
        jax.jit(jax.grad(lambda S: ls.logdet(p, _system(ls, _with_group(p, gi, sqrt_info=S), v))))(S0)


def test_lm_solve_and_implicit_gradient_match_dense(loop):
    p, v, ls = loop
    lm = dict(rtol=1e-14, atol=1e-14)
    sd = solve(p, v, LevenbergMarquardt(**lm, linear_solver=DENSE))
    ss = solve(p, v, LevenbergMarquardt(**lm, linear_solver=ls))
    assert int(ss.status) == 0 and float(sd.cost) < 0.5 * float(cost(p, v))
    assert abs(float(ss.cost) - float(sd.cost)) <= 1e-9 * float(sd.cost)
    np.testing.assert_allclose(ss.values.poses, sd.values.poses, atol=1e-7)
    pd, _ = marginal_covariances(p, sd.values, poses=[3, 40])
    ps, _ = marginal_covariances(p, sd.values, poses=[3, 40], linear_solver=ls)
    _close(ps, pd)


def test_singular_system_gives_nan_not_an_exception(loop):
    p, v, ls = loop
    s = eqx.filter_jit(_system)(ls, p, v)
    bad = s._replace(buf=s.buf.at[ls.diag_index[5]].set(-1.0))
    assert np.all(np.isnan(np.asarray(jax.jit(lambda b: ls.solve_rhs(p, b, s.g))(bad))))


def test_malformed_pattern_is_refused_with_its_name():
    """The custom call checks a new pattern before CHOLMOD reads it (an out-of-range or
    unsorted row would be out-of-bounds memory there); a valid one solves a 2 x 2 system."""
    from jaxsam.horizontal.cholmod import _TARGET

    out = (jax.ShapeDtypeStruct((2,), jnp.float64), jax.ShapeDtypeStruct((), jnp.float64))
    call = jax.ffi.ffi_call(_TARGET, out)
    data, rhs = jnp.array([4.0, 1.0, 3.0]), jnp.array([1.0, 2.0])
    x, ld = call(data, rhs, jnp.array([0, 2, 3], jnp.int32), jnp.array([0, 1, 1], jnp.int32))
    np.testing.assert_allclose(x, np.linalg.solve([[4.0, 1.0], [1.0, 3.0]], [1.0, 2.0]), rtol=1e-14)
    np.testing.assert_allclose(ld, np.log(11.0), rtol=1e-14)
    for indptr, indices in [([0, 2, 3], [0, 5, 1]), ([0, 2, 3], [1, 0, 1]), ([1, 2, 3], [0, 1, 1])]:
        with pytest.raises(Exception, match="not a sorted CSC pattern"):
            jax.block_until_ready(call(data, rhs, jnp.array(indptr, jnp.int32), jnp.array(indices, jnp.int32)))


def test_auto_picks_cholmod_only_when_asked():
    from jaxsam.horizontal.auto import choose_linear_solver, linear_solver_by_name
    from jaxsam.horizontal.cholmod import CholmodCholesky

    from _graphs import pose_graph

    rng = np.random.default_rng(1)                     # many loop closures: no cheap chain + Schur
    N = 600
    t = np.linspace(0, 8 * np.pi, N)
    truth = np.stack([5 * np.cos(t), 5 * np.sin(t), t + np.pi / 2], 1)
    ci = rng.integers(0, N - 40, 150)
    big, bv = pose_graph(truth, np.concatenate([np.arange(N - 1), ci]),
                         np.concatenate([np.arange(1, N), ci + rng.integers(20, 40, 150)]), rng)
    assert isinstance(choose_linear_solver(big, cholmod=True), CholmodCholesky)
    assert not isinstance(choose_linear_solver(big), CholmodCholesky)          # library default: pure JAX
    small, _ = _loop_graph(N=20)
    assert isinstance(choose_linear_solver(small, cholmod=True), DenseCholesky)
    assert isinstance(linear_solver_by_name("cholmod", big), CholmodCholesky)
    with pytest.raises(ValueError, match="CholmodCholesky: built for"):
        linear_solver_by_name("cholmod", small).build(big, eqx.filter_jit(linearize)(big, bv))


def test_traced_program_is_cached_and_round_trips(loop, tmp_path, monkeypatch):
    """A solve through the custom call is exportable: ``jaxsam.cache.compile_traced`` writes its
    traced program (a cached rerun neither traces nor compiles), and the program read back
    gives the same step."""
    from jaxsam.cache import compile_traced

    p, v, ls = loop
    monkeypatch.setenv("JAXSAM_CACHE_DIR", str(tmp_path))
    lm = LevenbergMarquardt(max_iters=4, linear_solver=ls)
    first = compile_traced(solve, (p, v, lm))(p, v, lm)
    assert len(list((tmp_path / "export").glob("*.jaxexport"))) == 1
    again = compile_traced(solve, (p, v, lm))(p, v, lm)        # read back from the export cache
    _close(again.values.poses, first.values.poses, 1e-14)
    ref = solve(p, v, LevenbergMarquardt(max_iters=4, linear_solver=DENSE))
    _close(first.values.poses, ref.values.poses, 1e-9)


def test_failed_build_leaves_no_library(tmp_path, monkeypatch):
    from jaxsam.horizontal import cholmod

    monkeypatch.setenv("JAXSAM_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    with pytest.raises(FileNotFoundError):
        cholmod._build()
    assert not list((tmp_path / "ffi").glob("*.so"))
    monkeypatch.setenv("JAXSAM_SUITESPARSE_INCLUDE", str(tmp_path / "none"))   # headers missing:
    with pytest.raises(FileNotFoundError, match="libsuitesparse-dev"):           # named, no compiler run
        cholmod._build()


def test_many_patterns_in_one_process_stay_correct():
    """More patterns than the custom call keeps (16): each solve still equals dense Cholesky,
    a pattern seen again after the reset included; one compiled function serves them all
    (bucketed stored entries)."""
    import equinox as eqx
    from _graphs import pose_graph

    from jaxsam.horizontal.cholmod import CholmodCholesky

    N = 40
    t = np.linspace(0, 4 * np.pi, N)
    truth = np.stack([4 * np.cos(t), 4 * np.sin(t), t + np.pi / 2], 1)
    go = eqx.filter_jit(lambda ls, p, v: ls.solve(p, _system(ls, p, v), 1e-3))
    dense = eqx.filter_jit(lambda p, v: DENSE.solve(p, DENSE.build(p, linearize(p, v)), 1e-3))
    seeds = list(range(18)) + [0]
    sizes = set()
    for seed in seeds:
        rng = np.random.default_rng(seed)
        ci = rng.choice(N - 12, 6, replace=False)
        p, v = pose_graph(truth, np.concatenate([np.arange(N - 1), ci]),
                          np.concatenate([np.arange(1, N), ci + 10]), rng)
        ls = CholmodCholesky(p, bucket=True)
        sizes.add(ls.nnz)
        _close(go(ls, p, v), dense(p, v))
    assert len(sizes) == 1

"""The sparse direct solve (SparseCholesky) reproduces the dense Cholesky path."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _graphs import pose_graph

from jaxsam.horizontal.csam import joint_problem
from jaxsam.horizontal.linear import DenseCholesky, linearize
from jaxsam.horizontal.problem import Values, cost, stack_problems
from jaxsam.horizontal.solver import LevenbergMarquardt, marginal_covariances, solve, solve_batch
from jaxsam.horizontal.sparse import SparseCholesky, sparse_structure
from jaxsam.simulation.two_vehicles import Scenario, make_layout, simulate
from jaxsam.tuning.losses import logdet_spd

DENSE = DenseCholesky()


def _loop_graph(N=60, seed=0):
    """A pose graph with odometry, several loop closures and a prior, no points."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 4 * np.pi, N, endpoint=False)
    truth = np.stack([(3 + 0.02 * np.arange(N)) * np.cos(t), (3 + 0.02 * np.arange(N)) * np.sin(t),
                      t + np.pi / 2], 1)
    ci = np.array([0, 5, 10, 30, 2, 12, 20]) * N // 60
    cj = np.array([N - 1, 25 * N // 60, 35 * N // 60, 38 * N // 60, N // 2 + 2 * N // 60,
                   N // 2 + 12 * N // 60, N - 10 * N // 60])
    i = np.concatenate([np.arange(N - 1), ci])
    j = np.concatenate([np.arange(1, N), cj])
    return pose_graph(truth, i, j, rng)


@pytest.fixture(scope="module")
def csam():
    sc = Scenario(num_steps=24)
    layout = make_layout(sc)
    cps = [joint_problem(sc, layout, simulate(jax.random.PRNGKey(k), sc, layout)) for k in range(3)]
    return sc, cps, SparseCholesky(cps[0].problem, leaf_size=4)


@pytest.fixture(scope="module")
def loop():
    p, v = _loop_graph()
    return p, v, SparseCholesky(p, leaf_size=4)


DAMPINGS = (0.0, 1e-3, 10.0)


@eqx.filter_jit
def _quantities(solver, p, v, rhs, cols, blocks):
    """Everything compared against the dense path, in one compiled call per solver."""
    s = solver.build(p, linearize(p, v))
    sparse = isinstance(solver, SparseCholesky)
    out = dict(steps=jnp.stack([solver.solve(p, s, d) for d in DAMPINGS]), g=s.g,
               diag=s.diag if sparse else jnp.diag(s.H), rhs=solver.solve_rhs(p, s, rhs),
               logdet=solver.logdet(p, s) if sparse else logdet_spd(s.H),
               cov=solver.covariance_columns(p, s, cols))
    if sparse:
        out["blocks"] = solver.covariance_blocks(p, s, blocks)
    else:
        C = solver.covariance_columns(p, s, blocks.reshape(-1)).reshape(p.num_variables, *blocks.shape)
        out["blocks"] = C[blocks, jnp.arange(blocks.shape[0])[:, None], :]
    return out


@pytest.fixture(scope="module", params=["loop", "csam"])
def case(request, csam, loop):
    if request.param == "loop":
        p, v, ls = loop
    else:
        p, v, ls = csam[1][0].problem, csam[1][0].init, csam[2]
    rhs = jax.random.normal(jax.random.PRNGKey(3), (p.num_variables,))
    cols = jnp.array([0, 3, 4, 5, 3 * (p.num_poses - 1) + 2, p.num_variables - 2, p.num_variables - 1])
    blocks = 3 * jnp.array([1, p.num_poses // 2, p.num_poses - 1])[:, None] + jnp.arange(3)[None, :]
    return p, ls, _quantities(DENSE, p, v, rhs, cols, blocks), _quantities(ls, p, v, rhs, cols, blocks)


def _close(a, b, tol=1e-10):
    a, b = np.asarray(a), np.asarray(b)
    np.testing.assert_allclose(a, b, rtol=tol, atol=tol * float(np.max(np.abs(b))))


def test_structure_is_a_permutation_with_fill(case):
    p, ls, _, _ = case
    st, _ = sparse_structure(p, leaf_size=4)
    np.testing.assert_array_equal(np.sort(st.perm), np.arange(p.num_variables))
    assert ls.height >= 2 and ls.num_supernodes > 2       # a real tree, not one dense block
    assert ls.nnz < p.num_variables * (p.num_variables + 1) // 2


@pytest.mark.parametrize("k", range(len(DAMPINGS)))
def test_step_matches_dense(case, k):
    p, _, d, s = case
    _close(s["steps"][k], d["steps"][k])
    _close(s["g"], d["g"])
    _close(s["diag"], d["diag"])
    fixed = np.asarray(p.free_mask()) == 0
    assert np.all(np.asarray(s["steps"][k])[fixed] == 0.0)


def test_solve_rhs_logdet_marginals_match_dense(case):
    p, _, d, s = case
    _close(s["rhs"], d["rhs"])
    assert abs(float(s["logdet"]) - float(d["logdet"])) <= 1e-10 * abs(float(d["logdet"]))
    _close(s["cov"], d["cov"])
    _close(s["blocks"], d["blocks"])


def test_csam_has_fixed_variables(csam):
    p = csam[1][0].problem
    assert np.any(np.asarray(p.free_mask()) == 0)       # the fixed-entry checks above bite


def test_vmap_over_stacked_batch_matches_dense(csam):
    _, cps, ls = csam
    stacked = stack_problems([c.problem for c in cps])
    from jaxsam.horizontal.problem import problem_batch_axes
    poses = jnp.stack([c.init.poses for c in cps])
    points = jnp.stack([c.init.points for c in cps])

    def one(solver, p, q, l):
        s = solver.build(p, linearize(p, Values(q, l)))
        return solver.solve(p, s, 1e-3), solver.logdet(p, s) if hasattr(solver, "logdet") else logdet_spd(s.H)

    axes = problem_batch_axes(stacked)
    steps, lds = jax.jit(jax.vmap(lambda p, q, l: one(ls, p, q, l), in_axes=(axes, 0, 0)))(stacked, poses, points)
    dense = eqx.filter_jit(lambda p, q, l: one(DENSE, p, q, l))   # one compile for the three
    for k, c in enumerate(cps):
        d, ldd = dense(c.problem, c.init.poses, c.init.points)
        _close(steps[k], d)
        assert abs(float(lds[k]) - float(ldd)) <= 1e-10 * abs(float(ldd))


def _with_group(p, gi, measurement=None, sqrt_info=None):
    g = p.groups[gi]
    if measurement is not None:
        p = eqx.tree_at(lambda q: q.groups[gi].measurement, p, measurement)
    if sqrt_info is not None:
        p = eqx.tree_at(lambda q: q.groups[gi].sqrt_info, p, sqrt_info)
    return p


def test_grad_of_step_and_logdet_matches_dense(csam):
    _, cps, ls = csam
    p, v = cps[2].problem, cps[2].init
    w = jax.random.normal(jax.random.PRNGKey(5), (p.num_variables,))
    gi = max(range(len(p.groups)), key=lambda i: p.groups[i].size)   # the largest group
    z0, S0 = p.groups[gi].measurement, p.groups[gi].sqrt_info

    def f(solver, z, S):
        q = _with_group(p, gi, z, S)
        s = solver.build(q, linearize(q, v))
        ld = solver.logdet(q, s) if solver is ls else logdet_spd(s.H)
        return jnp.sum(w * solver.solve(q, s, 1e-2)) + 0.01 * ld

    gd = jax.jit(jax.grad(lambda z, S: f(DENSE, z, S), argnums=(0, 1)))(z0, S0)
    gs = jax.jit(jax.grad(lambda z, S: f(ls, z, S), argnums=(0, 1)))(z0, S0)
    for a, b in zip(gs, gd):
        assert float(jnp.max(jnp.abs(b))) > 0
        _close(a, b, 1e-9)


@pytest.mark.parametrize("which", ["loop", "csam"])
def test_lm_solve_reaches_dense_cost(which, csam, loop):
    if which == "loop":
        p, v, ls = loop
    else:
        p, v, ls = csam[1][1].problem, csam[1][1].init, csam[2]   # same structure as cps[0]
    lm = dict(rtol=1e-14, atol=1e-14)
    sd = solve(p, v, LevenbergMarquardt(**lm))
    ss = solve(p, v, LevenbergMarquardt(**lm, linear_solver=ls))
    assert int(ss.status) == 0
    assert float(sd.cost) < 0.5 * float(cost(p, v))
    assert abs(float(ss.cost) - float(sd.cost)) <= 1e-9 * float(sd.cost)
    np.testing.assert_allclose(ss.values.poses, sd.values.poses, atol=1e-7)


def test_marginal_covariances_through_solver(csam):
    sc, cps, ls = csam
    p, v = cps[0].problem, cps[0].init
    ids = [1, sc.num_steps + 3, 2 * sc.num_steps + 1]
    pd, ld = marginal_covariances(p, v, poses=ids, points=[0, 2])
    ps, lt = marginal_covariances(p, v, poses=ids, points=[0, 2], linear_solver=ls)
    _close(ps, pd)
    _close(lt, ld)


def test_wrong_structure_is_rejected(csam, loop):
    p, v, _ = loop
    with pytest.raises(ValueError, match="SparseCholesky: built for"):
        csam[2].build(p, linearize(p, v))


def test_auto_picks_non_dense_above_a_size_threshold():
    from jaxsam.horizontal.auto import choose_linear_solver, solver_costs

    small, _ = _loop_graph(N=20)
    assert isinstance(choose_linear_solver(small), DenseCholesky)
    big, _ = _loop_graph(N=800)
    costs = solver_costs(big)
    assert [c.seconds for c in costs] == sorted(c.seconds for c in costs)
    est = {c.name: c for c in costs}
    assert est["dense"].flops == pytest.approx(big.num_variables ** 3 / 3, rel=0.01)
    assert est["sparse"].flops < 1e-3 * est["dense"].flops
    ls = choose_linear_solver(big)
    assert not isinstance(ls, DenseCholesky)
    assert type(ls).__name__ in ("SparseCholesky", "ChainSchur")


def test_unrolled_schedule_matches_scan_and_dense(loop):
    """The two compiled forms of one factorisation: ``"unrolled"`` (one kernel set per bucket)
    and ``"scan"`` (padded classes in ``lax.scan``) give the dense step and logdet."""
    p, v, _ = loop
    scan = SparseCholesky(p, leaf_size=4, schedule="scan")
    unrolled = SparseCholesky(p, leaf_size=4, schedule="unrolled")
    assert unrolled.num_steps == len(unrolled.phases) and len(scan.phases) <= 3
    assert scan.num_steps >= 1 and all(len(ph.classes) <= 4 for ph in scan.phases)

    @eqx.filter_jit
    def go(ls):
        s = ls.build(p, linearize(p, v))
        return ls.solve(p, s, 1e-3), ls.logdet(p, s)

    @jax.jit
    def dense_ref(v):
        dense = DENSE.build(p, linearize(p, v))
        return DENSE.solve(p, dense, 1e-3), logdet_spd(dense.H)

    ref = dense_ref(v)
    for ls in (unrolled, scan):
        step, ld = go(ls)
        _close(step, ref[0])
        assert abs(float(ld) - float(ref[1])) <= 1e-10 * abs(float(ref[1]))

    # reverse mode through the scan and switch, and vmap over two stacked trials
    def logdet_of(ls, vals):
        return ls.logdet(p, ls.build(p, linearize(p, vals)))
    g_scan = eqx.filter_jit(jax.grad(lambda x: logdet_of(scan, x)))(v)
    g_ref = jax.jit(jax.grad(lambda x: logdet_spd(DENSE.build(p, linearize(p, x)).H)))(v)
    jax.tree.map(lambda a, b: _close(a, b, 1e-8) if np.size(b) else None, g_scan, g_ref)
    v2 = jax.tree.map(lambda x: jnp.stack([x, x * 1.01]), v)
    lds = eqx.filter_jit(jax.vmap(lambda x: logdet_of(scan, x)))(v2)
    ld2 = dense_ref(jax.tree.map(lambda x: x[1], v2))[1]
    assert abs(float(lds[1]) - float(ld2)) <= 1e-10 * abs(float(ld2))
    with pytest.raises(ValueError, match="schedule"):
        SparseCholesky(p, schedule="loop")


def _merge_shapes_reference(buckets, max_classes):
    """The planner's greedy shape merging written plainly (pair loops): the reference for the
    vectorised :func:`jaxsam.horizontal.sparse._merge_shapes`."""
    from jaxsam.horizontal.sparse import _panel_cost
    groups = {}
    for i, (_, ss, C, R) in enumerate(buckets):
        groups.setdefault((C, R), []).append(i)

    def work(C, R, m):
        return sum(buckets[i][1].size for i in m) * _panel_cost(C, R)

    cl = [(C, R, m, work(C, R, m)) for (C, R), m in groups.items()]
    while len(cl) > max(1, max_classes):
        top = None
        for a in range(len(cl)):
            for b in range(a + 1, len(cl)):
                C, R, m = max(cl[a][0], cl[b][0]), max(cl[a][1], cl[b][1]), cl[a][2] + cl[b][2]
                inc = work(C, R, m) - cl[a][3] - cl[b][3]
                if top is None or inc < top[0]:
                    top = (inc, a, b, (C, R, m, work(C, R, m)))
        _, a, b, merged = top
        cl = [x for k, x in enumerate(cl) if k not in (a, b)] + [merged]
    of = np.empty(len(buckets), np.int64)
    for k, (_, _, m, _) in enumerate(cl):
        of[m] = k
    return of, [(C, R) for C, R, _, _ in cl]


@pytest.mark.parametrize("seed", range(4))
def test_shape_merging_matches_the_plain_greedy(seed):
    from jaxsam.horizontal.sparse import _SIZES, _merge_shapes
    rng = np.random.default_rng(seed)
    sizes = _SIZES[:12]
    buckets = [(0, np.arange(rng.integers(1, 40)), int(rng.choice(sizes)), int(rng.choice(sizes)))
               for _ in range(int(rng.integers(3, 25)))]
    for k in (1, 2, 3, 5):
        of, shapes = _merge_shapes(buckets, k)
        of_ref, shapes_ref = _merge_shapes_reference(buckets, k)
        assert shapes == shapes_ref and np.array_equal(of, of_ref)
        assert len(shapes) <= k
        for i, (_, _, C, R) in enumerate(buckets):      # every bucket fits its class
            assert C <= shapes[of[i]][0] and R <= shapes[of[i]][1]

"""The GN/LM solve: truth recovery, an independent SciPy reference, chi2 bands, marginals, batches."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import optimize, stats

from jaxsam import horizontal as hz
from jaxsam.horizontal.csam import joint_problem, vehicle_problem
from jaxsam.horizontal.problem import Values
from jaxsam.simulation.two_vehicles import Scenario, make_layout, simulate

SMALL = Scenario(num_steps=16, num_landmarks=10, slip_vehicle=-1, max_rendezvous=3,
                 area=(-3.0, -3.0, 9.0, 7.0))


@pytest.fixture(scope="module")
def layout():
    L = make_layout(SMALL)
    assert L.rdv_time.size >= 1, "the small scenario must have a rendezvous"
    return L


# --- an independent NumPy implementation of the residuals of every kind ---------------

def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _np_between(a, b):  # a^-1 b
    c, s = np.cos(a[2]), np.sin(a[2])
    d = b[:2] - a[:2]
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], _wrap(b[2] - a[2])])


def _np_compose(a, b):
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], a[2] + b[2]])


def _np_local(pose, p):
    return _np_between(pose, np.r_[p, 0.0])[:2]


def _np_error(kind, vs, z):
    if kind == "between":
        return _np_between(z, _np_between(vs[0], vs[1]))
    if kind == "prior":
        return _np_between(z, vs[0])
    if kind == "point":
        return _np_local(vs[0], vs[1]) - z
    if kind == "anchored_point":
        return _np_local(_np_compose(vs[1], vs[0]), vs[2]) - z
    if kind == "rendezvous":
        tb = _np_compose(vs[3], vs[2])[:2]
        return _np_local(_np_compose(vs[1], vs[0]), tb) - z
    if kind == "point_prior":
        return vs[0] - z
    raise KeyError(kind)


def _np_residuals(problem, poses, points):
    out = []
    for g in problem.groups:
        idx = [np.asarray(i) for i in g.indices]
        z, W, w = np.asarray(g.measurement), np.asarray(g.sqrt_info), np.asarray(g.weight)
        for k in range(g.size):
            vs = [(poses if s == "pose" else points)[i[k]] for s, i in zip(g.slots, idx)]
            out.append(w[k] * W[k] @ _np_error(g.kind, vs, z[k]))
    return np.concatenate(out)


def _scipy_solve(problem, init):
    fp, fl = np.asarray(problem.fixed_poses), np.asarray(problem.fixed_points)
    P0, L0 = np.asarray(init.poses).copy(), np.asarray(init.points).copy()

    def unpack(x):
        P, L = P0.copy(), L0.copy()
        n = (~fp).sum() * 3
        P[~fp] = x[:n].reshape(-1, 3)
        L[~fl] = x[n:].reshape(-1, 2)
        return P, L

    x0 = np.concatenate([P0[~fp].ravel(), L0[~fl].ravel()])
    res = optimize.least_squares(lambda x: _np_residuals(problem, *unpack(x)), x0, method="lm",
                                 xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=20000)
    P, L = unpack(res.x)
    return P, L, float(np.sum(res.fun ** 2))


def test_numpy_residuals_match(layout):
    d = simulate(jax.random.PRNGKey(0), SMALL, layout)
    cp = joint_problem(SMALL, layout, d)
    np.testing.assert_allclose(hz.residuals(cp.problem, cp.init),
                               _np_residuals(cp.problem, np.asarray(cp.init.poses), np.asarray(cp.init.points)),
                               rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1])
def test_optimum_matches_independent_scipy_solve(layout, seed):
    d = simulate(jax.random.PRNGKey(seed), SMALL, layout)
    cp = joint_problem(SMALL, layout, d)
    sol = hz.solve(cp.problem, cp.init)
    assert int(sol.status) == hz.CONVERGED
    P, L, c = _scipy_solve(cp.problem, cp.init)
    assert float(sol.cost) == pytest.approx(c, rel=1e-6)
    got = np.asarray(sol.values.poses)
    np.testing.assert_allclose(got[:, :2], P[:, :2], atol=1e-6)
    np.testing.assert_allclose(_wrap(got[:, 2] - P[:, 2]), 0.0, atol=1e-6)
    np.testing.assert_allclose(sol.values.points, L, atol=1e-6)
    gn = hz.solve(cp.problem, cp.init, hz.GaussNewton())
    assert float(gn.cost) == pytest.approx(c, rel=1e-6)


def test_noise_free_problem_recovers_truth(layout):
    sc = SMALL._replace(sigma_v=1e-12, sigma_vlat=1e-12, sigma_omega=1e-12, sigma_r=1e-12, sigma_beta=1e-12)
    d = simulate(jax.random.PRNGKey(3), sc, layout)
    # the estimator keeps realistic sigmas: noise-free data must still give the truth
    cp = joint_problem(SMALL, layout, d)
    sol = hz.solve(cp.problem, cp.init)
    T = SMALL.num_steps
    got = np.asarray(sol.values.poses)
    np.testing.assert_allclose(got[:T], d.truth_local[0], atol=1e-8)
    np.testing.assert_allclose(got[T:2 * T], d.truth_local[1], atol=1e-8)
    np.testing.assert_allclose(got[2 * T + 1], d.start_Q, atol=1e-8)
    np.testing.assert_allclose(sol.values.points, layout.landmarks[cp.landmark_ids], atol=1e-8)
    assert float(sol.cost) < 1e-12


def test_chi2_over_50_seeded_problems_in_99_band(layout):
    keys = jax.random.split(jax.random.PRNGKey(42), 50)
    data = jax.vmap(lambda k: simulate(k, SMALL, layout))(keys)
    probs = [joint_problem(SMALL, layout, jax.tree.map(lambda a: a[i], data)) for i in range(50)]
    batch = hz.stack_problems([p.problem for p in probs])
    init = Values(jnp.stack([p.init.poses for p in probs]), jnp.stack([p.init.points for p in probs]))
    sol = hz.solve_batch(batch, init)
    assert np.all(np.asarray(sol.status) == hz.CONVERGED)
    dof = int(hz.dof(probs[0].problem))
    chi2 = np.asarray(sol.cost)
    lo, hi = stats.chi2.ppf([0.005, 0.995], dof)
    inside = np.mean((chi2 >= lo) & (chi2 <= hi))
    assert inside >= 0.94, (inside, chi2.min(), chi2.max(), lo, hi)
    lo50, hi50 = stats.chi2.ppf([0.005, 0.995], 50 * dof)
    assert lo50 <= chi2.sum() <= hi50, (chi2.sum() / (50 * dof))
    # the batch equals single solves
    for i in (0, 17):
        s = hz.solve(probs[i].problem, probs[i].init)
        assert float(sol.cost[i]) == pytest.approx(float(s.cost), rel=1e-10)
        np.testing.assert_allclose(sol.values.poses[i], s.values.poses, atol=1e-9)


def test_batch_does_not_recompile_for_new_data(layout):
    def batch(seed):
        keys = jax.random.split(jax.random.PRNGKey(seed), 3)
        probs = [vehicle_problem(SMALL, layout, simulate(k, SMALL, layout), 0) for k in keys]
        return (hz.stack_problems([p.problem for p in probs]),
                Values(jnp.stack([p.init.poses for p in probs]), jnp.stack([p.init.points for p in probs])))

    b1, b2 = batch(1), batch(2)
    compiles = []

    def listen(name, _secs, **_kw):
        if name == "/jax/core/compile/backend_compile_duration":
            compiles.append(name)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        jax.block_until_ready(hz.solve_batch(*b1))
        n = len(compiles)
        jax.block_until_ready(hz.solve_batch(*b2))
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert n >= 1  # the first batch compiles (the listener sees it)
    assert len(compiles) == n  # new data, same structure: no XLA compile


def test_marginals_equal_blocks_of_dense_inverse(layout):
    d = simulate(jax.random.PRNGKey(5), SMALL, layout)
    cp = joint_problem(SMALL, layout, d)
    sol = hz.solve(cp.problem, cp.init)
    p = cp.problem
    x = jnp.concatenate([sol.values.poses.reshape(-1), sol.values.points.reshape(-1)])
    n3 = 3 * p.num_poses
    J = np.asarray(jax.jacfwd(lambda x: hz.residuals(p, Values(x[:n3].reshape(-1, 3), x[n3:].reshape(-1, 2))))(x))
    free = np.asarray(p.free_mask()) > 0
    cov = np.zeros((x.size, x.size))
    cov[np.ix_(free, free)] = np.linalg.inv(J[:, free].T @ J[:, free])
    pose_ids = np.array([1, 5, 2 * SMALL.num_steps + 1])
    pt_ids = np.array([0, 3])
    pc, lc = hz.marginal_covariances(p, sol.values, poses=pose_ids, points=pt_ids)
    for b, i in zip(pc, pose_ids):
        np.testing.assert_allclose(b, cov[3 * i:3 * i + 3, 3 * i:3 * i + 3], rtol=1e-7, atol=1e-14)
    for b, i in zip(lc, pt_ids):
        np.testing.assert_allclose(b, cov[n3 + 2 * i:n3 + 2 * i + 2, n3 + 2 * i:n3 + 2 * i + 2], rtol=1e-7, atol=1e-14)
    fixed_cov, _ = hz.marginal_covariances(p, sol.values, poses=[0])
    np.testing.assert_allclose(fixed_cov, 0.0)


def test_optimistix_cross_check(layout):
    d = simulate(jax.random.PRNGKey(7), SMALL, layout)
    cp = vehicle_problem(SMALL, layout, d, 1)
    sol = hz.solve(cp.problem, cp.init)
    v, c = hz.solve_optimistix(cp.problem, cp.init)
    assert float(c) == pytest.approx(float(sol.cost), rel=1e-8)


def test_gauge_is_fixed_and_said():
    g = hz.between_factors([0, 1], [1, 2], np.array([[1.0, 0, 0.1], [1.0, 0, 0.1]]))
    with pytest.warns(UserWarning, match="holding pose 0 fixed"):
        p = hz.make_problem(3, 0, [g])
    assert "pose 0" in p.gauge_note and bool(p.fixed_poses[0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        p2 = hz.make_problem(3, 0, [g, hz.prior_factors([0], np.zeros((1, 3)))])
    assert p2.gauge_note == "" and not bool(p2.fixed_poses.any())
    sol = hz.solve(p2, Values(jnp.zeros((3, 3)), jnp.zeros((0, 2))))
    np.testing.assert_allclose(sol.values.poses[2, :2], [1.0 + np.cos(0.1), np.sin(0.1)], atol=1e-9)


def test_bad_problem_inputs_raise_named_errors():
    g = hz.point_factors([0], [3], np.zeros((1, 2)))
    with pytest.raises(ValueError, match="unknown point id 3"):
        hz.make_problem(2, 2, [g], fixed_poses=[0])
    with pytest.raises(ValueError, match="unknown id 9"):
        hz.make_problem(2, 4, [g], fixed_poses=[9])
    p = hz.make_problem(2, 4, [g], fixed_poses=[0])
    with pytest.raises(ValueError, match=r"values.poses: expected shape \(2, 3\)"):
        hz.solve(p, Values(jnp.zeros((3, 3)), jnp.zeros((4, 2))))
    with pytest.raises(ValueError, match="non-finite initial"):
        hz.solve(p, Values(jnp.full((2, 3), jnp.nan), jnp.zeros((4, 2))))
    with pytest.raises(ValueError, match="different graph"):
        q = hz.make_problem(2, 4, [hz.point_factors([1], [2], np.zeros((1, 2)))], fixed_poses=[0])
        hz.stack_problems([p, q])
    # initial values captured as constants by a jitted caller are validated, not traced
    from jaxsam.horizontal.problem import check_values
    v0 = Values(jnp.ones((2, 3)), jnp.zeros((4, 2)))
    assert float(jax.jit(lambda: check_values(p, v0).poses.sum())()) == 6.0

"""The open estimator core (issue 14): user variables and factors, the layout, the gauge read
from the graph, the linear-solver interface, gradients through ``solve`` and marginal frames.

References: ``scipy.optimize.least_squares`` on the same residuals, dense NumPy inverses,
central finite differences.
"""

import pathlib
import re
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import least_squares

import jaxsam.horizontal as hz
from jaxsam.horizontal import (BlockJacobiPCG, ChainSchur, DenseCholesky, LevenbergMarquardt, Point2, Pose2,
                               Values, Vector, factor, make_problem, solve)
from jaxsam.horizontal.problem import residuals

ROOT = pathlib.Path(__file__).resolve().parents[1]


class RangeBias(Vector):
    name, dim = "test_range_bias", 1


@factor(Pose2, dim=2, name="test_gps")
def gps(x, z):
    return x[:2] - z


@factor(Pose2, Point2, RangeBias, dim=1, name="test_biased_range")
def biased_range(x, l, b, z):
    return jnp.sqrt(jnp.sum((l - x[:2]) ** 2)) + b[0] - z[0]


T, M = 8, 3
_rng = np.random.default_rng(3)
TRUE_POSES = np.stack([np.arange(T) * 1.0, 0.15 * np.arange(T) ** 2, 0.3 * np.arange(T)], 1)
TRUE_PTS = np.array([[2.0, 4.0], [5.0, -1.0], [7.5, 6.0]])
TRUE_BIAS = 0.3
_odo = np.stack([np.asarray(hz.factors.between(TRUE_POSES[k], TRUE_POSES[k + 1])) for k in range(T - 1)])
ODO = _odo + 0.01 * _rng.normal(size=_odo.shape)
GPS_IDS = np.array([0, 3, 7])
GPS_Z = TRUE_POSES[GPS_IDS, :2] + 0.2 * _rng.normal(size=(3, 2))
RP, RL = np.meshgrid(np.arange(T), np.arange(M), indexing="ij")
RP, RL = RP.ravel(), RL.ravel()
RANGES = (np.linalg.norm(TRUE_PTS[RL] - TRUE_POSES[RP, :2], axis=1) + TRUE_BIAS
          + 0.05 * _rng.normal(size=RP.size))
INIT = Values(jnp.asarray(TRUE_POSES + 0.1 * _rng.normal(size=TRUE_POSES.shape)),
              jnp.asarray(TRUE_PTS + 0.3), {"test_range_bias": jnp.zeros((1, 1))})


def build(gps_z=GPS_Z, sigma_gps=0.2, ranges=RANGES, **kw):
    groups = [hz.between_factors(np.arange(T - 1), np.arange(1, T), ODO, covariance=np.diag([1e-4, 1e-4, 1e-4])),
              gps(GPS_IDS, measurement=gps_z, sigmas=jnp.full((2,), sigma_gps)),
              biased_range(RP, RL, np.zeros(RP.size, int), measurement=ranges, sigmas=[0.05])]
    return make_problem(T, M, groups, variables={RangeBias: 1}, **kw)


def _scipy_optimum(problem, init):
    lay = problem.layout
    x0 = np.asarray(lay.flatten(init))
    res = jax.jit(lambda x: residuals(problem, lay.unflatten(x)))
    jac = jax.jit(jax.jacfwd(lambda x: residuals(problem, lay.unflatten(x))))
    out = least_squares(lambda x: np.asarray(res(x)), x0, jac=lambda x: np.asarray(jac(x)),
                        xtol=1e-15, ftol=1e-15, gtol=1e-15, method="lm")
    return out.x, 2 * out.cost


@pytest.fixture(scope="module")
def problem():
    return build()


@pytest.fixture(scope="module")
def reference(problem):
    return _scipy_optimum(problem, INIT)


def test_gps_problem_reads_no_gauge(problem):
    # the GPS factors are priors: no pose is fixed, no warning
    assert problem.gauge_note == ""
    assert not np.asarray(problem.free_mask() == 0).any()
    assert problem.layout.types == (Pose2, Point2, RangeBias)
    assert problem.num_variables == 3 * T + 2 * M + 1


@pytest.mark.parametrize("ls", ["dense", "chain", "pcg"])
def test_user_factor_matches_scipy(problem, reference, ls):
    lin = {"dense": DenseCholesky(), "chain": ChainSchur(problem), "pcg": BlockJacobiPCG(rtol=1e-12)}[ls]
    sol = solve(problem, INIT, LevenbergMarquardt(linear_solver=lin, rtol=1e-14, atol=0.0))
    x_ref, c_ref = reference
    x = np.asarray(problem.layout.flatten(sol.values))
    assert int(sol.status) == 0
    np.testing.assert_allclose(float(sol.cost), c_ref, rtol=1e-8)
    np.testing.assert_allclose(x, x_ref, rtol=1e-8, atol=1e-8)
    assert abs(float(sol.values.extra["test_range_bias"][0, 0]) - TRUE_BIAS) < 0.1


def test_default_solver_and_logdet_agree(problem, reference):
    sol = solve(problem, INIT)
    np.testing.assert_allclose(float(sol.cost), reference[1], rtol=1e-8)
    lin = jax.jit(hz.linear.linearize)(problem, sol.values)
    H = np.asarray(jax.jit(DenseCholesky().build)(problem, lin).H)
    want = np.linalg.slogdet(H)[1]
    for ls in (DenseCholesky(), ChainSchur(problem), BlockJacobiPCG()):
        got = float(jax.jit(lambda lin: ls.logdet(problem, ls.build(problem, lin)))(lin))
        np.testing.assert_allclose(got, want, rtol=1e-10)


def test_variable_type_retraction():
    class Heading(Vector):
        name, dim = "test_heading", 1

        @staticmethod
        def retract(x, d):
            return jnp.mod(x + d + np.pi, 2 * np.pi) - np.pi

    x = jnp.array([[3.0], [-3.0]])
    np.testing.assert_allclose(np.asarray(Heading.retract(x, jnp.array([[0.3], [-0.3]]))),
                               [[3.3 - 2 * np.pi], [-3.3 + 2 * np.pi]], atol=1e-14)
    np.testing.assert_allclose(np.asarray(Pose2.retract(jnp.array([0.0, 0, 3.1]), jnp.array([1.0, 2, 0.1]))),
                               [1.0, 2.0, 3.2 - 2 * np.pi], atol=1e-14)

    @factor(Heading, dim=1, name="test_heading_prior")
    def heading_prior(h, z):
        return jnp.sin(h - z)

    # two compass readings either side of +-pi: the optimum is at pi, reached through the wrap
    z = np.array([[np.pi - 0.1], [-np.pi + 0.1]])
    p = make_problem(0, 0, [heading_prior(np.array([0, 0]), measurement=z, sigmas=[0.1])], variables={Heading: 1})
    sol = solve(p, Values(jnp.zeros((0, 3)), jnp.zeros((0, 2)), {"test_heading": jnp.array([[3.0]])}))
    h = float(sol.values.extra["test_heading"][0, 0])
    assert abs(abs(h) - np.pi) < 1e-8 and -np.pi <= h <= np.pi


def test_unknown_kind_and_missing_type_are_named():
    with pytest.raises(ValueError, match="unknown factor kind 'gps_nope'"):
        hz.FactorGroup("gps_nope", (jnp.zeros(1, int),), jnp.zeros((1, 2)), jnp.eye(2)[None], jnp.ones(1))
    g = biased_range(np.array([0]), np.array([0]), np.array([0]), measurement=[1.0], sigmas=[0.1])
    with pytest.raises(ValueError, match="test_range_bias"):
        make_problem(1, 1, [g])
    with pytest.raises(ValueError, match="missing 'test_range_bias'"):
        solve(make_problem(1, 1, [g], variables={RangeBias: 1}, fixed_poses=[0]), Values(jnp.zeros((1, 3)), jnp.zeros((1, 2))))


# --- the gauge read from the graph ----------------------------------------------------------

def _ring(n, offset=0, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    poses = np.stack([5 * np.cos(ang), 5 * np.sin(ang), ang + np.pi / 2], 1)
    i = np.arange(n)
    j = (i + 1) % n
    z = np.stack([np.asarray(hz.factors.between(poses[a], poses[b])) for a, b in zip(i, j)])
    return poses, i + offset, j + offset, z + noise * rng.normal(size=z.shape)


def test_gauge_isolated_vertex_and_components():
    pa, ia, ja, za = _ring(6, 0, 0.02, 1)
    pb, ib, jb, zb = _ring(5, 7, 0.02, 2)     # pose 6 is touched by no factor
    g = hz.between_factors(np.concatenate([ia, ib]), np.concatenate([ja, jb]), np.concatenate([za, zb]))
    with pytest.warns(UserWarning) as rec:
        p = make_problem(12, 0, [g])
    msgs = " ".join(str(w.message) for w in rec)
    assert "pose 6" in msgs and "touched by no factor" in msgs
    assert "2 connected component" in msgs and "pose 0 fixed" in msgs and "pose 7 fixed" in msgs
    assert np.flatnonzero(np.asarray(p.fixed_poses)).tolist() == [0, 6, 7]
    init = np.concatenate([pa, [[9.0, 9.0, 0.0]], pb]) + 0.05
    sol = solve(p, Values(jnp.asarray(init), jnp.zeros((0, 2))))
    # each component equals its own solve with its first pose fixed; the lone pose stays put
    for poses, i, j, z, first in ((pa, ia, ja, za, 0), (pb, ib - 7, jb - 7, zb, 7)):
        q = make_problem(len(poses), 0, [hz.between_factors(i, j, z)], fixed_poses=[0])
        s = solve(q, Values(jnp.asarray(poses + 0.05), jnp.zeros((0, 2))))
        np.testing.assert_allclose(np.asarray(sol.values.poses[first:first + len(poses)]),
                                   np.asarray(s.values.poses), atol=1e-9)
    np.testing.assert_allclose(np.asarray(sol.values.poses[6]), [9.05, 9.05, 0.05])


def test_gauge_single_component_warns_once():
    g = hz.between_factors([0, 1], [1, 2], np.array([[1.0, 0, 0.1], [1.0, 0, 0.1]]))
    with pytest.warns(UserWarning, match="holding pose 0 fixed"):
        p = make_problem(3, 0, [g])
    assert np.asarray(p.fixed_poses).tolist() == [True, False, False]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        p2 = make_problem(3, 0, [g, hz.prior_factors([1], np.zeros((1, 3)))])
    assert not np.asarray(p2.fixed_poses).any()


# --- marginals -------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def ring_solution():
    poses, i, j, z = _ring(12, 0, 0.03, 4)
    lm = np.array([[0.0, 0.0], [6.0, 1.0]])
    po = np.array([0, 3, 6, 9, 2])
    pl = np.array([0, 0, 1, 1, 1])
    zo = np.stack([np.asarray(hz.observation.observe_point(poses[a], lm[b])) for a, b in zip(po, pl)])
    p = make_problem(12, 2, [hz.between_factors(i, j, z, covariance=np.diag([0.01, 0.02, 0.003])),
                             hz.point_factors(po, pl, zo, covariance=0.05 * np.eye(2))], fixed_poses=[0])
    sol = solve(p, Values(jnp.asarray(poses), jnp.asarray(lm)))
    return p, sol


def test_marginals_body_and_world_frames(ring_solution):
    p, sol = ring_solution
    lin = jax.jit(hz.linear.linearize)(p, sol.values)
    H = np.asarray(jax.jit(DenseCholesky().build)(p, lin).H)
    C = np.linalg.inv(H)
    ids = np.array([3, 7, 11])
    world, pts = hz.marginal_covariances(p, sol.values, ids, [1])
    body, pts_b = hz.marginal_covariances(p, sol.values, ids, [1], frame="body")
    for k, i in enumerate(ids):
        Cw = C[3 * i:3 * i + 3, 3 * i:3 * i + 3]
        np.testing.assert_allclose(np.asarray(world[k]), Cw, rtol=1e-9, atol=1e-14)
        psi = float(sol.values.poses[i, 2])
        R = np.array([[np.cos(psi), -np.sin(psi), 0], [np.sin(psi), np.cos(psi), 0], [0, 0, 1]])
        np.testing.assert_allclose(np.asarray(body[k]), R.T @ Cw @ R, rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(np.asarray(pts[0]), C[36 + 2:36 + 4, 36 + 2:36 + 4], rtol=1e-9)
    np.testing.assert_allclose(np.asarray(pts_b), np.asarray(pts))
    for ls in (ChainSchur(p), BlockJacobiPCG(rtol=1e-13)):
        got, _ = hz.marginal_covariances(p, sol.values, ids, [], linear_solver=ls, frame="body")
        np.testing.assert_allclose(np.asarray(got), np.asarray(body), rtol=1e-7, atol=1e-12)


def test_marginal_errors(ring_solution):
    p, sol = ring_solution
    with pytest.raises(ValueError, match="pose id 99 out of range"):
        hz.marginal_covariances(p, sol.values, [99])
    with pytest.raises(ValueError, match="pose id -1 out of range"):
        hz.marginal_covariances(p, sol.values, [-1])
    with pytest.raises(ValueError, match="frame"):
        hz.marginal_covariances(p, sol.values, [1], frame="local")
    q = make_problem(12, 2, p.groups, gauge="none")
    with pytest.raises(ValueError, match="singular.*pose 0"):
        hz.marginal_covariances(q, sol.values, [3])


# --- gradients through solve ------------------------------------------------------------------

def _loss(gps_z, sigma):
    sol = solve(build(gps_z, sigma), INIT)
    return jnp.sum(sol.values.poses[:, :2] ** 2) + 10.0 * sol.values.extra["test_range_bias"][0, 0]


def test_grad_through_solve_matches_finite_differences():
    gz = jnp.asarray(GPS_Z)
    g_z, g_s = jax.jit(jax.grad(_loss, argnums=(0, 1)))(gz, jnp.asarray(0.2))
    f = jax.jit(_loss)
    h = 1e-5
    fd_s = (f(gz, 0.2 + h) - f(gz, 0.2 - h)) / (2 * h)
    np.testing.assert_allclose(float(g_s), float(fd_s), rtol=1e-6)
    for a, b in ((0, 0), (2, 1)):
        e = jnp.zeros_like(gz).at[a, b].set(h)
        fd = (f(gz + e, 0.2) - f(gz - e, 0.2)) / (2 * h)
        np.testing.assert_allclose(float(g_z[a, b]), float(fd), rtol=1e-6)


def test_vmap_batch_and_compile_once():
    events = []
    jax.monitoring.register_event_duration_secs_listener(
        lambda name, *a, **k: events.append(name) if name == "/jax/core/compile/backend_compile_duration" else None)
    zs = jnp.asarray(GPS_Z)[None] + 0.05 * jnp.asarray(np.random.default_rng(0).normal(size=(8, 3, 2)))
    costs = jax.jit(jax.vmap(lambda z: solve(build(z), INIT).cost))(zs)
    for k in (0, 5):
        np.testing.assert_allclose(float(costs[k]), float(solve(build(np.asarray(zs[k])), INIT).cost), rtol=1e-9)
    # a second problem of the same structure: no new compile of the solve
    solve(build(GPS_Z + 0.01), INIT)
    n = len(events)
    sol = solve(build(GPS_Z - 0.02), INIT)
    float(sol.cost)
    assert len(events) == n


def test_no_private_imports_across_packages():
    bad = []
    for f in (ROOT / "jaxsam").rglob("*.py"):
        pkg = f.relative_to(ROOT / "jaxsam").parts[0]
        for m in re.finditer(r"from\s+(\.\.+|jaxsam\.)([\w.]*)\s+import\s+\(?([^)\n]*)", f.read_text()):
            target = m.group(2).split(".")[0]
            names = [x.strip().split(" as ")[0] for x in m.group(3).split(",")]
            if m.group(1) == "." or target == pkg:
                continue
            bad += [f"{f.relative_to(ROOT)}: {n}" for n in names if n.startswith("_") and not n.startswith("__")]
    assert not bad, bad


def test_g2o_export_round_trip_and_untagged_kind(ring_solution, problem):
    from jaxsam.io.g2o import parse_g2o, problem_to_g2o
    p, sol = ring_solution
    back = parse_g2o(problem_to_g2o(p, sol.values))
    np.testing.assert_allclose(float(hz.cost(back.problem, back.values)), float(sol.cost), rtol=1e-12)
    assert np.asarray(back.problem.fixed_poses).tolist() == np.asarray(p.fixed_poses).tolist()
    with pytest.raises(ValueError, match="g2o has no vertex type for test_range_bias"):
        problem_to_g2o(problem, INIT)
    q = make_problem(T, 0, [gps(GPS_IDS, measurement=GPS_Z, sigmas=[0.2, 0.2])])
    with pytest.raises(ValueError, match="factor kind 'test_gps' has no g2o tag"):
        problem_to_g2o(q, Values(INIT.poses, jnp.zeros((0, 2))))

"""Cross-check against GTSAM (optional: skipped when gtsam is not installed).

GTSAM's Pose2 factors use ``Logmap(z^-1 x_i^-1 x_j)``, g2o (and jaxsam) ``t2v(z^-1 x_i^-1 x_j)``:
the two costs share their zero set but differ slightly at a noisy optimum. The fair
comparison used here: each cost function is evaluated at *both* optima; each solver must be
at the minimum of its own cost, the two optima must give the same value of either cost to
1e-6 relative, and the optimum poses must agree to 1e-4. Then GTSAM is run on g2o's exact
cost (``to_gtsam(..., se2="g2o")``: t2v ``CustomFactor`` s), where its optimum must equal
jaxsam's to 1e-9 relative in cost and 1e-6 in the poses.
For landmarks (EDGE_SE2_XY) GTSAM gets a ``CustomFactor`` with g2o's exact Cartesian error
``x^-1 l - z`` (GTSAM's BearingRange factor is a different cost).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from _graphs import xy_observations

gtsam = pytest.importorskip("gtsam")

from jaxsam.horizontal import LevenbergMarquardt, Values, solve  # noqa: E402
from jaxsam.io import parse_g2o  # noqa: E402
from jaxsam.io.g2o import from_gtsam, g2o_chi2, gtsam_error_from_g2o, to_gtsam  # noqa: E402

pytestmark = pytest.mark.gtsam


def _graph_text(seed, landmarks):
    """A 16-pose loop with three loop closures (and optionally 4 landmarks), correlated noise."""
    rng = np.random.default_rng(seed)
    n = 16
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    truth = np.stack([4 * np.cos(ang), 4 * np.sin(ang), ang + np.pi / 2], 1)
    marks = np.array([[0.5, 0.3], [-1.0, 1.2], [1.5, -1.4], [3.0, 3.0]])

    def rel(a, b):
        c, s = np.cos(a[2]), np.sin(a[2])
        d = b[:2] - a[:2]
        return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1],
                         np.angle(np.exp(1j * (b[2] - a[2])))])

    def fl(*a):
        return " ".join(repr(float(x)) for x in a)

    # information with correlations, Omega = A A^T: about 0.05 m and 0.01 rad, the noise
    # level of the benchmark files (with 3x the noise the two costs differ by ~2e-5 at the
    # optima: the Logmap / t2v difference grows with the residuals, it is not an error)
    A = np.array([[20.0, 2.0, 1.0], [0.0, 18.0, -2.0], [0.0, 0.0, 100.0]])
    om = A @ A.T
    cov = np.linalg.inv(om)
    up = om[np.triu_indices(3)]
    lines = []
    init = truth + rng.normal(0, [0.3, 0.3, 0.08], truth.shape)
    lines += [f"VERTEX_SE2 {i} {fl(*init[i])}" for i in range(n)]
    if landmarks:
        lines += [f"VERTEX_XY {100 + k} {fl(*m)}" for k, m in
                  enumerate(marks + rng.normal(0, 0.3, marks.shape))]
    edges = [(i, (i + 1) % n) for i in range(n)] + [(0, 8), (4, 12), (2, 10)]
    for i, j in edges:
        z = rel(truth[i], truth[j]) + rng.multivariate_normal(np.zeros(3), cov)
        lines.append(f"EDGE_SE2 {i} {j} {fl(*z)} {fl(*up)}")
    if landmarks:
        for i, k, z in xy_observations(truth[:n], marks, 3, rng):
            lines.append(f"EDGE_SE2_XY {i} {100 + k} {fl(*z)} 100 20 80")
    lines.append("FIX 0")
    return "\n".join(lines) + "\n"


def _gtsam_chi2_numpy(g, values):
    """GTSAM's chi2 from jaxsam's g2o errors, mapped t2v -> Logmap (independent of GTSAM)."""
    total = 0.0
    for grp in g.problem.groups:
        e = np.asarray(grp.errors(values.poses, values.points))
        if grp.kind in ("between", "prior"):
            e = gtsam_error_from_g2o(e)
        r = np.einsum("kij,kj->ki", np.asarray(grp.sqrt_info), e)
        total += float(np.sum(r ** 2))
    return total


def _gtsam_solve(fg, gauge, initial):
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-15)
    params.setAbsoluteErrorTol(1e-15)
    params.setMaxIterations(200)
    full = gtsam.NonlinearFactorGraph()
    full.push_back(fg)
    full.push_back(gauge)
    return gtsam.LevenbergMarquardtOptimizer(full, initial, params).optimize()


@pytest.mark.parametrize("landmarks", [False, True], ids=["pose_graph", "pose_landmark"])
def test_optimum_matches_gtsam(landmarks):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        g = parse_g2o(_graph_text(7, landmarks), name="cross.g2o")
    fg, gauge, initial = to_gtsam(g)

    # GTSAM's cost of the file equals jaxsam's errors mapped to Logmap (same information)
    assert 2 * fg.error(initial) == pytest.approx(_gtsam_chi2_numpy(g, g.values), rel=1e-9)
    result = _gtsam_solve(fg, gauge, initial)
    assert g2o_chi2(g) > 5 * 2 * fg.error(result)  # a real fit from a poor start

    sol = solve(g.problem, g.values, LevenbergMarquardt(max_iters=100))
    assert bool(sol.converged)
    xg = from_gtsam(g, result)
    xj = Values(np.asarray(sol.values.poses), np.asarray(sol.values.points))

    g2o_at_j, g2o_at_g = g2o_chi2(g, xj), g2o_chi2(g, xg)
    gt_at_j, gt_at_g = _gtsam_chi2_numpy(g, xj), _gtsam_chi2_numpy(g, xg)
    # each solver is at the minimum of its own cost ...
    assert g2o_at_j <= g2o_at_g * (1 + 1e-10)
    assert gt_at_g <= gt_at_j * (1 + 1e-10)
    # ... the two optima agree in either cost to 1e-6 relative and in the poses to 1e-4
    assert g2o_at_g == pytest.approx(g2o_at_j, rel=1e-6)
    assert gt_at_j == pytest.approx(gt_at_g, rel=1e-6)
    dp = xj.poses - xg.poses
    dp[:, 2] = np.angle(np.exp(1j * dp[:, 2]))
    assert np.max(np.abs(dp)) < 1e-4
    if landmarks:
        assert np.max(np.abs(xj.points - xg.points)) < 1e-4
    # GTSAM on g2o's exact cost (t2v CustomFactors): the same optimum, to round-off
    fe, gauge_e, init_e = to_gtsam(g, se2="g2o")
    assert 2 * fe.error(init_e) == pytest.approx(g2o_chi2(g), rel=1e-12)
    xe = from_gtsam(g, _gtsam_solve(fe, gauge_e, init_e))
    assert g2o_chi2(g, xe) == pytest.approx(g2o_at_j, rel=1e-9)
    de = xj.poses - xe.poses
    de[:, 2] = np.angle(np.exp(1j * de[:, 2]))
    assert np.max(np.abs(de)) < 1e-6
    # the fixed vertex stayed put in both
    np.testing.assert_allclose(xg.poses[0], np.asarray(g.values.poses[0]), atol=1e-9)
    np.testing.assert_allclose(xj.poses[0], np.asarray(g.values.poses[0]), rtol=0, atol=1e-12)

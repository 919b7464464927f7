"""g2o I/O: the file cost equals g2o's chi2, exact round trips, and errors that name file and line."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np
import pytest

from jaxsam.horizontal import Values
from jaxsam.io import G2oError, format_g2o, g2o_chi2, parse_g2o, read_g2o, write_g2o


def data_dir() -> Path:
    env = os.environ.get("JAXSAM_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"


# A small pose-landmark graph written by hand: ids of poses and points interleave in one
# id space, a loop closure, a prior, a comment and two unknown record types.
TINY = """\
# hand-written test graph
VERTEX_SE2 10 0.0 0.0 0.0
VERTEX_XY 11 2.1 1.3
VERTEX_SE2 12 1.05 0.02 0.31
PARAMS_SE2OFFSET 0 0 0 0
VERTEX_SE2 13 1.9 0.7 1.62
VERTEX_XY 14 0.4 1.9
EDGE_SE2 10 12 1.0 0.0 0.3 50.0 2.0 1.0 40.0 -3.0 200.0
EDGE_SE2 12 13 0.8 0.3 1.2 30.0 0.0 0.0 30.0 0.0 100.0
EDGE_SE2 13 10 -0.6 1.9 -1.6 10.0 1.0 0.5 12.0 0.2 80.0
EDGE_SE2_XY 10 11 2.0 1.2 4.0 0.5 3.0
EDGE_SE2_XY 12 11 1.4 0.9 5.0 -1.0 6.0
EDGE_SE2_XY 13 14 -1.2 1.1 2.0 0.0 2.0
EDGE_SE2_XY 10 14 0.5 2.0 1.0 0.1 1.5
EDGE_PRIOR_SE2 10 0.01 -0.02 0.005 100.0 0.0 0.0 100.0 0.0 400.0
FOO 1 2 3
FOO 4
"""


# --- an independent NumPy reference of g2o's chi2 (homogeneous 3x3 matrices) ----------

def _T(x, y, th):
    c, s = np.cos(th), np.sin(th)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def _t2v(T):
    return np.array([T[0, 2], T[1, 2], np.arctan2(T[1, 0], T[0, 0])])


def _info(vals, d):
    om = np.zeros((d, d))
    om[np.triu_indices(d)] = vals
    return om + np.triu(om, 1).T


def reference_chi2(text, poses=None, points=None):
    """g2o's chi2 of ``text`` at vertex values ``poses``/``points`` (dicts id -> array)."""
    vp, vl, edges = {}, {}, []
    for line in text.splitlines():
        t = line.split()
        if not t:
            continue
        if t[0] == "VERTEX_SE2":
            vp[int(t[1])] = np.array(t[2:5], float)
        elif t[0] == "VERTEX_XY":
            vl[int(t[1])] = np.array(t[2:4], float)
        elif t[0].startswith("EDGE"):
            edges.append(t)
    vp.update(poses or {})
    vl.update(points or {})
    chi2 = 0.0
    for t in edges:
        if t[0] == "EDGE_SE2":
            i, j = int(t[1]), int(t[2])
            z, om = np.array(t[3:6], float), _info(np.array(t[6:12], float), 3)
            e = _t2v(np.linalg.inv(_T(*z)) @ np.linalg.inv(_T(*vp[i])) @ _T(*vp[j]))
        elif t[0] == "EDGE_SE2_XY":
            i, j = int(t[1]), int(t[2])
            z, om = np.array(t[3:5], float), _info(np.array(t[5:8], float), 2)
            e = (np.linalg.inv(_T(*vp[i])) @ np.r_[vl[j], 1.0])[:2] - z
        else:  # EDGE_PRIOR_SE2
            i = int(t[1])
            z, om = np.array(t[2:5], float), _info(np.array(t[5:11], float), 3)
            e = _t2v(np.linalg.inv(_T(*z)) @ _T(*vp[i]))
        chi2 += e @ om @ e
    return chi2


def _parse(text, name="tiny.g2o", **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return parse_g2o(text, name=name, **kw)


@pytest.fixture(scope="module")
def tiny():
    return _parse(TINY)


def test_tiny_structure_and_id_maps(tiny):
    assert tiny.pose_ids.tolist() == [10, 12, 13]
    assert tiny.point_ids.tolist() == [11, 14]
    assert [(g.kind, g.size) for g in tiny.problem.groups] == [("between", 3), ("point", 4), ("prior", 1)]
    assert tiny.pose_index(13) == 2 and tiny.point_index(14) == 1
    np.testing.assert_array_equal(np.asarray(tiny.problem.groups[1].indices[0]), [0, 1, 2, 0])
    np.testing.assert_array_equal(np.asarray(tiny.problem.groups[1].indices[1]), [0, 0, 1, 1])
    np.testing.assert_array_equal(tiny.values.points, [[2.1, 1.3], [0.4, 1.9]])
    assert tiny.unknown == {"FOO": 2, "PARAMS_SE2OFFSET": 1}
    # a prior fixes the gauge: nothing held fixed
    assert not np.any(tiny.problem.fixed_poses) and tiny.problem.gauge_note == ""


def test_information_is_upper_triangular_row_major(tiny):
    W = np.asarray(tiny.problem.groups[0].sqrt_info[0])
    np.testing.assert_allclose(W.T @ W, [[50, 2, 1], [2, 40, -3], [1, -3, 200]], rtol=1e-13)
    assert np.allclose(np.tril(W, -1), 0)
    Wl = np.asarray(tiny.problem.groups[1].sqrt_info[1])
    np.testing.assert_allclose(Wl.T @ Wl, [[5, -1], [-1, 6]], rtol=1e-13)


def test_file_cost_equals_hand_computed_chi2(tiny):
    ref = reference_chi2(TINY)
    assert ref > 1.0  # the initial values do not fit: a real test of every error term
    assert g2o_chi2(tiny) == pytest.approx(ref, rel=1e-12)
    # and at other values (angles beyond pi test the wrapping of t2v)
    rng = np.random.default_rng(3)
    poses = np.asarray(tiny.values.poses) + rng.normal(0, 0.5, (3, 3))
    poses[2, 2] += 3.0
    points = np.asarray(tiny.values.points) + rng.normal(0, 0.5, (2, 2))
    ref2 = reference_chi2(TINY, dict(zip([10, 12, 13], poses)), dict(zip([11, 14], points)))
    assert g2o_chi2(tiny, Values(poses, points)) == pytest.approx(ref2, rel=1e-12)


def test_round_trip_is_exact(tmp_path, tiny):
    rng = np.random.default_rng(0)
    new = Values(np.asarray(tiny.values.poses) + rng.normal(0, 1e-3, (3, 3)),
                 np.asarray(tiny.values.points) + rng.normal(0, 1e-3, (2, 2)))
    p1 = tmp_path / "a.g2o"
    write_g2o(p1, tiny, new)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        g1 = read_g2o(p1)
    np.testing.assert_array_equal(g1.pose_ids, tiny.pose_ids)
    np.testing.assert_array_equal(g1.point_ids, tiny.point_ids)
    np.testing.assert_array_equal(g1.values.poses, new.poses)  # bit-exact floats
    np.testing.assert_array_equal(g1.values.points, new.points)
    for ga, gb in zip(g1.problem.groups, tiny.problem.groups):
        assert ga.kind == gb.kind
        np.testing.assert_array_equal(ga.measurement, gb.measurement)
        np.testing.assert_array_equal(ga.sqrt_info, gb.sqrt_info)
        for ia, ib in zip(ga.indices, gb.indices):
            np.testing.assert_array_equal(ia, ib)
    # every non-vertex line verbatim, in place; vertex lines keep their ids
    lines = p1.read_text().splitlines()
    orig = TINY.splitlines()
    assert len(lines) == len(orig)
    for a, b in zip(lines, orig):
        if b.startswith("VERTEX"):
            assert a.split()[:2] == b.split()[:2]
        else:
            assert a == b
    assert g1.unknown == tiny.unknown
    # write the read file again: identical text
    p2 = tmp_path / "b.g2o"
    write_g2o(p2, g1, g1.values)
    assert p2.read_text() == p1.read_text()
    assert sorted(os.listdir(tmp_path)) == ["a.g2o", "b.g2o"]  # no temp files left


def test_unknown_records_counted_in_one_warning():
    with pytest.warns(UserWarning) as rec:
        parse_g2o(TINY, name="tiny.g2o")
    msgs = [str(w.message) for w in rec if "unknown" in str(w.message)]
    assert len(msgs) == 1
    assert "tiny.g2o" in msgs[0] and "skipped 3 records" in msgs[0]
    assert "FOO: 2" in msgs[0] and "PARAMS_SE2OFFSET: 1" in msgs[0]


def test_gauge_and_fix():
    text = "VERTEX_SE2 5 0 0 0\nVERTEX_SE2 7 1 0 0\nVERTEX_XY 9 1 1\n" \
           "EDGE_SE2 5 7 1 0 0 1 0 0 1 0 1\nEDGE_SE2_XY 7 9 0 1 1 0 1\n"
    with pytest.warns(UserWarning, match=r"g\.g2o.*holding pose 0 fixed.*g2o id 5"):
        g = parse_g2o(text, name="g.g2o")
    assert np.asarray(g.problem.fixed_poses).tolist() == [True, False]
    g = _parse(text + "FIX 7 9\n")
    assert np.asarray(g.problem.fixed_poses).tolist() == [False, True]
    assert np.asarray(g.problem.fixed_points).tolist() == [True]
    assert g.problem.gauge_note == ""


def test_edge_only_file_initialised_along_odometry(tmp_path):
    text = "EDGE_SE2 0 1 1 0 0.5 1 0 0 1 0 1\nEDGE_SE2 2 1 0.3 0.2 -0.4 1 0 0 1 0 1\n"
    with pytest.raises(G2oError, match=r"e\.g2o:1: the file has edges but no VERTEX lines.*"
                                       r"--init odometry or --init spanning-tree"):
        _parse(text, name="e.g2o")
    with pytest.raises(G2oError, match=r"e\.g2o:2: EDGE_SE2 refers to unknown vertex id 0"):
        _parse("VERTEX_SE2 1 0 0 0\n" + text, name="e.g2o")
    g = _parse(text, name="e.g2o", missing_vertices="odometry")
    assert g.pose_ids.tolist() == [0, 1, 2]
    x1 = _t2v(_T(0, 0, 0) @ _T(1, 0, 0.5))
    x2 = _t2v(_T(*x1) @ np.linalg.inv(_T(0.3, 0.2, -0.4)))  # edge 2 -> 1 walked backwards
    np.testing.assert_allclose(np.asarray(g.values.poses), [[0, 0, 0], x1, x2], atol=1e-12)
    p = tmp_path / "e.g2o"
    write_g2o(p, g)
    lines = p.read_text().splitlines()
    assert [ln.split()[:2] for ln in lines[:3]] == [["VERTEX_SE2", "0"], ["VERTEX_SE2", "1"],
                                                   ["VERTEX_SE2", "2"]]
    assert lines[3:] == text.splitlines()
    g2 = _parse(p.read_text())
    np.testing.assert_array_equal(g2.values.poses, g.values.poses)


GOOD = "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nVERTEX_XY 2 1 1\n"
EDGE = "EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\n"


@pytest.mark.parametrize("text, line, what", [
    (GOOD + "EDGE_SE2 0 1 1 0 0 1 0 0 1 0\n", 4, "too few fields"),
    (GOOD + "EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1 7\n", 4, "too many fields"),
    ("VERTEX_SE2 0 0 0\n", 1, "too few fields"),
    (GOOD + "EDGE_SE2 0 1 1 0 zero 1 0 0 1 0 1\n", 4, "'zero') is not a number"),
    (GOOD + "EDGE_SE2 0 1.5 1 0 0 1 0 0 1 0 1\n", 4, "vertex id '1.5' is not an integer"),
    (GOOD + EDGE + "EDGE_SE2 1 7 1 0 0 1 0 0 1 0 1\n", 5, "unknown vertex id 7"),
    (GOOD + EDGE + "EDGE_SE2_XY 1 9 1 0 1 0 1\n", 5, "unknown vertex id 9"),
    (GOOD + EDGE + "EDGE_SE2_XY 1 0 1 0 1 0 1\n", 5, "is a VERTEX_SE2, expected a VERTEX_XY"),
    (GOOD + EDGE + "EDGE_SE2 0 2 1 0 0 1 0 0 1 0 1\n", 5, "is a VERTEX_XY, expected a VERTEX_SE2"),
    (GOOD + "VERTEX_XY 1 3 3\n" + EDGE, 4, "duplicate vertex id 1 (first defined on line 2)"),
    (GOOD + "VERTEX_SE2 1 nan 0 0\n", 4, "NaN or infinite"),
    (GOOD + "EDGE_SE2 0 1 1 0 inf 1 0 0 1 0 1\n", 4, "NaN or infinite"),
    (GOOD + EDGE + "EDGE_SE2 0 1 1 0 0 1 2 0 1 0 1\n", 5, "not positive definite"),
    (GOOD + EDGE + "EDGE_SE2_XY 1 2 1 0 0 0 1\n", 5, "not positive definite"),
    (GOOD + EDGE + "EDGE_PRIOR_SE2 0 0 0 0 1 0 0 1 0 -1\n", 5, "not positive definite"),
    (GOOD + EDGE + "FIX 8\n", 5, "FIX refers to unknown vertex id 8"),
    (GOOD + EDGE + "FIX\n", 5, "FIX: too few fields"),
])
def test_malformed_lines_name_file_line_and_problem(text, line, what):
    with pytest.raises(G2oError) as ei:
        _parse(text, name="bad.g2o")
    msg = str(ei.value)
    assert msg.startswith(f"bad.g2o:{line}: "), msg
    assert what in msg, msg


def test_read_names_the_path(tmp_path):
    p = tmp_path / "broken.g2o"
    p.write_text(GOOD + "EDGE_SE2 0 1 1 0\n")
    with pytest.raises(G2oError, match=rf"{p}:4: EDGE_SE2: too few fields"):
        read_g2o(p)


def test_format_rejects_wrong_shapes(tiny):
    with pytest.raises(ValueError, match="3 poses and 2 points"):
        format_g2o(tiny, Values(np.zeros((2, 3)), np.zeros((2, 2))))


# --- the real pose-landmark graph of the shared folder ---------------------------------

def _residual_ref(g):
    """NumPy residual of a read graph (independent of jaxsam's factor code) for SciPy."""
    groups = {gr.kind: gr for gr in g.problem.groups}
    bi, bj = (np.asarray(a) for a in groups["between"].indices)
    bz, bW = np.asarray(groups["between"].measurement), np.asarray(groups["between"].sqrt_info)
    pi, pl = (np.asarray(a) for a in groups["point"].indices)
    pz, pW = np.asarray(groups["point"].measurement), np.asarray(groups["point"].sqrt_info)
    N = g.num_poses
    fixed = np.asarray(g.problem.fixed_poses)
    x0 = np.concatenate([np.asarray(g.values.poses).ravel(), np.asarray(g.values.points).ravel()])
    free = np.concatenate([np.repeat(~fixed, 3), np.ones(2 * g.num_points, bool)])

    def unpack(xf):
        x = x0.copy()
        x[free] = xf
        return x[:3 * N].reshape(N, 3), x[3 * N:].reshape(-1, 2)

    def fun(xf):
        P, L = unpack(xf)
        ci, si = np.cos(P[bi, 2]), np.sin(P[bi, 2])
        dx, dy = P[bj, 0] - P[bi, 0], P[bj, 1] - P[bi, 1]
        rel = np.stack([ci * dx + si * dy, -si * dx + ci * dy, P[bj, 2] - P[bi, 2]], 1)
        cz, sz = np.cos(bz[:, 2]), np.sin(bz[:, 2])
        ex, ey = rel[:, 0] - bz[:, 0], rel[:, 1] - bz[:, 1]
        e = np.stack([cz * ex + sz * ey, -sz * ex + cz * ey,
                      np.angle(np.exp(1j * (rel[:, 2] - bz[:, 2])))], 1)
        c, s = np.cos(P[pi, 2]), np.sin(P[pi, 2])
        lx, ly = L[pl, 0] - P[pi, 0], L[pl, 1] - P[pi, 1]
        el = np.stack([c * lx + s * ly, -s * lx + c * ly], 1) - pz
        return np.concatenate([np.einsum("kij,kj->ki", bW, e).ravel(),
                               np.einsum("kij,kj->ki", pW, el).ravel()])

    return fun, x0[free], unpack


def test_shared_pose_landmark_graph_solves_to_scipy_optimum():
    path = data_dir() / "g2o" / "simulation-pose-landmark.g2o"
    if not path.exists():
        pytest.skip(f"shared data not found at {path} (set JAXSAM_DATA)")
    scipy_opt = pytest.importorskip("scipy.optimize")
    from jaxsam.horizontal import LevenbergMarquardt, solve

    with pytest.warns(UserWarning, match="holding pose 0 fixed"):
        g = read_g2o(path)
    assert (g.num_poses, g.num_points) == (41, 36)
    fun, xf0, unpack = _residual_ref(g)
    assert g2o_chi2(g) == pytest.approx(float(fun(xf0) @ fun(xf0)), rel=1e-12)
    assert g2o_chi2(g) == pytest.approx(reference_chi2(path.read_text()), rel=1e-12)
    sol = solve(g.problem, g.values, LevenbergMarquardt(max_iters=50))
    assert bool(sol.converged)
    ref = scipy_opt.least_squares(fun, xf0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    ref_cost = float(ref.fun @ ref.fun)
    assert float(sol.cost) == pytest.approx(ref_cost, rel=1e-6)
    P, L = unpack(ref.x)
    dp = np.asarray(sol.values.poses) - P
    dp[:, 2] = np.angle(np.exp(1j * dp[:, 2]))
    assert np.max(np.abs(dp)) < 1e-5 and np.max(np.abs(np.asarray(sol.values.points) - L)) < 1e-5

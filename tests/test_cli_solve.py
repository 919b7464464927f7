"""``jaxsam solve``: one file, a vmapped batch, and the errors of a bad batch."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from _graphs import xy_observations

from jaxsam.cli import main
from jaxsam.io import g2o_chi2, read_g2o

KEYS = {"initial_chi2", "final_chi2", "iterations", "converged", "compile_s", "solve_s"}


def _graph_text(seed: int, drop_last_edge: bool = False) -> str:
    """A ring of 8 poses with 3 landmarks: same graph for every seed, other noise."""
    rng = np.random.default_rng(seed)
    n = 8
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    truth = np.stack([3 * np.cos(ang), 3 * np.sin(ang), ang + np.pi / 2], 1)
    marks = np.array([[0.5, 0.3], [-1.0, 1.2], [1.5, -1.4]])

    def rel(a, b):
        c, s = np.cos(a[2]), np.sin(a[2])
        d = b[:2] - a[:2]
        return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1],
                         np.angle(np.exp(1j * (b[2] - a[2])))])

    lines = []
    init = truth + rng.normal(0, [0.2, 0.2, 0.05], truth.shape)
    for i in range(n):
        lines.append(f"VERTEX_SE2 {i} {float(init[i, 0])!r} {float(init[i, 1])!r} {float(init[i, 2])!r}")
    for k, m in enumerate(marks + rng.normal(0, 0.2, marks.shape)):
        lines.append(f"VERTEX_XY {100 + k} {float(m[0])!r} {float(m[1])!r}")
    edges = [(i, (i + 1) % n) for i in range(n)] + [(0, 4), (2, 6)]
    if drop_last_edge:
        edges = edges[:-1]
    for i, j in edges:
        z = rel(truth[i], truth[j]) + rng.normal(0, [0.05, 0.05, 0.01])
        lines.append(f"EDGE_SE2 {i} {j} {float(z[0])!r} {float(z[1])!r} {float(z[2])!r} 400 0 0 400 0 10000")
    for i, k, z in xy_observations(truth[:n], marks, 2, rng):
        lines.append(f"EDGE_SE2_XY {i} {100 + k} {float(z[0])!r} {float(z[1])!r} 100 0 100")
    return "\n".join(lines) + "\n"


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("g2o")
    paths = {}
    for name, seed, drop in (("a", 1, False), ("b", 2, False), ("c", 3, True)):
        p = d / f"{name}.g2o"
        p.write_text(_graph_text(seed, drop))
        paths[name] = p
    return paths


def _read(p):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return read_g2o(p)


@pytest.fixture(scope="module")
def reference(files):
    """Independent optima of a and b: SciPy on a NumPy residual of each file (no jaxsam solve)."""
    opt = pytest.importorskip("scipy.optimize")
    from test_g2o import _residual_ref

    out = {}
    for k in ("a", "b"):
        g = _read(files[k])
        fun, x0, unpack = _residual_ref(g)
        r = opt.least_squares(fun, x0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
        out[k] = (g, float(r.fun @ r.fun), unpack(r.x))
    return out


def test_solve_one_file(files, reference, tmp_path, capsys):
    out, rep = tmp_path / "out.g2o", tmp_path / "rep.json"
    assert main(["solve", str(files["a"]), "-o", str(out), "--json", str(rep)]) == 0
    printed = json.loads(capsys.readouterr().out)
    env = json.loads(rep.read_text())
    report = env["metrics"]
    assert printed == report
    assert env["command"] == "solve" and env["args"]["json"] == str(rep)
    assert KEYS <= set(report)
    assert report["converged"] is True and report["iterations"] >= 1
    # a compiled solve of 8 poses and 3 points runs in milliseconds; its compile takes seconds
    assert env["timings"]["compile_s"] == report["compile_s"] and env["timings"]["run_s"] == report["solve_s"]
    assert env["timings"]["run_s"] < 0.5 * env["timings"]["compile_s"]
    g, ref_cost, (ref_poses, ref_points) = reference["a"]
    assert report["initial_chi2"] == pytest.approx(g2o_chi2(g), rel=1e-12)
    assert report["final_chi2"] < 0.5 * report["initial_chi2"]
    assert report["final_chi2"] == pytest.approx(ref_cost, rel=1e-8)
    # the written file holds the optimum: its cost is the reported final chi2
    g_out = _read(out)
    np.testing.assert_array_equal(g_out.pose_ids, g.pose_ids)
    assert g2o_chi2(g_out) == pytest.approx(report["final_chi2"], rel=1e-9)
    np.testing.assert_allclose(np.asarray(g_out.values.points), ref_points, atol=1e-6)
    np.testing.assert_allclose(np.asarray(g_out.values.poses)[:, :2], ref_poses[:, :2], atol=1e-6)
    SINGLE["a"] = report
    # edges are copied verbatim
    edges = [ln for ln in out.read_text().splitlines() if ln.startswith("EDGE")]
    assert edges == [ln for ln in files["a"].read_text().splitlines() if ln.startswith("EDGE")]


SINGLE: dict = {}


def test_solve_batch_matches_single_and_reference(files, reference, tmp_path, capsys):
    rep, od = tmp_path / "batch.json", tmp_path / "opt"
    argv = ["solve", "--batch", str(files["a"]), str(files["b"]), "--out-dir", str(od),
            "--json", str(rep)]
    assert main(argv) == 0
    capsys.readouterr()
    report = json.loads(rep.read_text())["metrics"]
    assert report["batch_size"] == 2 and report["solve_s"] > 0 and report["compile_s"] > 0
    assert [r["file"] for r in report["files"]] == [str(files["a"]), str(files["b"])]
    for r, k in zip(report["files"], ("a", "b")):
        assert {"initial_chi2", "final_chi2", "iterations", "converged"} <= set(r)
        g, ref_cost, _ = reference[k]
        assert r["converged"] is True
        assert r["initial_chi2"] == pytest.approx(g2o_chi2(g), rel=1e-12)
        assert r["final_chi2"] < r["initial_chi2"]
        assert r["final_chi2"] == pytest.approx(ref_cost, rel=1e-8)
        assert g2o_chi2(_read(od / f"{k}.g2o")) == pytest.approx(r["final_chi2"], rel=1e-9)
    if "a" in SINGLE:  # the vmapped solve of a equals the single-file solve of a
        assert report["files"][0]["final_chi2"] == pytest.approx(SINGLE["a"]["final_chi2"], rel=1e-10)
        assert report["files"][0]["iterations"] == SINGLE["a"]["iterations"]
    assert reference["a"][1] != pytest.approx(reference["b"][1], rel=1e-3)  # really two problems


def test_batch_of_differing_structure_is_a_clear_error(files, capsys):
    rc = main(["solve", "--batch", str(files["a"]), str(files["c"])])
    err = capsys.readouterr().err
    assert rc == 2
    assert "one structure" in err and str(files["a"]) in err and str(files["c"]) in err
    assert "('between', 10)" in err and "('between', 9)" in err


def test_solve_errors_are_reported(files, tmp_path, capsys):
    bad = tmp_path / "bad.g2o"
    bad.write_text("VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 3 1 0 0 1 0 0 1 0 1\n")
    assert main(["solve", str(bad), "-o", str(tmp_path / "x.g2o")]) == 2
    err = capsys.readouterr().err
    assert f"{bad}:2: EDGE_SE2 refers to unknown vertex id 3" in err
    assert not (tmp_path / "x.g2o").exists()
    assert main(["solve"]) == 2
    assert "no input file" in capsys.readouterr().err


def test_help_mentions_batch_outputs(capsys):
    with pytest.raises(SystemExit) as ei:
        main(["solve", "--help"])
    assert ei.value.code == 0
    out = capsys.readouterr().out
    for word in ("--batch", "--out-dir", "--method", "--max-iters", "--json", "chi2"):
        assert word in out


def test_make_solver_choices(files):
    from jaxsam.horizontal import ChainSchur, DenseCholesky, GaussNewton, LevenbergMarquardt, SparseCholesky
    from jaxsam.horizontal.auto import make_solver

    g = _read(files["a"])
    s = make_solver("gn", 7, "auto", g.problem)
    assert isinstance(s, GaussNewton) and s.max_iters == 7
    assert isinstance(s.linear_solver, DenseCholesky)  # small problem: dense
    assert isinstance(make_solver("lm", 5, "dense", g.problem), LevenbergMarquardt)
    assert isinstance(make_solver("lm", 5, "chain", g.problem).linear_solver, ChainSchur)
    assert isinstance(make_solver("lm", 5, "sparse", g.problem).linear_solver, SparseCholesky)
    with pytest.raises(ValueError, match="needs the problem"):
        make_solver("lm", 5, "sparse")
    with pytest.raises(ValueError, match="unknown method"):
        make_solver("cg", 5, "dense", g.problem)
    with pytest.raises(ValueError, match="max-iters"):
        make_solver("lm", 0, "dense", g.problem)


def test_empty_file_is_an_error(tmp_path, capsys):
    p = tmp_path / "empty.g2o"
    p.write_text("# nothing here\n")
    assert main(["solve", str(p)]) == 2
    assert "nothing to solve" in capsys.readouterr().err


def test_batch_with_chain_solver_and_gauss_newton(files, reference, tmp_path, capsys):
    rep = tmp_path / "chain.json"
    assert main(["solve", "--batch", str(files["a"]), str(files["b"]), "--method", "gn",
                 "--linear-solver", "chain", "--json", str(rep)]) == 0
    capsys.readouterr()
    report = json.loads(rep.read_text())["metrics"]
    assert report["linear_solver"] == "ChainSchur"
    for r, k in zip(report["files"], ("a", "b")):
        assert r["converged"] is True
        assert r["final_chi2"] == pytest.approx(reference[k][1], rel=1e-8)

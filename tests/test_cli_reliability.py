"""Issue 16 through the CLI: one-line errors with exit code 2 before any work, exit codes 3/4
for failed and unconverged solves with nothing written, --init for edge-only files, chunked
solves, SIGINT."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from jaxsam.cli import main
from jaxsam.io import parse_g2o, read_g2o

DATA = Path(os.environ.get("JAXSAM_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
ROOT = Path(__file__).resolve().parents[1]


def _ring(n=6, with_vertices=True, seed=0) -> str:
    rng = np.random.default_rng(seed)
    z = [(1.0, 0.1 * rng.normal(), 2 * np.pi / n + 0.05 * rng.normal()) for _ in range(n)]
    lines = [f"VERTEX_SE2 {i} {i * 0.5} 0.1 0.0" for i in range(n)] if with_vertices else []
    lines += [f"EDGE_SE2 {i} {(i + 1) % n} {a!r} {b!r} {c!r} 100 0 0 100 0 400" for i, (a, b, c) in enumerate(z)]
    return "\n".join(lines) + "\n"


@pytest.fixture()
def ring(tmp_path):
    p = tmp_path / "ring.g2o"
    p.write_text(_ring())
    return p


def _one_line_error(capsys, rc, expect_rc=2, *words):
    err = capsys.readouterr().err
    assert rc == expect_rc, err
    assert "Traceback" not in err
    line = [ln for ln in err.splitlines() if "error:" in ln]
    assert len(line) == 1, err
    for w in words:
        assert w in line[0], line[0]
    return line[0]


def test_unwritable_outputs_fail_before_the_solve(ring, tmp_path, capsys):
    out = tmp_path / "out.g2o"
    rc = main(["solve", str(ring), "-o", "/nonexistent/x.g2o"])
    msg = _one_line_error(capsys, rc, 2, "/nonexistent/x.g2o", "does not exist")
    assert ".tmp" not in msg
    rc = main(["solve", str(ring), "-o", str(out), "--json", "/nonexistent/r.json"])
    _one_line_error(capsys, rc, 2, "/nonexistent/r.json")
    assert not out.exists()  # nothing written: checked before the solve
    rc = main(["solve", str(ring), "-o", str(tmp_path)])
    _one_line_error(capsys, rc, 2, "folder")


@pytest.mark.parametrize("argv,words", [
    (["tune", "--runs", "0", "--out", "t"], ["--runs", ">= 1"]),
    (["demo", "--steps", "0"], ["--steps", ">= 1"]),
    (["association", "--trials", "0"], ["--trials", ">= 1"]),
    (["association", "--rates", "1.5"], ["--rates"]),
    (["mrclam", "/nonexistent/folder"], ["/nonexistent/folder"]),
    (["mrclam", "--rate", "nan"], ["--rate", "finite"]),
    (["consistency", "--runs", "-3"], ["--runs"]),
])
def test_bad_arguments_are_one_line_errors(argv, words, capsys):
    _one_line_error(capsys, main(argv), 2, *words)


def test_out_existing_file_and_huge_vertex_id(tmp_path, capsys, monkeypatch):
    f = tmp_path / "file"
    f.write_text("")
    _one_line_error(capsys, main(["demo", "--out", str(f)]), 2, "not a folder")
    g = tmp_path / "big.g2o"
    g.write_text("VERTEX_SE2 123456789012345678901 0 0 0\n")
    _one_line_error(capsys, main(["solve", str(g)]), 2, f"{g}:1:", "out of range")
    with pytest.raises(Exception):  # --debug: the traceback instead
        main(["solve", str(g), "--debug"])


def test_isolated_vertex_gives_the_clean_answer(tmp_path, capsys):
    """The issue's reproduction: an isolated vertex no longer takes the gauge of the graph
    (each component gets its own), so the solve equals the clean file's."""
    src = DATA / "g2o" / "simulation-pose-landmark.g2o"
    if not src.exists():
        pytest.skip(f"{src} not found (set JAXSAM_DATA)")
    u = tmp_path / "u.g2o"
    text = src.read_text()
    ids = [int(l.split()[1]) for l in text.splitlines() if l.startswith("VERTEX")]
    u.write_text(f"VERTEX_SE2 {max(ids) + 1} 0 0 0\n" + text)
    out, rep, ref = tmp_path / "out.g2o", tmp_path / "r.json", tmp_path / "ref.json"
    assert main(["solve", str(u), "--method", "gn", "-o", str(out), "--json", str(rep)]) == 0
    err = capsys.readouterr().err
    assert "in no edge and are held fixed" in err
    assert main(["solve", str(src), "--method", "gn", "--json", str(ref)]) == 0
    capsys.readouterr()
    a, b = json.loads(rep.read_text())["metrics"], json.loads(ref.read_text())["metrics"]
    assert a["final_chi2"] == pytest.approx(b["final_chi2"], rel=1e-10)


def test_failed_solve_exits_3_and_writes_nothing(tmp_path, capsys):
    """A solve whose cost is not finite fails: exit 3, -o not written (unless asked)."""
    u = tmp_path / "u.g2o"
    u.write_text("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 0 0 0\nFIX 0\n"
                 "EDGE_SE2 0 1 5 0 0 1e308 0 0 1e308 0 1e308\n")
    out, rep = tmp_path / "out.g2o", tmp_path / "r.json"
    rc = main(["solve", str(u), "--method", "gn", "-o", str(out), "--json", str(rep)])
    err = capsys.readouterr().err
    assert rc == 3 and "the solve failed" in err and "not written" in err
    assert not out.exists()
    assert json.loads(rep.read_text())["metrics"]["status"] == "failed"
    rc = main(["solve", str(u), "--method", "gn", "-o", str(out), "--write-unconverged"])
    capsys.readouterr()
    assert rc == 3 and out.exists()


def test_unconverged_exits_4_and_chunks_match_one_call(ring, tmp_path, capsys):
    out = tmp_path / "o.g2o"
    assert main(["solve", str(ring), "--method", "gn", "--max-iters", "1", "-o", str(out)]) == 4
    assert "not converged" in capsys.readouterr().err and not out.exists()
    reps = []
    for chunk in ("1", "100"):
        assert main(["solve", str(ring), "--method", "gn", "--chunk-iters", chunk, "-o", str(out)]) == 0
        reps.append(json.loads(capsys.readouterr().out))
        reps[-1]["poses"] = np.asarray(read_g2o(out).values.poses)
    a, b = reps
    assert a["iterations"] == b["iterations"] >= 3  # Gauss-Newton: the same iterates
    assert a["final_chi2"] == pytest.approx(b["final_chi2"], rel=1e-12)
    np.testing.assert_allclose(a["poses"], b["poses"], atol=1e-12)


def _compose(a, b):
    c, s = np.cos(a[2]), np.sin(a[2])
    t = np.arctan2(np.sin(a[2] + b[2]), np.cos(a[2] + b[2]))
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], t])


def _inv(a):
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.array([-c * a[0] - s * a[1], s * a[0] - c * a[1], -a[2]])


def test_init_odometry_and_spanning_tree_against_hand_composition(tmp_path, capsys):
    """Edge-only file 0-1-2-3 with edge (2, 1) reversed and a closure 3 -> 0, plus 0 -> 4."""
    z = {(0, 1): (1.0, 0.2, 0.3), (2, 1): (-0.8, 0.1, -0.4), (2, 3): (0.9, -0.3, 0.5),
         (3, 0): (0.2, 1.1, 1.0), (0, 4): (0.0, -2.0, -1.2), (3, 4): (5.0, 5.0, 0.0)}
    text = "".join(f"EDGE_SE2 {i} {j} {a} {b} {c} 10 0 0 10 0 10\n" for (i, j), (a, b, c) in z.items())
    p = tmp_path / "edges.g2o"
    p.write_text(text)
    rc = main(["solve", str(p)])
    _one_line_error(capsys, rc, 2, "no VERTEX lines", "--init odometry", "--init spanning-tree")
    Z = {k: np.array(v) for k, v in z.items()}
    x = [np.zeros(3)]
    x.append(_compose(x[0], Z[(0, 1)]))
    x.append(_compose(x[1], _inv(Z[(2, 1)])))
    x.append(_compose(x[2], Z[(2, 3)]))
    x.append(_compose(x[3], Z[(3, 4)]))  # odometry: the edge 3 -> 4, not 0 -> 4
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        g = parse_g2o(text, init="odometry")
        np.testing.assert_allclose(np.asarray(g.values.poses), np.stack(x), atol=1e-12)
        # BFS from 0: neighbours 1 (0->1), 3 (3->0 reversed), 4 (0->4); then 2 from 1
        t = {0: np.zeros(3)}
        t[1] = _compose(t[0], Z[(0, 1)])
        t[3] = _compose(t[0], _inv(Z[(3, 0)]))
        t[4] = _compose(t[0], Z[(0, 4)])
        t[2] = _compose(t[1], Z[(2, 1)] * 0 + _inv(_inv(_inv(Z[(2, 1)]))))
        g = parse_g2o(text, init="spanning-tree")
        np.testing.assert_allclose(np.asarray(g.values.poses), np.stack([t[k] for k in range(5)]), atol=1e-12)
    out = tmp_path / "o.g2o"
    assert main(["solve", str(p), "--init", "spanning-tree", "-o", str(out)]) == 0
    capsys.readouterr()
    assert sum(ln.startswith("VERTEX_SE2") for ln in out.read_text().splitlines()) == 5
    with pytest.raises(Exception, match="no EDGE_SE2 between consecutive pose ids 1 and 3"):
        parse_g2o(text.replace("EDGE_SE2 2 3", "EDGE_SE2 9 3").replace("EDGE_SE2 2 1", "EDGE_SE2 9 1"),
                  init="odometry")


def test_manhattan_edge_only_reads_with_init():
    f = DATA / "g2o" / "manhattan.g2o"
    if not f.exists():
        pytest.skip(f"{f} not found (set JAXSAM_DATA)")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        g = read_g2o(f, init="odometry")
    assert g.num_poses == 3500 and np.isfinite(np.asarray(g.values.poses)).all()
    np.testing.assert_array_equal(np.asarray(g.values.poses)[0], 0.0)


def test_sigint_in_an_xla_call_is_honoured_after_it(capsys):
    """In-process: Ctrl-C during run_interruptibly's call (1.2 s, within the 1 s grace after
    the signal) ends the command with 130 right after the call, no traceback."""
    import threading

    from jaxsam.cli import _run_guarded, run_interruptibly

    done = []

    def run(args):
        threading.Timer(0.4, os.kill, (os.getpid(), signal.SIGINT)).start()
        run_interruptibly(time.sleep, 1.2)
        done.append("not reached")
        return 0

    t0 = time.monotonic()
    assert _run_guarded("x", run, __import__("argparse").Namespace(), False) == 130
    assert 1.1 < time.monotonic() - t0 < 5.0 and not done
    assert "interrupted" in capsys.readouterr().err


@pytest.mark.slow
def test_sigint_during_a_long_solve_exits_130_within_seconds(tmp_path):
    """A subprocess on M3500 (a long LM solve from odometry): Ctrl-C after the compile, exit
    130 about a second later, no output written. Measured here: 1.1-1.2 s, also during the
    compile (3 of 3 runs, no crash)."""
    f = DATA / "g2o" / "manhattan.g2o"
    if not f.exists():
        pytest.skip(f"{f} not found (set JAXSAM_DATA)")
    out = tmp_path / "o.g2o"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen([sys.executable, "-m", "jaxsam.cli", "solve", str(f), "--init", "odometry",
                          "--linear-solver", "pcg", "--max-iters", "2000", "--chunk-iters", "5",
                          "-o", str(out)],
                         stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=env)
    try:
        for line in p.stderr:
            if "compiled in" in line:
                break
        time.sleep(2.0)
        t0 = time.monotonic()
        p.send_signal(signal.SIGINT)
        rest = p.stderr.read()
        p.wait(timeout=120)
        latency = time.monotonic() - t0
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, rest
    assert latency < 5.0, latency
    assert "Traceback" not in rest and not out.exists()

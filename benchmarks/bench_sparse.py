"""Sparse direct solve against PCG and GTSAM on the standard g2o files, in one run.

    python benchmarks/bench_sparse.py [intel victoria manhattan] [--solvers sparse,pcg]
                                      [--no-gtsam] [--steps] [--json OUT.json]

For each file: ``LevenbergMarquardt(linear_solver=...)`` with ``SparseCholesky(problem)``
(and the others in ``--solvers``: ``pcg``, ``chain``, ``auto`` = :func:`choose_linear_solver`),
run to full convergence (rtol 1e-10, the library default), against GTSAM 4.3 native LM at
the same tolerances (``benchmarks/g2o_files.py``'s ``run_gtsam``). Reported per row:
``setup_s`` (symbolic analysis, NumPy), ``compile_s`` (AOT lowering + compile of the whole
solve), ``solve_s`` (one call of the compiled solve after a warm-up), iterations, final chi2,
and the load average at the start of the row.

M3500 (``manhattan``) has no VERTEX lines: its poses are initialised by composing the
odometry along a spanning tree (``read_g2o(..., missing_vertices="odometry")``), the same
start for jaxsam and GTSAM.

``--steps``: also time one linear step (build + factor + solve, jitted) of each linear
solver and print :func:`~jaxsam.horizontal.auto.solver_costs`'s estimate beside it (the
calibration of the cost model).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import jaxsam  # noqa: E402,F401  (float64)
import jax  # noqa: E402
from g2o_files import DEFAULT, data_dir, run_gtsam  # noqa: E402
from jaxsam.datasets.g2o import timed_compiled as _timed_compiled  # noqa: E402
from jaxsam.horizontal import BlockJacobiPCG, ChainSchur, LevenbergMarquardt, solve  # noqa: E402
from jaxsam.horizontal.auto import choose_linear_solver, solver_costs  # noqa: E402
from jaxsam.horizontal.linear import linearize  # noqa: E402
from jaxsam.horizontal.sparse import SparseCholesky  # noqa: E402
from jaxsam.io.g2o import read_g2o  # noqa: E402


def _load():
    return os.getloadavg()[0]


def make_ls(name, problem):
    if name == "sparse":
        return SparseCholesky(problem)
    if name == "pcg":
        return BlockJacobiPCG()
    if name == "chain":
        return ChainSchur(problem)
    if name == "auto":
        return choose_linear_solver(problem)
    raise ValueError(name)


def time_step(ls, problem, values, repeat=3):
    """Seconds of one jitted build + damped solve (the LM step's linear algebra)."""
    import equinox as eqx

    @eqx.filter_jit
    def step(ls, p, v):
        return ls.solve(p, ls.build(p, linearize(p, v)), 1e-3)

    jax.block_until_ready(step(ls, problem, values))
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(step(ls, problem, values))
        best = min(best, time.perf_counter() - t0)
    return best


def time_factor_peers(p, v, repeat=5):
    """Factor + solve of the same matrix (the initial values' ``H + 1e-3 diag H``).

    SparseCholesky (jitted numeric factorisation and solve, analysis excluded) against
    cholespy (CHOLMOD on the host; analysis + factor + solve per call, as it has no
    refactor) and klujax (``solve``, indices as jit arguments), in one run.
    """
    import equinox as eqx
    import jax.numpy as jnp

    out = {}
    ls = SparseCholesky(p)
    s = ls.build(p, linearize(p, v))
    f = eqx.filter_jit(lambda ls, p, s: ls.solve(p, s, 1e-3))
    x = jax.block_until_ready(f(ls, p, s))
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(f(ls, p, s))
        best = min(best, time.perf_counter() - t0)
    out["sparse_s"] = best
    # the same matrix as scipy CSC, from the dense-free COO of the panel buffer
    from jaxsam.horizontal.linear import DenseCholesky
    n = p.num_variables
    import scipy.sparse as sps
    rows, cols, vals = [], [], []
    lin = linearize(p, v)
    free = np.asarray(p.free_mask())
    for r, J, cidx in zip(lin.residuals, lin.jacobians, ls.gcols):
        Jc = np.concatenate([np.asarray(j) for j in J], 2) * free[np.asarray(cidx)][:, None, :]
        blk = np.einsum("kda,kdb->kab", Jc, Jc)
        ci = np.asarray(cidx)
        rows.append(np.repeat(ci[:, :, None], ci.shape[1], 2).reshape(-1))
        cols.append(np.repeat(ci[:, None, :], ci.shape[1], 1).reshape(-1))
        vals.append(blk.reshape(-1))
    H = sps.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), (n, n)).tocsc()
    H = H + sps.diags(1.0 - free)
    d = H.diagonal()
    A = (H + sps.diags(1e-3 * np.clip(d, 1e-9, 1e32))).tocsc()
    A.sum_duplicates()
    g = np.asarray(s.g)
    try:
        from cholespy import CholeskySolverD, MatrixType
        best = float("inf")
        for _ in range(repeat):
            t0 = time.perf_counter()
            ch = CholeskySolverD(n, A.indptr.astype(np.int32), A.indices.astype(np.int32),
                                 A.data.copy(), MatrixType.CSC)
            y = np.zeros(n)
            ch.solve(-g, y)
            best = min(best, time.perf_counter() - t0)
        out["cholespy_s"] = best
        out["cholespy_vs_sparse_max_diff"] = float(np.max(np.abs(y * free - np.asarray(x))))
    except ImportError:
        pass
    try:
        import klujax
        Ac = A.tocoo()
        Ai, Aj, Ax = (jnp.asarray(a) for a in (Ac.row.astype(np.int32), Ac.col.astype(np.int32), Ac.data))
        kf = jax.jit(klujax.solve)
        jax.block_until_ready(kf(Ai, Aj, Ax, -jnp.asarray(g)))
        best = float("inf")
        for _ in range(repeat):
            t0 = time.perf_counter()
            jax.block_until_ready(kf(Ai, Aj, Ax, -jnp.asarray(g)))
            best = min(best, time.perf_counter() - t0)
        out["klujax_s"] = best
    except ImportError:
        pass
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="*", default=["intel", "victoria", "manhattan"])
    ap.add_argument("--solvers", default="sparse,pcg")
    ap.add_argument("--max-iters", type=int, default=100)
    ap.add_argument("--no-gtsam", action="store_true")
    ap.add_argument("--steps", action="store_true")
    ap.add_argument("--step-solvers", default="dense,sparse,pcg",
                    help="solvers timed by --steps (chain: slow on loop-closure graphs)")
    ap.add_argument("--factor", action="store_true",
                    help="time one factor + solve against cholespy and klujax on the same matrix")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    rows = []
    for name in a.files:
        path = Path(name) if name.endswith(".g2o") else data_dir() / DEFAULT[name]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            g = read_g2o(path, missing_vertices="odometry")
        p, v = g.problem, g.values
        print(f"== {path.name}: {p.num_poses} poses, {p.num_points} points, n = {p.num_variables}", flush=True)
        if a.factor:
            print(json.dumps({"file": path.name, "factor_solve": time_factor_peers(p, v), "load": _load()}), flush=True)
        if a.steps:
            for c in solver_costs(p, candidates=tuple(a.step_solvers.split(","))):
                t = time_step(c.solver, p, v) if c.name != "dense" or p.num_variables <= 3000 else float("nan")
                print(f"  step {c.name:6s} estimated {c.seconds * 1e3:8.2f} ms  measured {t * 1e3:8.2f} ms  "
                      f"({c.flops / 1e6:.1f} Mflop, load {_load():.1f})", flush=True)
        for sname in [s for s in a.solvers.split(",") if s]:
            load = _load()
            t0 = time.perf_counter()
            ls = make_ls(sname, p)
            setup_s = time.perf_counter() - t0
            sol, compile_s, solve_s = _timed_compiled(solve, p, v, LevenbergMarquardt(max_iters=a.max_iters,
                                                                                      linear_solver=ls))
            row = {"file": path.name, "solver": sname, "linear_solver": type(ls).__name__,
                   "setup_s": setup_s, "compile_s": compile_s, "solve_s": solve_s,
                   "iterations": int(sol.iterations), "status": int(sol.status),
                   "final_chi2": float(sol.cost), "load": load}
            if isinstance(ls, SparseCholesky):
                row.update(nnz_L=ls.nnz, mflop=ls.flops / 1e6, steps=ls.num_steps, height=ls.height)
            rows.append(row)
            print(json.dumps(row), flush=True)
        if not a.no_gtsam:
            load = _load()
            _, fg, _, info = run_gtsam(g, path, a.max_iters)
            row = {"file": path.name, "solver": "gtsam", "solve_s": info["solve_s"],
                   "iterations": info["iterations"], "final_chi2": info["final_gtsam_chi2"],
                   "graph": info["graph"], "load": load}
            rows.append(row)
            print(json.dumps(row), flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""g2o benchmark files: jaxsam against GTSAM on the same file, same start, same cost function.

    python benchmarks/g2o_files.py [FILE ...] [--linear-solver dense|chain|pcg|auto]
                                   [--max-iters N] [--json OUT.json] [--no-gtsam]

Default files (from ``../shared/data`` or ``$JAXSAM_DATA``): Intel (``g2o/intel.g2o``),
M3500 (``g2o/manhattan.g2o``, edges only: vertices initialised by composing the odometry
along a spanning tree, the same start for both solvers) and Victoria Park
(``victoria_park/victoriaPark-full.g2o``).

For each file:

- **jaxsam**: ``read_g2o``, then ``solve`` (Levenberg-Marquardt) with the chosen linear
  solver: ``dense`` (``DenseCholesky``: an ``n x n`` Cholesky, feasible up to a few
  thousand variables) or ``chain`` (``jaxsam.horizontal.structured.ChainSchur``:
  block-tridiagonal odometry chain + dense Schur complement of the border); ``auto``
  picks chain above 3000 variables when it exists. ``compile_s`` is the ahead-of-time
  compilation; ``solve_s`` one call of the compiled solve after a warm-up call.
- **GTSAM** (``gtsam`` PyPI wheel, single thread): ``readG2o`` (pose graphs; its factors are
  checked against jaxsam's) or, for files with landmarks, the same graph built by
  :func:`jaxsam.io.g2o.to_gtsam` (``EDGE_SE2_XY`` as a ``CustomFactor`` with g2o's exact
  Cartesian error; its Python callbacks make GTSAM's time on Victoria Park pessimistic),
  the first pose held by a tight prior (jaxsam holds it fixed), then
  ``LevenbergMarquardtOptimizer`` with relative/absolute error tolerances 1e-10 / 1e-12 and
  the same iteration cap. ``solve_s`` is ``optimize()`` alone.
- ``--repeat R``: the fastest of R timed solves is reported, for both.
- **Same cost**: GTSAM's native Pose2 factors minimise ``Logmap`` errors, not g2o's ``t2v``,
  so its optimum is not exactly g2o's (at these noise levels ~3e-6 relative in g2o's chi2).
  Reported: g2o's chi2 (jaxsam's cost) at GTSAM's native optimum, and GTSAM's LM run on
  g2o's exact cost (``to_gtsam(..., se2="g2o")``, t2v ``CustomFactor`` s: Python callbacks,
  timing not comparable) whose final chi2 must equal jaxsam's to 1e-6 relative.

Figures measured on a shared 2-core CPU vary with the load; run it alone for timings.

Measured figures (jaxsam vs GTSAM time, the same-cost checks) are in benchmarks/README.md.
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

import jaxsam  # noqa: F401  (float64)
from jaxsam.datasets.g2o import timed_compiled as _timed_compiled
from jaxsam.horizontal.auto import make_solver
from jaxsam.horizontal import Values, solve
from jaxsam.io.g2o import from_gtsam, g2o_chi2, read_g2o, to_gtsam

DEFAULT = {"intel": "g2o/intel.g2o", "manhattan": "g2o/manhattan.g2o",
           "victoria": "victoria_park/victoriaPark-full.g2o"}


def data_dir() -> Path:
    env = os.environ.get("JAXSAM_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"


def run_jaxsam(g, ls_name, max_iters, repeat=1, warmup=True):
    t0 = time.perf_counter()
    solver = make_solver("lm", max_iters, ls_name, g.problem)
    ls = solver.linear_solver
    setup_s = time.perf_counter() - t0
    sol, compile_s, solve_s = _timed_compiled(solve, g.problem, g.values, solver, repeat=repeat,
                                              warmup=warmup)
    extra = {}
    for a in ("num_chain", "num_border", "num_border_poses", "breaks"):
        if hasattr(ls, a):
            extra[a] = int(getattr(ls, a))
    return sol, {"linear_solver": type(ls).__name__, "setup_s": setup_s, "compile_s": compile_s,
                 "solve_s": solve_s, "iterations": int(sol.iterations),
                 "status": int(sol.status), "initial_chi2": float(sol.initial_cost),
                 "final_chi2": float(sol.cost), **extra}


def _lm_params(max_iters):
    import gtsam

    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(1e-12)
    params.setMaxIterations(max_iters)
    return params


def run_gtsam_exact(g, max_iters, start=None):
    """GTSAM's LM on g2o's exact cost (t2v CustomFactors): the same-cost optimum.

    ``start``: jaxsam ``Values`` to start from (default: the file's initial values). Started
    at jaxsam's optimum it checks that GTSAM, on the same cost, evaluates the same chi2
    there (``start_chi2``) and finds no lower one nearby.
    """
    import gtsam

    fg, gauge, initial = to_gtsam(g, start, se2="g2o")
    full = gtsam.NonlinearFactorGraph()
    full.push_back(fg)
    full.push_back(gauge)
    opt = gtsam.LevenbergMarquardtOptimizer(full, initial, _lm_params(max_iters))
    t0 = time.perf_counter()
    result = opt.optimize()
    return result, {"solve_s": time.perf_counter() - t0, "iterations": int(opt.iterations()),
                    "start": "file" if start is None else "jaxsam optimum",
                    "start_chi2": 2 * fg.error(initial), "final_chi2": 2 * fg.error(result)}


def _bearing_range_graph(g, fg):
    """Native GTSAM graph: fg's BetweenFactorPose2 + EDGE_SE2_XY as BearingRangeFactor2D.

    The Cartesian measurement ``z`` becomes bearing ``atan2(z_y, z_x)`` and range ``|z|``
    with the covariance propagated to first order: a different (range-bearing) cost with
    nearly the same optimum, all in C++ (for GTSAM's timing only).
    """
    import gtsam

    out = gtsam.NonlinearFactorGraph()
    for k in range(fg.size()):
        f = fg.at(k)
        if isinstance(f, gtsam.BetweenFactorPose2):
            out.add(f)
    for grp in g.problem.groups:
        if grp.kind != "point":
            continue
        pi, li = (np.asarray(a) for a in grp.indices)
        for a, b, z, W in zip(pi, li, np.asarray(grp.measurement), np.asarray(grp.sqrt_info)):
            cov = np.linalg.inv(W.T @ W)
            r = float(np.hypot(z[0], z[1]))
            G = np.array([[-z[1] / r ** 2, z[0] / r ** 2], [z[0] / r, z[1] / r]])  # (bearing, range)
            out.add(gtsam.BearingRangeFactor2D(int(g.pose_ids[a]), int(g.point_ids[b]),
                                               gtsam.Rot2(float(np.arctan2(z[1], z[0]))), r,
                                               gtsam.noiseModel.Gaussian.Covariance(G @ cov @ G.T)))
    return out


def run_gtsam(g, path, max_iters, repeat=1, landmarks="custom"):
    import gtsam

    t0 = time.perf_counter()
    fg, gauge, initial = to_gtsam(g)
    source = "to_gtsam"
    if g.num_points and landmarks == "bearing-range":
        fg, source = _bearing_range_graph(g, fg), "to_gtsam+BearingRange"
    if g.num_points == 0:  # a pose graph: GTSAM's own reader, checked against ours
        rg, _ = gtsam.readG2o(str(path), False)
        if rg.size() != fg.size():
            raise RuntimeError(f"readG2o read {rg.size()} factors, jaxsam {fg.size()}")
        fg, source = rg, "readG2o"
    full = gtsam.NonlinearFactorGraph()
    full.push_back(fg)
    full.push_back(gauge)
    build_s = time.perf_counter() - t0
    params = _lm_params(max_iters)
    solve_s = float("inf")
    for _ in range(max(1, repeat)):
        opt = gtsam.LevenbergMarquardtOptimizer(full, initial, params)
        t0 = time.perf_counter()
        result = opt.optimize()
        solve_s = min(solve_s, time.perf_counter() - t0)
    return result, fg, initial, {"graph": source, "build_s": build_s, "solve_s": solve_s,
                                 "iterations": int(opt.iterations()),
                                 "initial_gtsam_chi2": 2 * fg.error(initial),
                                 "final_gtsam_chi2": 2 * fg.error(result)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("files", nargs="*", help="g2o files or names (%s); default all three"
                   % ", ".join(DEFAULT))
    p.add_argument("--linear-solver", default="auto", choices=("dense", "chain", "sparse", "pcg", "auto"))
    p.add_argument("--max-iters", type=int, default=100)
    p.add_argument("--json", help="write the figures as JSON here")
    p.add_argument("--no-gtsam", action="store_true", help="jaxsam only")
    p.add_argument("--no-warmup", action="store_true",
                   help="time the first call of the AOT-compiled solve (no untimed warm-up call)")
    p.add_argument("--no-exact", action="store_true",
                   help="skip GTSAM's run on g2o's exact cost (slow Python CustomFactors)")
    p.add_argument("--gtsam-landmarks", choices=("custom", "bearing-range"), default="custom",
                   help="EDGE_SE2_XY in GTSAM's timed run: CustomFactor with g2o's exact error "
                   "(Python callbacks) or native BearingRangeFactor2D (C++, range-bearing cost)")
    p.add_argument("--exact-start", choices=("file", "jaxsam", "auto"), default="auto",
                   help="start of GTSAM's exact-cost run: the file's initial values, jaxsam's "
                   "optimum (a same-cost check of that optimum: GTSAM's chi2 there and its LM "
                   "refinement), or auto (default): jaxsam's optimum for files with landmarks, "
                   "whose CustomFactor run from the odometry start takes hours (~1-2 min per "
                   "LM iteration on Victoria Park), else the file's start")
    p.add_argument("--repeat", type=int, default=1,
                   help="timed solves per solver (the fastest is reported; default 1)")
    args = p.parse_args(argv)
    names = args.files or list(DEFAULT)
    rows = []
    for name in names:
        path = data_dir() / DEFAULT[name] if name in DEFAULT else Path(name)
        if not path.exists():
            print(f"skip {name}: {path} not found (set JAXSAM_DATA)", file=sys.stderr)
            continue
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            g = read_g2o(path, missing_vertices="odometry")
        read_s = time.perf_counter() - t0
        n_edges = sum(x.size for x in g.problem.groups)
        print(f"== {path.name}: {g.num_poses} poses, {g.num_points} points, {n_edges} edges, "
              f"n = {g.problem.num_variables}; read {read_s:.3f} s", flush=True)
        sol, j = run_jaxsam(g, args.linear_solver, args.max_iters, args.repeat,
                            not args.no_warmup)
        print(f"   jaxsam ({j['linear_solver']}): chi2 {j['initial_chi2']:.6g} -> "
              f"{j['final_chi2']:.10g} in {j['iterations']} it, status {j['status']}, "
              f"compile {j['compile_s']:.2f} s, solve {j['solve_s']:.3f} s", flush=True)
        row = {"file": str(path), "name": path.name, "poses": g.num_poses, "points": g.num_points,
               "edges": n_edges, "read_s": read_s, "jaxsam": j}
        if not args.no_gtsam:
            result, fg, initial, gt = run_gtsam(g, path, args.max_iters, args.repeat,
                                                args.gtsam_landmarks)
            xg = from_gtsam(g, result)
            xj = Values(np.asarray(sol.values.poses), np.asarray(sol.values.points))
            gt["g2o_chi2_at_gtsam_optimum"] = g2o_chi2(g, xg)
            gt["gtsam_chi2_at_jaxsam_optimum"] = 2 * fg.error(_to_values(g, xj))
            rel = (gt["g2o_chi2_at_gtsam_optimum"] - j["final_chi2"]) / j["final_chi2"]
            dp = xj.poses - xg.poses
            dp[:, 2] = np.angle(np.exp(1j * dp[:, 2]))
            row.update(gtsam=gt, rel_cost_diff=rel, max_pose_diff=float(np.max(np.abs(dp))),
                       time_ratio=j["solve_s"] / gt["solve_s"])
            print(f"   GTSAM ({gt['graph']}): own chi2 {gt['initial_gtsam_chi2']:.6g} -> "
                  f"{gt['final_gtsam_chi2']:.10g} in {gt['iterations']} it, solve "
                  f"{gt['solve_s']:.3f} s; g2o chi2 at its optimum {gt['g2o_chi2_at_gtsam_optimum']:.10g}"
                  f" (rel. diff {rel:+.2e}, max pose diff {row['max_pose_diff']:.2e})", flush=True)
        if not args.no_gtsam and not args.no_exact:
            from_j = args.exact_start == "jaxsam" or (args.exact_start == "auto" and g.num_points)
            re_, ex = run_gtsam_exact(g, args.max_iters, xj if from_j else None)
            xe = from_gtsam(g, re_)
            de = xj.poses - xe.poses
            de[:, 2] = np.angle(np.exp(1j * de[:, 2]))
            ex["rel_cost_diff"] = (ex["final_chi2"] - j["final_chi2"]) / j["final_chi2"]
            ex["max_pose_diff"] = float(np.max(np.abs(de)))
            row["gtsam_g2o_cost"] = ex
            print(f"   GTSAM on g2o's exact cost (t2v CustomFactors), from the {ex['start']} "
                  f"(chi2 {ex['start_chi2']:.10g} there): chi2 {ex['final_chi2']:.10g} in "
                  f"{ex['iterations']} it, {ex['solve_s']:.2f} s; rel. diff to jaxsam "
                  f"{ex['rel_cost_diff']:+.2e}, max pose diff {ex['max_pose_diff']:.2e}", flush=True)
        rows.append(row)

    print("\n| file | poses | n | jaxsam chi2 | it | jaxsam solve s (compile s) | GTSAM: g2o chi2 at "
          "its optimum | it | GTSAM solve s | rel. diff | time ratio jaxsam/GTSAM | "
          "GTSAM on g2o cost: chi2 (rel. diff) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        j = r["jaxsam"]
        if "gtsam" in r:
            gt = r["gtsam"]
            ex = r.get("gtsam_g2o_cost")
            tail = (f"{gt['g2o_chi2_at_gtsam_optimum']:.10g} | {gt['iterations']} | {gt['solve_s']:.3f} | "
                    f"{r['rel_cost_diff']:+.1e} | {r['time_ratio']:.2f} | "
                    + (f"{ex['final_chi2']:.10g} ({ex['rel_cost_diff']:+.1e}) |" if ex else "- |"))
        else:
            tail = "- | - | - | - | - | - |"
        print(f"| {r['name']} | {r['poses']} | {r['poses'] * 3 + r['points'] * 2} | "
              f"{j['final_chi2']:.10g} | {j['iterations']} | {j['solve_s']:.3f} ({j['compile_s']:.1f}) | "
              + tail)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")
    bad = [r["name"] for r in rows if "gtsam_g2o_cost" in r
           and abs(r["gtsam_g2o_cost"]["rel_cost_diff"]) > 1e-6]
    if bad:
        print(f"final g2o cost differs from GTSAM's (same cost function) by more than 1e-6 "
              f"relative on: {', '.join(bad)}")
    return 0


def _to_values(g, x):
    import gtsam

    v = gtsam.Values()
    for k, p in zip(g.pose_ids.tolist(), x.poses):
        v.insert(k, gtsam.Pose2(*p))
    for k, p in zip(g.point_ids.tolist(), x.points):
        v.insert(k, np.asarray(p, dtype=np.float64))
    return v


if __name__ == "__main__":
    raise SystemExit(main())

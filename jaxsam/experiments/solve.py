"""``jaxsam solve``: optimise a g2o file, or a batch of same-structure files in one vmapped call.

Single file::

    jaxsam solve IN.g2o -o OUT.g2o [--method gn|lm] [--max-iters N] [--json REPORT]
                 [--init odometry|spanning-tree] [--chunk-iters K] [--write-unconverged]

writes ``OUT.g2o`` (every input line kept, vertices with their optimised values) and prints
(and with ``--json`` writes) ``initial_chi2``, ``final_chi2`` (g2o's ``sum e^T Omega e``),
``iterations``, ``converged``, ``status``, ``compile_s`` (ahead-of-time compilation of one
chunk of iterations, and its first execution: one iteration at huge damping, discarded, which
pays XLA's one-time set-up of the executable, :func:`jaxsam.datasets.g2o.warm_up`) and
``solve_s`` (wall time of all chunks). The solver runs in chunks of
``--chunk-iters`` iterations of the one compiled :func:`jaxsam.horizontal.solve`, each
warm-started from the last, so Ctrl-C stops a long solve within one chunk (exit 130).

Exit codes: 0 converged; 2 bad arguments, input or output (nothing written); 3 the solve
failed; 4 not converged within ``--max-iters``. With 3 or 4 the report is still printed and
written, but ``OUT.g2o`` only with ``--write-unconverged``.

Batch::

    jaxsam solve --batch A.g2o B.g2o ... [--out-dir DIR] --json REPORT

stacks files of one structure (same vertex ids, same edges between them, other measurements
or initial values) and solves them in one ``vmap``-ed compiled call; the report lists each
file's result and the batch's ``compile_s`` / ``solve_s``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..datasets.g2o import (ChunkProgress, check_outputs, read_graph, solution_report as _result,  # noqa: F401
                             solve_chunked, solve_graph, solve_graphs, structure_difference)
from ..horizontal.auto import LINEAR_SOLVERS, make_solver  # noqa: F401  (re-exported)
from ..horizontal.bucket import pad_problem, unpad_values
from ..horizontal.cholmod import CholmodCholesky
from ..io.report import write_metrics

__all__ = ["add_arguments", "run", "solve_graph", "solve_graphs", "solve_chunked",
           "structure_difference", "make_solver"]

_EPILOG = """\
examples:
  jaxsam solve intel.g2o -o intel-opt.g2o --json intel.json
  jaxsam solve --batch a.g2o b.g2o c.g2o --out-dir optimised/ --json batch.json

The cost is g2o's chi2 = sum_k e_k^T Omega_k e_k with g2o's error conventions
(EDGE_SE2: t2v(z^-1 (x_i^-1 x_j)); EDGE_SE2_XY: x_i^-1 l_j - z; EDGE_PRIOR_SE2: t2v(z^-1 x)).
A file with no FIX and no EDGE_PRIOR_SE2 holds its first pose fixed (gauge) and says so.
With --batch, every file must have the same structure (vertex ids and edges); each input
A.g2o is written optimised to DIR/A.g2o with --out-dir (nothing is written without it).
Edge-only files (no VERTEX lines, e.g. M3500 from SE-Sync) need --init.
Exit codes: 0 converged, 2 bad input/arguments/outputs, 3 failed, 4 not converged.
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = _EPILOG
    parser.add_argument("input", nargs="?", help="g2o file to optimise (omit with --batch)")
    parser.add_argument("-o", "--output", help="write the optimised g2o file here")
    parser.add_argument("--batch", nargs="+", metavar="G2O",
                        help="solve these same-structure files in one vmapped call")
    parser.add_argument("--out-dir", help="with --batch: write one optimised file per input "
                        "into this folder, under the input's file name")
    parser.add_argument("--method", choices=("gn", "lm"), default="lm",
                        help="Gauss-Newton or Levenberg-Marquardt (default lm)")
    parser.add_argument("--max-iters", type=int, default=100,
                        help="maximum iterations (linear solves), default 100")
    parser.add_argument("--linear-solver", default="auto", choices=LINEAR_SOLVERS,
                        help="linear solver of the step: dense (Cholesky of the normal matrix), "
                        "chain (block-tridiagonal odometry chain + Schur complement of the border), "
                        "sparse (supernodal sparse Cholesky, pure JAX), cholmod (CHOLMOD through "
                        "an XLA custom call, CPU), pcg (block-Jacobi conjugate "
                        "gradients); auto (default): a cost model on the file's structure "
                        "(jaxsam.horizontal.choose_linear_solver, with cholmod when installed)")
    parser.add_argument("--missing-vertices", choices=("error", "odometry"), default="error",
                        help="edges to vertex ids no VERTEX line defines: an error (default), or "
                        "create the vertices along the EDGE_SE2 spanning tree")
    parser.add_argument("--init", choices=("odometry", "spanning-tree"), default=None,
                        help="initial poses from the edges instead of the VERTEX lines (needed for "
                        "edge-only files): odometry (x_0 identity, x_k = x_{k-1} (+) z of edge "
                        "k-1 -> k) or spanning-tree (g2o's -guess: along a breadth-first tree)")
    parser.add_argument("--chunk-iters", type=int, default=10,
                        help="iterations per compiled call (default 10); Ctrl-C is honoured "
                        "between chunks")
    parser.add_argument("--write-unconverged", action="store_true",
                        help="write -o / --out-dir even when the solve failed or did not converge")
    parser.add_argument("--json", metavar="REPORT", help="also write the report as JSON here")


def _exit_code(results) -> int:
    from ..cli import EXIT_NOT_CONVERGED, EXIT_SOLVE_FAILED

    status = {r["status"] for r in results}
    return EXIT_SOLVE_FAILED if "failed" in status else EXIT_NOT_CONVERGED if "max_iters" in status else 0


def run(args) -> int:
    from ..horizontal import Values
    from ..io import write_g2o

    check_outputs(args.input, args.output, args.batch, args.out_dir, args.json)
    if args.batch:
        graphs = [read_graph(p, args.missing_vertices, args.init) for p in args.batch]
        solver = make_solver(args.method, args.max_iters, args.linear_solver, graphs[0].problem, cache=True, cholmod=True)
        print(f"jaxsam solve: {len(graphs)} files, {graphs[0].num_poses} poses, "
              f"{graphs[0].num_points} points each; method {args.method}; compiling one vmapped solve",
              file=sys.stderr, flush=True)
        sol, compile_s, solve_s = solve_graphs(graphs, solver)
        print(f"jaxsam solve: compiled in {compile_s:.2f} s, {len(graphs)} files solved in {solve_s:.2f} s",
              file=sys.stderr, flush=True)
        files = [{"file": g.path, **_result(sol, i)} for i, g in enumerate(graphs)]
        report = {"method": args.method, "batch_size": len(graphs),
                  "linear_solver": type(solver.linear_solver).__name__,
                  "compile_s": compile_s, "solve_s": solve_s, "files": files}
        if args.out_dir:
            Path(args.out_dir).mkdir(parents=True, exist_ok=True)
            for i, (g, r) in enumerate(zip(graphs, files)):
                if r["converged"] or args.write_unconverged:
                    out = Path(args.out_dir) / Path(g.path).name
                    write_g2o(out, g, Values(sol.values.poses[i], sol.values.points[i]))
                    r["output"] = str(out)
        results = files
    else:
        g = read_graph(args.input, args.missing_vertices, args.init)
        solver = make_solver(args.method, args.max_iters, args.linear_solver, g.problem, cache=True, cholmod=True)
        print(f"jaxsam solve: {g.path}: {g.num_poses} poses, {g.num_points} points, "
              f"{sum(x.size for x in g.problem.groups)} edges; method {args.method}",
              file=sys.stderr)
        problem, values, bucket = g.problem, g.values, None
        if isinstance(solver.linear_solver, CholmodCholesky):
            # shapes rounded up to buckets: files of similar size share one compiled solve
            from ..cache import cached_analysis
            problem, values = pad_problem(g.problem, g.values)
            ls = cached_analysis(lambda: CholmodCholesky(problem, bucket=True), problem, tag=("cholmod", "bucket"))
            solver = make_solver(args.method, args.max_iters, ls)
            bucket = {"variables": list(problem.layout.counts), "factors": [x.size for x in problem.groups],
                      "stored_entries": solver.linear_solver.nnz}
        sol, compile_s, solve_s = solve_chunked(problem, values, solver, args.chunk_iters,
                                                progress=ChunkProgress())
        if bucket is not None:
            sol = sol._replace(values=unpad_values(g.problem, sol.values))
        report = {"file": g.path, "method": args.method,
                  "linear_solver": type(solver.linear_solver).__name__,
                  **_result(sol), "compile_s": compile_s, "solve_s": solve_s}
        if bucket is not None:
            report["bucket"] = bucket
        if args.output and (report["converged"] or args.write_unconverged):
            write_g2o(args.output, g, sol.values)
            report["output"] = args.output
        results = [report]
    code = _exit_code(results)
    from ..cache import compile_events
    report["compile_cache"] = compile_events()     # compiles / persistent-cache hits this run
    print(json.dumps(report, indent=2))
    if args.json:
        write_metrics(args.json, report, {k: report[v] for k, v in (("compile_s", "compile_s"), ("run_s", "solve_s")) if v in report})
    for r in results:
        if not r["converged"]:
            kept = "written anyway (--write-unconverged)" if "output" in r else \
                "not written (--write-unconverged writes it)" if (args.output or args.out_dir) else ""
            print(f"jaxsam solve: error: {r.get('file', args.input)}: "
                  f"{'the solve failed' if r['status'] == 'failed' else 'not converged'} "
                  f"(status {r['status']} after {r['iterations']} iterations)"
                  f"{'; output ' + kept if kept else ''}", file=sys.stderr)
    return code

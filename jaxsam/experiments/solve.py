"""``jaxsam solve``: optimise a g2o file, or a batch of same-structure files in one vmapped call.

Single file::

    jaxsam solve IN.g2o -o OUT.g2o [--method gn|lm] [--max-iters N] [--json REPORT]

writes ``OUT.g2o`` (every input line kept, vertices with their optimised values) and prints
(and with ``--json`` writes) ``initial_chi2``, ``final_chi2`` (g2o's ``sum e^T Omega e``),
``iterations``, ``converged``, ``compile_s`` (ahead-of-time lowering and compilation of the
solve) and ``solve_s`` (wall time of one call of the compiled solve, measured after a warm-up
call, ``block_until_ready``).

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
import time
import warnings
from pathlib import Path

import numpy as np

from ._common import write_metrics

__all__ = ["add_arguments", "run", "main", "solve_graph", "solve_graphs", "structure_difference",
           "make_solver"]

_EPILOG = """\
examples:
  jaxsam solve ../shared/data/g2o/intel.g2o -o intel-opt.g2o --json intel.json
  jaxsam solve --batch a.g2o b.g2o c.g2o --out-dir optimised/ --json batch.json

The cost is g2o's chi2 = sum_k e_k^T Omega_k e_k with g2o's error conventions
(EDGE_SE2: t2v(z^-1 (x_i^-1 x_j)); EDGE_SE2_XY: x_i^-1 l_j - z; EDGE_PRIOR_SE2: t2v(z^-1 x)).
A file with no FIX and no EDGE_PRIOR_SE2 holds its first pose fixed (gauge) and says so.
With --batch, every file must have the same structure (vertex ids and edges); each input
A.g2o is written optimised to DIR/A.g2o with --out-dir (nothing is written without it).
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
    parser.add_argument("--linear-solver", default="auto", choices=("auto", "dense", "chain", "pcg"),
                        help="linear solver of the step: 'dense' (Cholesky of the n x n normal "
                        "matrix, for small problems), 'chain' (block-tridiagonal odometry chain "
                        "+ dense Schur complement of the border: landmarks and loop-closure "
                        "poses), 'pcg' (matrix-free conjugate gradients, block-Jacobi preconditioned: "
                        "for pose graphs with many loop closures); 'auto' (default): dense up to "
                        "%d variables, above it chain when its border Schur complement is cheap "
                        "(a few hundred border scalars at most), else pcg" % _DENSE_MAX)
    parser.add_argument("--missing-vertices", choices=("error", "odometry"), default="error",
                        help="edges to vertex ids no VERTEX line defines: an error (default), or "
                        "create the vertices, initialised along the EDGE_SE2 spanning tree "
                        "(for edge-only files such as M3500)")
    parser.add_argument("--json", metavar="REPORT", help="also write the report as JSON here")


# ---------------------------------------------------------------------------------------

_DENSE_MAX = 3000
_CHAIN_FLOPS_MAX = 5e8   # ChainSchur's Schur complement, ~3 S b^2 + b^3 / 3 flops per step


def _chain_schur():
    """``jaxsam.horizontal.structured.ChainSchur`` if this version has it, else ``None``."""
    try:
        from ..horizontal.structured import ChainSchur
    except ImportError:
        return None
    return ChainSchur


def _chain_flops(ls) -> float:
    """Flops of one ChainSchur step: the border Schur complement and its Cholesky."""
    S, b = ls.num_chain, ls.num_border
    return 3.0 * S * b * b + b ** 3 / 3.0


def make_solver(method: str = "lm", max_iters: int = 100, linear_solver="auto", problem=None,
                dense_max: int | None = None):
    """The nonlinear solver object for ``method`` with the chosen linear solver.

    Args:
        linear_solver: ``"dense"`` (``DenseCholesky``), ``"chain"`` (``ChainSchur``,
            block-tridiagonal odometry chain + dense Schur complement of the border; built
            from ``problem``), ``"auto"`` (dense up to 3000 variables; above, chain if its
            Schur complement costs at most ``_CHAIN_FLOPS_MAX`` flops per step, i.e. a
            small border such as two-vehicle C-SAM's, else pcg), ``"pcg"``
            (``BlockJacobiPCG``, matrix-free conjugate gradients), or a linear-solver object.
        problem: the problem (needed for ``"chain"`` and ``"auto"``).
        dense_max: ``"auto"`` uses dense Cholesky up to this many variables (default 3000).
    """
    from ..horizontal import BlockJacobiPCG, DenseCholesky, GaussNewton, LevenbergMarquardt

    if isinstance(linear_solver, str):
        name = "chain" if linear_solver == "structured" else linear_solver
        if name not in ("auto", "dense", "chain", "pcg"):
            raise ValueError(f"unknown linear solver {linear_solver!r} (dense, chain, pcg, auto)")
        cls = _chain_schur()
        if name == "chain" and problem is None:
            raise ValueError("make_solver: the chain linear solver needs the problem")
        if name == "chain" and cls is None:
            raise ValueError("--linear-solver chain: jaxsam.horizontal.structured.ChainSchur "
                             "is not available in this version")
        ls = None
        if name == "auto":
            n = 0 if problem is None else problem.num_variables
            name = "dense"
            if n > (_DENSE_MAX if dense_max is None else dense_max):
                ls = cls(problem) if cls is not None else None
                name = "chain" if ls is not None and _chain_flops(ls) <= _CHAIN_FLOPS_MAX else "pcg"
        if name == "dense":
            ls = DenseCholesky()
        elif name == "pcg":
            ls = BlockJacobiPCG()
        elif ls is None:
            ls = cls(problem)
    else:
        ls = linear_solver
    if max_iters < 1:
        raise ValueError(f"--max-iters must be >= 1, got {max_iters}")
    if method == "gn":
        return GaussNewton(max_iters=max_iters, linear_solver=ls)
    if method == "lm":
        return LevenbergMarquardt(max_iters=max_iters, linear_solver=ls)
    raise ValueError(f"unknown method {method!r} (gn or lm)")


def _timed_compiled(fn, *args, repeat: int = 1, warmup: bool = True):
    """AOT-compile ``fn(*args)``; run once (warm-up), then time a second call.

    With ``repeat > 1`` the fastest of that many timed calls is returned (noisy machines);
    ``warmup=False`` times the first call of the compiled function (long benchmarks).
    """
    import equinox as eqx
    import jax

    jitted = eqx.filter_jit(fn)
    t0 = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    if warmup:
        jax.block_until_ready(compiled(*args))
    best = float("inf")
    for _ in range(max(1, int(repeat))):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        best = min(best, time.perf_counter() - t0)
    return out, compile_s, best


def _result(sol, i=None) -> dict:
    def pick(a):
        a = np.asarray(a)
        return a if i is None else a[i]

    from ..horizontal import CONVERGED, FAILED

    status = int(pick(sol.status))
    return {"initial_chi2": float(pick(sol.initial_cost)), "final_chi2": float(pick(sol.cost)),
            "iterations": int(pick(sol.iterations)), "converged": status == CONVERGED,
            "status": {CONVERGED: "converged", FAILED: "failed"}.get(status, "max_iters")}


def solve_graph(graph, solver):
    """Solve one :class:`~jaxsam.io.G2oGraph`: ``(Solution, compile_s, solve_s)``."""
    from ..horizontal import solve

    return _timed_compiled(solve, graph.problem, graph.values, solver)


def structure_difference(a, b) -> str | None:
    """Why two graphs cannot share a batch (``None`` if they have one structure)."""
    if a.num_poses != b.num_poses or a.num_points != b.num_points:
        return f"{a.num_poses} poses / {a.num_points} points against {b.num_poses} / {b.num_points}"
    if not (np.array_equal(a.pose_ids, b.pose_ids) and np.array_equal(a.point_ids, b.point_ids)):
        return "the vertex ids differ"
    ka = [(g.kind, g.size) for g in a.problem.groups]
    kb = [(g.kind, g.size) for g in b.problem.groups]
    if ka != kb:
        return f"edge groups (kind, count) {ka} against {kb}"
    for ga, gb in zip(a.problem.groups, b.problem.groups):
        for ia, ib in zip(ga.indices, gb.indices):
            if not np.array_equal(np.asarray(ia), np.asarray(ib)):
                return f"their {ga.kind} edges connect other vertices"
    if not (np.array_equal(a.problem.fixed_poses, b.problem.fixed_poses)
            and np.array_equal(a.problem.fixed_points, b.problem.fixed_points)):
        return "they fix other vertices"
    return None


def solve_graphs(graphs, solver):
    """Solve same-structure graphs in one vmapped call: ``(Solution (batched), compile_s, solve_s)``.

    Raises:
        ValueError: two graphs differ in structure (naming both files and the difference).
    """
    import jax

    from ..horizontal import Values, solve_batch, stack_problems

    g0 = graphs[0]
    for g in graphs[1:]:
        why = structure_difference(g0, g)
        if why:
            raise ValueError(f"--batch needs files of one structure: {g.path} differs from "
                             f"{g0.path}: {why}")
    stacked = stack_problems([g.problem for g in graphs])
    values = Values(jax.numpy.stack([g.values.poses for g in graphs]),
                    jax.numpy.stack([g.values.points for g in graphs]))
    return _timed_compiled(solve_batch, stacked, values, solver)


def _read(path, missing):
    from ..io import read_g2o

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        g = read_g2o(path, missing_vertices=missing)
    for w in caught:
        print(f"jaxsam solve: note: {w.message}", file=sys.stderr)
    if g.problem.num_variables == 0 or not g.problem.groups:
        raise ValueError(f"{path}: nothing to solve (no vertices or no edges)")
    return g


def run(args) -> int:
    from ..io import G2oError, write_g2o
    from ..horizontal import Values

    try:
        if args.batch:
            if args.input or args.output:
                raise ValueError("give either IN.g2o [-o OUT.g2o] or --batch FILES (with --out-dir)")
            names = [Path(p).name for p in args.batch]
            if args.out_dir and len(set(names)) != len(names):
                raise ValueError("--out-dir: two inputs have the same file name; outputs would "
                                 "overwrite each other")
            graphs = [_read(p, args.missing_vertices) for p in args.batch]
            solver = make_solver(args.method, args.max_iters, args.linear_solver,
                                 graphs[0].problem)
            print(f"jaxsam solve: {len(graphs)} files, {graphs[0].num_poses} poses, "
                  f"{graphs[0].num_points} points each; method {args.method}", file=sys.stderr)
            sol, compile_s, solve_s = solve_graphs(graphs, solver)
            out_dir = Path(args.out_dir) if args.out_dir else None
            if out_dir is not None:
                out_dir.mkdir(parents=True, exist_ok=True)
            files = []
            for i, g in enumerate(graphs):
                r = {"file": g.path, **_result(sol, i)}
                if out_dir is not None:
                    out = out_dir / Path(g.path).name
                    write_g2o(out, g, Values(sol.values.poses[i], sol.values.points[i]))
                    r["output"] = str(out)
                files.append(r)
            report = {"method": args.method, "batch_size": len(graphs),
                      "linear_solver": type(solver.linear_solver).__name__,
                      "compile_s": compile_s, "solve_s": solve_s, "files": files}
        else:
            if not args.input:
                raise ValueError("no input file (give IN.g2o, or --batch FILES)")
            if args.out_dir:
                raise ValueError("--out-dir is for --batch; use -o OUT.g2o for one file")
            g = _read(args.input, args.missing_vertices)
            solver = make_solver(args.method, args.max_iters, args.linear_solver, g.problem)
            print(f"jaxsam solve: {g.path}: {g.num_poses} poses, {g.num_points} points, "
                  f"{sum(x.size for x in g.problem.groups)} edges; method {args.method}",
                  file=sys.stderr)
            sol, compile_s, solve_s = solve_graph(g, solver)
            report = {"file": g.path, "method": args.method,
                      "linear_solver": type(solver.linear_solver).__name__,
                      **_result(sol), "compile_s": compile_s, "solve_s": solve_s}
            if args.output:
                write_g2o(args.output, g, sol.values)
                report["output"] = args.output
    except (G2oError, ValueError, OSError) as e:
        print(f"jaxsam solve: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(report, indent=2))
    if args.json:
        write_metrics(args.json, report, {k: report[v] for k, v in (("compile_s", "compile_s"), ("run_s", "solve_s")) if v in report})
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="jaxsam solve", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))

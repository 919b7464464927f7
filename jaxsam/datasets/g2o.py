"""Solving g2o graphs: one file in chunks of iterations, a batch of one structure in one call.

The library side of ``jaxsam solve`` (:mod:`jaxsam.experiments.solve` parses arguments and
writes files): :func:`solve_graph`, :func:`solve_chunked` (interruptible long solves),
:func:`solve_graphs` and :func:`structure_difference` (batches), :func:`timed_compiled`
(ahead-of-time compile timed apart from the run), :func:`read_graph` (a g2o file, its
warnings as notes on stderr), :func:`check_outputs` (every output checked before any work),
:class:`ChunkProgress` (stderr lines of a chunked solve).
"""

from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

import numpy as np

__all__ = ["solve_graph", "solve_chunked", "solve_graphs", "structure_difference",
           "timed_compiled", "solution_report", "read_graph", "check_outputs", "ChunkProgress",
           "warm_up", "compile_warm", "traced_damping", "WARMUP_LAMBDA"]


def read_graph(path, missing_vertices: str = "error", init: str | None = None):
    """:func:`jaxsam.io.read_g2o` of ``path``, its warnings printed to stderr as
    ``jaxsam solve: note: ...``.

    Raises:
        ValueError: the file has no vertices or no edges (nothing to solve).
    """
    from ..io import read_g2o

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        g = read_g2o(path, missing_vertices=missing_vertices, init=init)
    for w in caught:
        print(f"jaxsam solve: note: {w.message}", file=sys.stderr)
    if g.problem.num_variables == 0 or not g.problem.groups:
        raise ValueError(f"{path}: nothing to solve (no vertices or no edges)")
    return g


def check_outputs(input=None, output=None, batch=None, out_dir=None, json=None) -> None:
    """``jaxsam solve``'s arguments checked, and every output path checked writable, before
    any work (nothing is written): one ``input`` with ``output``, or a ``batch`` of files
    with ``out_dir``; ``json`` the report.

    Raises:
        ValueError: inconsistent arguments; OutputError: an output that cannot be written.
    """
    from ..io.atomic import check_folder_writable, check_writable

    if batch and (input or output):
        raise ValueError("give either IN.g2o [-o OUT.g2o] or --batch FILES (with --out-dir)")
    if not batch and not input:
        raise ValueError("no input file (give IN.g2o, or --batch FILES)")
    if not batch and out_dir:
        raise ValueError("--out-dir is for --batch; use -o OUT.g2o for one file")
    outs = [p for p in (output, json) if p]
    if len(outs) == 2 and Path(outs[0]).resolve() == Path(outs[1]).resolve():
        raise ValueError(f"-o and --json name the same file {outs[0]}")
    for p in outs:
        check_writable(p)
    if out_dir:
        names = [Path(p).name for p in batch]
        if len(set(names)) != len(names):
            raise ValueError("--out-dir: two inputs have the same file name; outputs would "
                             "overwrite each other")
        check_folder_writable(out_dir, "--out-dir")


class ChunkProgress:
    """``progress`` callback of :func:`solve_chunked`: the compile time once on stderr, then
    a line per chunk at most every ``every`` s."""

    def __init__(self, every: float = 2.0, prefix: str = "jaxsam solve"):
        self.every, self.prefix, self.last = every, prefix, 0.0

    def __call__(self, stage, iterations, cost, elapsed) -> None:
        if stage == "compiled":
            print(f"{self.prefix}: compiled in {elapsed:.2f} s", file=sys.stderr, flush=True)
        elif elapsed - self.last >= self.every:
            self.last = elapsed
            print(f"{self.prefix}: {iterations} iterations, chi2 {cost:.9g}, {elapsed:.1f} s",
                  file=sys.stderr, flush=True)


def timed_compiled(fn, *args, repeat: int = 1, warmup: bool = True):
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


def solution_report(sol, i=None) -> dict:
    """``initial_chi2``, ``final_chi2``, ``iterations``, ``converged``, ``status`` of a solution
    (of batch member ``i``)."""
    def pick(a):
        a = np.asarray(a)
        return a if i is None else a[i]

    from ..horizontal import CONVERGED, FAILED

    status = int(pick(sol.status))
    return {"initial_chi2": float(pick(sol.initial_cost)), "final_chi2": float(pick(sol.cost)),
            "iterations": int(pick(sol.iterations)), "converged": status == CONVERGED,
            "status": {CONVERGED: "converged", FAILED: "failed"}.get(status, "max_iters")}


def solve_graph(graph, solver, chunk_iters: int | None = None):
    """Solve one :class:`~jaxsam.io.G2oGraph`: ``(Solution, compile_s, solve_s)``.

    With ``chunk_iters``, through :func:`solve_chunked`; else one call, timed after a warm-up.
    """
    from ..horizontal import solve

    if chunk_iters is None:
        return timed_compiled(solve, graph.problem, graph.values, solver)
    return solve_chunked(graph.problem, graph.values, solver, chunk_iters)


#: The damping of the warm-up run (:func:`warm_up`): one step of negligible length.
WARMUP_LAMBDA = 1e20


def warm_up(run, solver):
    """Pay a compiled solve's one-time first-execution cost before it is timed.

    XLA:CPU finishes setting up an executable on its first run, whatever the iterations: on
    2026-12-17 (one idle core) about 0.08 s for Intel's sparse solve and 0.16 s for M3500's,
    against 0.035 s and 0.16 s for the whole of the following solves. ``run(solver)`` calls the
    compiled solve; with Levenberg-Marquardt it runs once with ``initial_lambda =``
    :data:`WARMUP_LAMBDA` (one iteration whose step is negligible, result discarded); a
    Gauss-Newton solve is run once in full. Returns the seconds spent (callers count them in
    ``compile_s``: compile and load).
    """
    import dataclasses

    import jax

    t0 = time.perf_counter()
    if hasattr(solver, "initial_lambda"):
        solver = dataclasses.replace(solver, initial_lambda=jax.numpy.asarray(WARMUP_LAMBDA))
    jax.block_until_ready(run(solver))
    return time.perf_counter() - t0


def traced_damping(solver):
    """A Levenberg-Marquardt ``solver`` with ``initial_lambda`` as an array (an input of the
    compiled solve, so another damping does not recompile); other solvers unchanged."""
    import dataclasses

    import jax

    if not hasattr(solver, "initial_lambda"):
        return solver
    return dataclasses.replace(solver, initial_lambda=jax.numpy.asarray(float(solver.initial_lambda)))


def compile_warm(fn, problem, values, solver):
    """``fn(problem, values, solver)`` (not jitted) compiled ahead of time through
    :func:`jaxsam.cache.compile_traced` (a cached rerun skips tracing) and run once by
    :func:`warm_up`: ``(compiled, solver, seconds)``, the solver through
    :func:`traced_damping` (call ``compiled`` with it, or with another solver so converted)."""
    from ..cache import compile_traced

    t0 = time.perf_counter()
    solver = traced_damping(solver)
    compiled = compile_traced(fn, (problem, values, solver))
    warm_up(lambda s: compiled(problem, values, s), solver)
    return compiled, solver, time.perf_counter() - t0


def solve_chunked(problem, values, solver, chunk_iters: int = 10, progress=None):
    """:func:`jaxsam.horizontal.solve` in chunks of ``chunk_iters`` iterations, warm-started.

    One compiled call (the solver with ``max_iters = chunk_iters``) serves every chunk; the
    loop stops when a chunk converges or fails, or after ``solver.max_iters`` iterations in all
    (rounded up to whole chunks). ``compile_s`` includes :func:`warm_up`. Each call runs through :func:`jaxsam.cli.run_interruptibly`:
    under ``jaxsam`` a Ctrl-C ends the run within about a second (exit 130). Gauss-Newton gives the
    same iterates as one call; Levenberg-Marquardt carries its damping from chunk to chunk
    (``Solution.damping``; only Nielsen's ``nu`` restarts).
    ``progress(stage, iterations, cost, seconds)`` is called once with ``"compiled"`` (seconds:
    the compile time) and after every chunk with ``"chunk"`` (seconds since the first chunk).
    Returns ``(Solution, compile_s, solve_s)``, ``iterations`` summed over the chunks.
    """
    import dataclasses

    import equinox as eqx
    import jax

    from ..cli import run_interruptibly
    from ..horizontal import MAX_ITERS, Solution, solve

    if chunk_iters < 1:
        raise ValueError(f"--chunk-iters must be >= 1, got {chunk_iters}")
    chunk = dataclasses.replace(solver, max_iters=min(int(chunk_iters), solver.max_iters))
    compiled, chunk, compile_s = run_interruptibly(
        lambda: compile_warm(solve, problem, values, chunk))
    if progress is not None:
        progress("compiled", 0, float("nan"), compile_s)
    t0 = time.perf_counter()
    total, initial, v = 0, None, values
    damped = hasattr(solver, "initial_lambda")   # LM: the damping carries over chunk to chunk
    while True:
        sol = run_interruptibly(lambda: jax.block_until_ready(compiled(problem, v, chunk)))
        if damped:
            chunk = dataclasses.replace(chunk, initial_lambda=sol.damping)
        total += int(sol.iterations)
        initial = sol.initial_cost if initial is None else initial
        v = sol.values
        if progress is not None:
            progress("chunk", total, float(sol.cost), time.perf_counter() - t0)
        if int(sol.status) != MAX_ITERS or total >= solver.max_iters:
            break
    return (Solution(v, sol.cost, initial, jax.numpy.asarray(total), sol.status, sol.damping), compile_s,
            time.perf_counter() - t0)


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
    """Solve same-structure graphs in one vmapped call: ``(Solution (batched), compile_s, solve_s)``
    (``compile_s`` includes :func:`warm_up`).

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
    import equinox as eqx

    compiled, solver, compile_s = compile_warm(solve_batch, stacked, values, solver)
    t0 = time.perf_counter()
    sol = jax.block_until_ready(compiled(stacked, values, solver))
    return sol, compile_s, time.perf_counter() - t0

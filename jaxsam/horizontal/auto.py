"""Choose the linear solver of the Gauss-Newton / LM step from the problem's structure.

:func:`choose_linear_solver` estimates, for each candidate, the time of one step (one
factorisation and solve, or one CG solve) from flop and memory-traffic counts of the
structure, with per-kernel rates calibrated on this project's 2-core CPU (benchmarks/README.md,
"Sparse direct solver"), and returns the cheapest solver object:

- :class:`~jaxsam.horizontal.linear.DenseCholesky`: ``n^3 / 3`` flops, ``n^2`` memory;
- :class:`~jaxsam.horizontal.structured.ChainSchur`: ``3 S b^2 + b^3 / 3`` flops for ``S``
  chain poses and ``b`` border scalars, plus a sequential scan of ``S`` steps;
- :class:`~jaxsam.horizontal.sparse.SparseCholesky`: its symbolic analysis's flops and
  ``nnz(L)``, plus a fixed cost per batched step of its schedule;
- :class:`~jaxsam.horizontal.iterative.BlockJacobiPCG`: ``~ ITERATIONS`` CG iterations of one
  pass over the Jacobian blocks (loop-closure graphs need hundreds near the optimum).

The structures are computed with NumPy (the ChainSchur and SparseCholesky objects built here
are the ones returned, so nothing is analysed twice). Memory caps rule a candidate out
(``max_bytes``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np

from .cholmod import CholmodCholesky
from .cholmod import available as cholmod_available
from .cholmod import unavailable_reason as cholmod_unavailable_reason
from .iterative import BlockJacobiPCG
from .linear import DenseCholesky
from .sparse import SparseCholesky
from .structured import ChainSchur

__all__ = ["choose_linear_solver", "solver_costs", "SolverCost", "linear_solver_by_name", "make_solver",
           "LINEAR_SOLVERS"]

# rates (seconds), 2-core x86 CPU, XLA CPU backend, float64. Provisional: dense from
# SOLVER-NOTES (n = 600 / 1500 / 3000: 6.5 / 7.5 / 16 GFlop/s), PCG from the g2o_files table,
# sparse from cholespy-relative timings under load; recalibrate idle with
# `benchmarks/bench_sparse.py --steps` (it prints estimate beside measurement).
DENSE_RATE = 8e9         # flop/s of LAPACK potrf + potrs at n ~ 1000-3000
DENSE_ASSEMBLY = 2e-9    # s per entry of the dense n x n matrix (zeros, scatter, diag ops)
SCAN_STEP = 4e-6         # s per ChainSchur scan step (two sweeps)
CHAIN_RATE = 4e9         # flop/s of the Schur complement GEMM + Cholesky
SPARSE_RATE = 1.5e9      # flop/s of batched small-panel LAPACK kernels
SPARSE_STEP = 6e-5       # s per bucket (factor step + two solve steps: gathers, kernels, scatters)
SPARSE_ENTRY = 4e-9      # s per stored / scattered factor entry
PCG_ITERATIONS = 600     # effective CG iterations per LM step: benchmarks/README.md (g2o_files) gives
                         # Intel 0.75 s / 6 steps, Victoria 45 s / 145 steps (~600), M3500 ~5000
PCG_ENTRY = 3e-9         # s per Jacobian-block entry per CG iteration (two passes)
PCG_STEP = 3e-5          # s per CG iteration overhead
CHOLMOD_STEP = 1e-4      # s per CHOLMOD factor + solve call (custom call: copies, pattern check)
CHOLMOD_ENTRY = 1.2e-7   # s per stored entry of tril(H): M3500 (58k entries) 6.8 ms simplicial, idle
DENSE_MAX = 4000         # never dense above this many variables (memory, compile)


class SolverCost(NamedTuple):
    """Estimated cost of one LM step with one linear solver."""

    name: str
    seconds: float
    flops: float
    bytes: float
    solver: object


def _jac_entries(problem) -> float:
    tot = 0.0
    for g in problem.groups:
        D = sum(t.dim for t in g.variable_types)
        tot += g.size * g.dim * D
    return tot


def solver_costs(problem, *, candidates=("dense", "chain", "sparse", "pcg")) -> list:
    """Estimated per-step cost of each candidate (a list of :class:`SolverCost`, cheapest first)."""
    n = problem.num_variables
    out = []
    if "dense" in candidates and n <= DENSE_MAX:
        fl = n ** 3 / 3.0 + 2.0 * n ** 2
        out.append(SolverCost("dense", fl / DENSE_RATE + DENSE_ASSEMBLY * n ** 2, fl, 8.0 * n * n,
                              DenseCholesky()))
    if "chain" in candidates:
        ls = ChainSchur(problem)
        S, b = ls.num_chain, ls.num_border
        fl = 3.0 * S * b * b + b ** 3 / 3.0
        out.append(SolverCost("chain", fl / CHAIN_RATE + SCAN_STEP * S, fl, 8.0 * (3 * S * b + b * b + 18 * S), ls))
    if "sparse" in candidates:
        ls = SparseCholesky(problem)
        entries = float(ls.buf_size + sum(int(c.gidx.size) for ph in ls.phases for c in ph.classes)
                        + sum(int(ph.steps.utgt.size) for ph in ls.phases))
        t = ls.flops / SPARSE_RATE + SPARSE_STEP * ls.num_steps + SPARSE_ENTRY * entries
        out.append(SolverCost("sparse", t, ls.flops, 8.0 * entries, ls))
    if "pcg" in candidates:
        e = _jac_entries(problem)
        t = PCG_ITERATIONS * (PCG_ENTRY * e + PCG_STEP)
        out.append(SolverCost("pcg", t, PCG_ITERATIONS * 4.0 * e, 8.0 * (e + 10 * n), BlockJacobiPCG()))
    return sorted(out, key=lambda c: c.seconds)


SMALL = 200              # variables: dense, no analysis
CHAIN_EASY = 5e7         # flops: a chain + Schur step this cheap is taken without the sparse analysis


def choose_linear_solver(problem, *, max_bytes: float = 4e9, candidates=("dense", "chain", "sparse", "pcg"),
                         cholmod: bool = False):
    """The linear solver with the smallest estimated step time whose memory fits ``max_bytes``.

    Shortcuts (no sparse analysis): ``DenseCholesky`` up to ``SMALL`` variables; ChainSchur
    when its step costs at most ``CHAIN_EASY`` flops (two-vehicle C-SAM, Monte Carlo runs).
    ``cholmod=True`` (the command line) admits :class:`~jaxsam.horizontal.cholmod.CholmodCholesky`
    (an XLA custom call: CPU only, not differentiable in ``logdet``) when it can be built
    (:func:`~jaxsam.horizontal.cholmod.available`); it then replaces the pure-JAX sparse and
    PCG candidates.
    """
    if problem.num_variables <= SMALL and "dense" in candidates:
        return DenseCholesky()
    if "chain" in candidates:
        ls = ChainSchur(problem)
        if 3.0 * ls.num_chain * ls.num_border ** 2 + ls.num_border ** 3 / 3.0 <= CHAIN_EASY:
            return ls
    if cholmod and jax.default_backend() == "cpu" and cholmod_available():
        ls = CholmodCholesky(problem)
        t = CHOLMOD_STEP + CHOLMOD_ENTRY * ls.nnz
        rest = [c for c in solver_costs(problem, candidates=tuple(x for x in candidates if x in ("dense", "chain")))
                if c.bytes <= max_bytes]
        return rest[0].solver if rest and rest[0].seconds < t else ls
    costs = [c for c in solver_costs(problem, candidates=candidates) if c.bytes <= max_bytes]
    if not costs:
        return BlockJacobiPCG()
    return costs[0].solver


LINEAR_SOLVERS = ("auto", "dense", "chain", "sparse", "sparse-unrolled", "cholmod", "pcg")


def linear_solver_by_name(name: str, problem=None, *, dense: bool = True, cholmod: bool = False):
    """A linear solver from its command-line name (``LINEAR_SOLVERS``).

    ``"auto"`` is :func:`choose_linear_solver` (``dense=False`` leaves dense Cholesky out);
    ``"chain"`` and ``"sparse"`` analyse ``problem``'s structure; ``"sparse-unrolled"`` is
    :class:`~jaxsam.horizontal.sparse.SparseCholesky` with ``schedule="unrolled"`` (a faster
    step, a much longer compile: for many solves of one structure); ``"cholmod"``
    :class:`~jaxsam.horizontal.cholmod.CholmodCholesky`; ``cholmod`` is passed to
    :func:`choose_linear_solver`.

    Raises:
        ValueError: an unknown name, or a structured solver asked for without a problem.
    """
    name = "chain" if name == "structured" else name
    if name not in LINEAR_SOLVERS:
        raise ValueError(f"unknown linear solver {name!r} ({', '.join(LINEAR_SOLVERS)})")
    if name in ("auto", "chain", "sparse", "sparse-unrolled", "cholmod") and problem is None:
        raise ValueError(f"the {name} linear solver needs the problem (its structure)")
    if name == "dense":
        return DenseCholesky()
    if name == "pcg":
        return BlockJacobiPCG()
    if name == "chain":
        return ChainSchur(problem)
    if name == "sparse":
        return SparseCholesky(problem)
    if name == "sparse-unrolled":
        return SparseCholesky(problem, schedule="unrolled")
    if name == "cholmod":
        return CholmodCholesky(problem)
    cands = ("dense", "chain", "sparse", "pcg") if dense else ("chain", "sparse", "pcg")
    return choose_linear_solver(problem, candidates=cands, cholmod=cholmod)


def make_solver(method: str = "lm", max_iters: int = 100, linear_solver="auto", problem=None, *,
                dense: bool = True, cache: bool = False, cholmod: bool = False):
    """The nonlinear solver for ``method`` (``"gn"`` or ``"lm"``) with ``max_iters`` and the
    linear solver named ``linear_solver`` (:func:`linear_solver_by_name`) or given as an object.
    ``cache``: keep the linear solver's analysis of ``problem`` in
    :func:`jaxsam.cache.cached_analysis` (the command line does); ``cholmod``: ``"auto"`` may pick
    the CHOLMOD custom-call solver (:func:`choose_linear_solver`; the command line does)."""
    from .solver import GaussNewton, LevenbergMarquardt
    if isinstance(linear_solver, str):
        def build():
            return linear_solver_by_name(linear_solver, problem, dense=dense, cholmod=cholmod)
        if cache and problem is not None:
            from ..cache import cached_analysis
            tag = ("linear_solver_by_name", linear_solver, dense) + (("cholmod", cholmod_available()) if cholmod else ())
            ls = cached_analysis(build, problem, tag=tag)
        else:
            ls = build()
    else:
        ls = linear_solver
    if isinstance(ls, CholmodCholesky) and not cholmod_available():   # registers the custom call
        raise RuntimeError(f"CholmodCholesky: {cholmod_unavailable_reason()}")
    if int(max_iters) < 1:
        raise ValueError(f"--max-iters must be >= 1, got {max_iters}")
    if method == "gn":
        return GaussNewton(max_iters=int(max_iters), linear_solver=ls)
    if method == "lm":
        return LevenbergMarquardt(max_iters=int(max_iters), linear_solver=ls)
    raise ValueError(f"unknown method {method!r} (gn or lm)")

"""The automatic choice of a linear solver from the problem's structure (a cost model)."""

from __future__ import annotations

__all__ = ["choose_linear_solver"]

_DENSE_MAX = 1000           # variables: dense Cholesky below this
_CHAIN_FLOPS_MAX = 5e8      # flops of the chain + Schur step (3 S b^2)


def choose_linear_solver(problem):
    """Dense for small problems, chain + Schur (:class:`ChainSchur`) while its border is
    cheap, else matrix-free PCG."""
    from .iterative import BlockJacobiPCG
    from .linear import DenseCholesky
    from .structured import ChainSchur

    n = problem.num_variables
    if n <= _DENSE_MAX:
        return DenseCholesky()
    ls = ChainSchur(problem)
    if 3.0 * ls.num_chain * ls.num_border ** 2 <= _CHAIN_FLOPS_MAX:
        return ls
    return BlockJacobiPCG()

"""Linear solvers for the Gauss-Newton / Levenberg-Marquardt step: one abstract interface.

Every linear solver subclasses :class:`AbstractLinearSolver` (an ``eqx.Module``), so the
nonlinear loop, the marginals, the adjoint and the tuning code never need to know how the
normal equations are stored:

- ``build(problem, lin) -> system``: normal equations ``H = A^T A``, ``g = A^T r`` from the
  per-factor whitened Jacobian blocks ``lin`` (paper eq. 2-3), fixed variables removed
  (their Jacobian columns zeroed, their diagonal set to 1).
- ``solve(problem, system, damping) -> delta``: ``(H + damping * D) delta = -g``, with ``D``
  the clipped diagonal of ``H`` (Marquardt's scaling); ``damping = 0`` is Gauss-Newton.
- ``solve_rhs(problem, system, rhs) -> H^-1 rhs`` (undamped; fixed variables give 0): for
  implicit differentiation at the optimum.
- ``covariance_columns(problem, system, cols) -> H^-1[:, cols]``: for marginals.
- ``logdet(problem, system) -> log det H`` (fixed variables contribute 0): for the Laplace
  likelihood of the tuning code; reverse-differentiable.

Implementations: :class:`DenseCholesky` (here), ``ChainSchur``
(:mod:`~jaxsam.horizontal.structured`), ``BlockJacobiPCG``
(:mod:`~jaxsam.horizontal.iterative`) and the sparse direct solver
(:mod:`~jaxsam.horizontal.sparse`). Columns come from the problem's
:class:`~jaxsam.horizontal.problem.Layout`.

:class:`DenseCholesky` assembles the dense ``n x n`` matrix with segment sums of the blocks
and factors it with LAPACK's Cholesky: exact, simple, differentiable, and the right choice
for small problems (n up to ~1000). Larger problems want a structured solver.
"""

from __future__ import annotations

import abc
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

__all__ = ["AbstractLinearSolver", "Linearization", "linearize", "variable_columns", "DenseCholesky",
           "DenseSystem", "dense_normal_equations"]


class Linearization(NamedTuple):
    """Per group: whitened residuals ``(k, d)`` and Jacobian blocks ``(k, d, dim)`` per slot."""

    residuals: tuple
    jacobians: tuple


def linearize(problem, values) -> Linearization:
    """Whitened residuals and per-factor Jacobian blocks of every group at ``values``."""
    rs, js = [], []
    for g in problem.groups:
        r, J = g.linearize(values)
        rs.append(r)
        js.append(J)
    return Linearization(tuple(rs), tuple(js))


def variable_columns(problem, slot, idx):
    """Columns of the flat variable vector for variables ``idx`` of type ``slot``: ``(k, dim)``."""
    return problem.layout.columns(slot, idx)


def marquardt_diagonal(diag):
    """Marquardt's damping scale: the diagonal of ``H`` clipped to ``[1e-9, 1e32]``."""
    return jnp.clip(diag, 1e-9, 1e32)


_marquardt_diagonal = marquardt_diagonal


class AbstractLinearSolver(eqx.Module):
    """The interface of every linear solver (see the module docstring)."""

    @abc.abstractmethod
    def build(self, problem, lin: Linearization):
        """Normal equations in this solver's storage."""

    @abc.abstractmethod
    def solve(self, problem, system, damping):
        """``(H + damping * clip(diag H)) delta = -g``; fixed entries 0."""

    @abc.abstractmethod
    def solve_rhs(self, problem, system, rhs):
        """``H^-1 rhs`` (undamped); fixed entries 0."""

    @abc.abstractmethod
    def covariance_columns(self, problem, system, cols):
        """``H^-1[:, cols]`` ``(n, len(cols))``; fixed rows and columns 0."""

    @abc.abstractmethod
    def logdet(self, problem, system):
        """``log det H`` over the free variables."""

    def covariance_blocks(self, problem, system, blocks):
        """Marginal blocks ``H^-1[b_i, b_i]`` for ``blocks`` ``(k, d)`` flat columns: ``(k, d, d)``.

        One factorisation and ``k d`` right-hand sides (:meth:`covariance_columns`); returns
        only the ``k`` blocks.
        """
        blocks = jnp.asarray(blocks)
        k, d = blocks.shape
        C = self.covariance_columns(problem, system, blocks.reshape(-1))   # (n, k d)
        C = C.reshape(problem.num_variables, k, d)
        return C[blocks, jnp.arange(k)[:, None], :]                        # (k, d, d)

    def gradient_and_diagonal(self, system):
        """``(g, diag H)`` of a built system, both ``(n,)`` in flat variable order: the LM
        loop's predicted decrease (gain ratio). Default: the system's ``g`` and ``diag``
        fields; override for a storage without them."""
        return system.g, system.diag


def check_structure(solver, problem):
    """Raise if ``problem``'s sizes are not those ``solver`` (a structured solver with
    ``num_variables`` and ``group_sizes``) was built for."""
    sizes = tuple((g.kind, g.size) for g in problem.groups)
    if problem.num_variables != solver.num_variables or sizes != solver.group_sizes:
        name = type(solver).__name__
        raise ValueError(f"{name}: built for {solver.num_variables} variables and groups "
                         f"{solver.group_sizes}, got {problem.num_variables} and {sizes}: "
                         f"build {name}(problem) for this problem structure")


class DenseSystem(NamedTuple):
    H: jax.Array  # (n, n) with fixed rows/columns replaced by identity
    g: jax.Array  # (n,)


def dense_normal_equations(problem, lin: Linearization) -> DenseSystem:
    """Dense ``H`` (fixed rows/columns identity) and ``g`` (fixed entries 0)."""
    n = problem.num_variables
    free = problem.free_mask()
    H = jnp.zeros((n, n))
    g = jnp.zeros((n,))
    for grp, r, J in zip(problem.groups, lin.residuals, lin.jacobians):
        cols = problem.layout.group_columns(grp)
        Jc = jnp.concatenate(J, 2)
        g = g.at[cols].add(jnp.einsum("kdi,kd->ki", Jc, r))
        H = H.at[cols[:, :, None], cols[:, None, :]].add(jnp.einsum("kdi,kdj->kij", Jc, Jc))
    H = H * free[:, None] * free[None, :] + jnp.diag(1.0 - free)
    return DenseSystem(H, g * free)


def scatter_normal_equations(problem, lin: Linearization, maps, gcols, diag_index, size: int):
    """``H`` into a flat buffer of ``size`` entries by precomputed scatter maps (one per group,
    ``(k, D, D)`` buffer indices of each factor's ``J^T J``; ``gcols`` its ``(k, D)`` columns),
    the diagonal of fixed variables set to 1 (``diag_index``: each variable's diagonal entry),
    and ``g = A^T r`` (fixed entries 0): ``(buf, g)``. Used by the structured and sparse solvers."""
    free = problem.free_mask()
    buf = jnp.zeros((size,), free.dtype)
    g = jnp.zeros((problem.num_variables,), free.dtype)
    for r, J, mp, cols in zip(lin.residuals, lin.jacobians, maps, gcols):
        Jc = jnp.concatenate(J, 2) * free[cols][:, None, :]       # (k, d, D)
        buf = buf.at[mp.reshape(-1)].add(jnp.einsum("kda,kdb->kab", Jc, Jc).reshape(-1))
        g = g.at[cols.reshape(-1)].add(jnp.einsum("kda,kd->ka", Jc, r).reshape(-1))
    return buf.at[diag_index].add(1.0 - free), g * free


class DenseCholesky(AbstractLinearSolver):
    """Dense normal equations and Cholesky: ``O(n^3)``, for small problems and references."""

    def build(self, problem, lin: Linearization) -> DenseSystem:
        return dense_normal_equations(problem, lin)

    def solve(self, problem, system: DenseSystem, damping):
        D = marquardt_diagonal(jnp.diag(system.H))
        A = system.H + damping * jnp.diag(D)
        c = jax.scipy.linalg.cho_factor(A, lower=True)
        return -jax.scipy.linalg.cho_solve(c, system.g) * problem.free_mask()

    def solve_rhs(self, problem, system: DenseSystem, rhs):
        free = problem.free_mask()
        c = jax.scipy.linalg.cho_factor(system.H, lower=True)
        return jax.scipy.linalg.cho_solve(c, rhs * free) * free

    def covariance_columns(self, problem, system: DenseSystem, cols):
        n = problem.num_variables
        E = jnp.zeros((n, cols.shape[0])).at[cols, jnp.arange(cols.shape[0])].set(1.0)
        c = jax.scipy.linalg.cho_factor(system.H, lower=True)
        free = problem.free_mask()
        return jax.scipy.linalg.cho_solve(c, E) * free[:, None] * free[cols][None, :]

    def logdet(self, problem, system: DenseSystem):
        return logdet_spd(system.H)

    def gradient_and_diagonal(self, system: DenseSystem):
        return system.g, jnp.diag(system.H)


@jax.custom_vjp
def logdet_spd(H):
    """``log det H`` of a symmetric positive definite ``H`` by one Cholesky; its reverse mode
    reuses the factor (cotangent ``H^-1``, by ``cho_solve`` against the identity)."""
    L = jnp.linalg.cholesky(H)
    return 2.0 * jnp.sum(jnp.log(jnp.diagonal(L, axis1=-2, axis2=-1)), -1)


def _logdet_fwd(H):
    L = jnp.linalg.cholesky(H)
    return 2.0 * jnp.sum(jnp.log(jnp.diagonal(L, axis1=-2, axis2=-1)), -1), L


def _logdet_bwd(L, g):
    eye = jnp.broadcast_to(jnp.eye(L.shape[-1], dtype=L.dtype), L.shape)
    return (g[..., None, None] * jax.scipy.linalg.cho_solve((L, True), eye),)


logdet_spd.defvjp(_logdet_fwd, _logdet_bwd)

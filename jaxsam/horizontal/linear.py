"""Linear solvers for the Gauss-Newton / Levenberg-Marquardt step.

Each solver is an ``eqx.Module`` with three methods, so the nonlinear solver never needs to
know how the normal equations are stored:

- ``build(problem, lin) -> system``: normal equations ``H = A^T A``, ``g = A^T r`` from the
  per-factor whitened Jacobian blocks ``lin`` (paper eq. 2-3), fixed variables removed.
- ``solve(problem, system, damping) -> delta``: ``(H + damping * D) delta = -g``, with ``D``
  the clipped diagonal of ``H`` (Marquardt's scaling); ``damping = 0`` is Gauss-Newton.
- ``solve_rhs(problem, system, rhs) -> H^-1 rhs`` (undamped; fixed variables give 0): for
  implicit differentiation at the optimum.
- ``covariance_columns(problem, system, cols) -> H^-1[:, cols]``: for marginals.

:class:`DenseCholesky` assembles the dense ``n x n`` matrix with segment sums of the blocks
and factors it with LAPACK's Cholesky: exact, simple, differentiable, and the right choice
for small problems (n up to ~1000). Larger problems want a structured solver.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from .factors import POSE

__all__ = ["Linearization", "linearize", "variable_columns", "DenseCholesky", "DenseSystem"]


class Linearization(NamedTuple):
    """Per group: whitened residuals ``(k, d)`` and Jacobian blocks ``(k, d, dim)`` per slot."""

    residuals: tuple
    jacobians: tuple


def linearize(problem, values) -> Linearization:
    """Whitened residuals and per-factor Jacobian blocks of every group at ``values``."""
    rs, js = [], []
    for g in problem.groups:
        r, J = g.linearize(values.poses, values.points)
        rs.append(r)
        js.append(J)
    return Linearization(tuple(rs), tuple(js))


def variable_columns(problem, slot: str, idx):
    """Columns of the flat variable vector for variables ``idx`` of kind ``slot``: ``(k, dim)``."""
    if slot == POSE:
        return 3 * idx[:, None] + jnp.arange(3)[None, :]
    return 3 * problem.num_poses + 2 * idx[:, None] + jnp.arange(2)[None, :]


def _marquardt_diagonal(diag):
    return jnp.clip(diag, 1e-9, 1e32)


class DenseSystem(NamedTuple):
    H: jax.Array  # (n, n) with fixed rows/columns replaced by identity
    g: jax.Array  # (n,)


class DenseCholesky(eqx.Module):
    """Dense normal equations and Cholesky: ``O(n^3)``, for small problems and references."""

    def build(self, problem, lin: Linearization) -> DenseSystem:
        n = problem.num_variables
        H = jnp.zeros((n, n))
        g = jnp.zeros((n,))
        for grp, r, J in zip(problem.groups, lin.residuals, lin.jacobians):
            cols = [variable_columns(problem, s, idx) for s, idx in zip(grp.slots, grp.indices)]
            for a, (ca, Ja) in enumerate(zip(cols, J)):
                g = g.at[ca].add(jnp.einsum("kdi,kd->ki", Ja, r))
                for b, (cb, Jb) in enumerate(zip(cols, J)):
                    blk = jnp.einsum("kdi,kdj->kij", Ja, Jb)
                    H = H.at[ca[:, :, None], cb[:, None, :]].add(blk)
        free = problem.free_mask()
        H = H * free[:, None] * free[None, :] + jnp.diag(1.0 - free)
        return DenseSystem(H, g * free)

    def solve(self, problem, system: DenseSystem, damping):
        D = _marquardt_diagonal(jnp.diag(system.H))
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

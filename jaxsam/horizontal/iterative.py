"""Matrix-free preconditioned conjugate gradients for the normal equations (paper eq. 3).

For problems whose structure defeats :class:`~jaxsam.horizontal.structured.ChainSchur`
(pose graphs with many loop closures, e.g. Intel or M3500, whose vertex cover of the loop
closures is a border of thousands of scalars), the step is found without forming ``H`` at
all: ``H x = A^T (A x)`` is applied factor group by factor group from the stored
per-factor Jacobian blocks (one gather, two small ``einsum`` s and one scatter-add per
group), and CG is preconditioned with the inverse of the block diagonal of ``H`` (3 x 3 per
pose, 2 x 2 per point, damping included). Each CG iteration costs ``O(factors)`` and has no
sequential dependency along the trajectory, so it is fast on CPU and accelerators alike;
memory is ``O(factors)``.

The solve is inexact: CG stops at ``|r| <= rtol |b|``. Levenberg-Marquardt only accepts steps
that lower the cost, so an inexact step never harms convergence, and with the default
``rtol = 1e-8`` the final iterates match a direct solve to far below the solver's
tolerance. Covariances (:meth:`covariance_columns`) are CG solves too, accurate to ``rtol``.

Uses :func:`jax.scipy.sparse.linalg.cg` (a ``lax.custom_linear_solve``), so the solve is
jit-able, ``vmap``-able and differentiable.

Use::

    sol = solve(problem, init, LevenbergMarquardt(linear_solver=BlockJacobiPCG()))
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from .linear import AbstractLinearSolver, Linearization, logdet_spd
from .variables import Pose2
from .structured import _chol3, _lsolve3, _mm3, _mtm3, _usolve3

__all__ = ["BlockJacobiPCG", "PCGSystem"]


class PCGSystem(NamedTuple):
    """Normal equations kept as factors.

    Attributes:
        jacobians: per group ``(k, d, D)`` whitened Jacobian of the concatenated slots, with
            the columns of fixed variables zeroed.
        g: ``(n,)`` gradient ``A^T r`` (fixed entries 0).
        blocks: per variable type of the layout, ``(count, dim, dim)`` diagonal blocks of
            ``H`` (fixed variables: identity).
        diag: ``(n,)`` diagonal of ``H`` (fixed entries 1).
        pose_sub: ``(N, 3, 3)`` blocks ``H[i, i-1]`` between consecutive pose ids (zero for
            ``preconditioner="block_jacobi"``).
    """

    jacobians: tuple
    g: jax.Array
    blocks: tuple
    diag: jax.Array
    pose_sub: jax.Array

    @property
    def pose_blocks(self):
        return self.blocks[0]

    @property
    def point_blocks(self):
        return self.blocks[1]


def _columns(problem, group):
    return problem.layout.group_columns(group)


def _chol_chain(D, L):
    """Block Cholesky of the block-tridiagonal ``(D, L)``: ``(C, M)`` per block (``lax.scan``)."""

    def fwd(Cp, x):
        Ds, Ls = x
        M = _lsolve3(Cp, Ls.T).T
        C = _chol3(Ds - _mm3(M, M.T))
        return C, (C, M)

    L = L.at[0].set(0.0)
    _, (C, M) = jax.lax.scan(fwd, jnp.eye(3, dtype=D.dtype), (D, L))
    return C, M


def _apply_chain(C, M, r):
    """``T^-1 r`` for the factored block-tridiagonal ``T``; ``r`` ``(S, 3)``."""

    def fwd(wp, x):
        Cs, Ms, rs = x
        w = _lsolve3(Cs, (rs - _mm3(Ms, wp[:, None])[:, 0])[:, None])[:, 0]
        return w, w

    _, W = jax.lax.scan(fwd, jnp.zeros(3, r.dtype), (C, M, r))
    Mnext = jnp.concatenate([M[1:], jnp.zeros((1, 3, 3), M.dtype)], 0)

    def bwd(xn, x):
        Cs, Mn, ws = x
        xs = _usolve3(Cs, (ws - _mtm3(Mn, xn[:, None])[:, 0])[:, None])[:, 0]
        return xs, xs

    _, X = jax.lax.scan(bwd, jnp.zeros(3, r.dtype), (C, Mnext, W), reverse=True)
    return X


class BlockJacobiPCG(AbstractLinearSolver):
    """Conjugate gradients on ``H + damping * diag(H)``, block-diagonal or chain preconditioned.

    Works for any problem (no structure to build: ``BlockJacobiPCG()``).

    Attributes:
        rtol: CG stops when the residual norm is below ``rtol`` times the right-hand side's.
        max_iters: CG iteration cap per solve.
        preconditioner: ``"chain"`` (default): the block-tridiagonal part of ``H`` along
            consecutive pose ids (the odometry chain, a subgraph preconditioner that keeps
            every factor's diagonal blocks, so it is positive definite) factored once per
            step by a block-Cholesky ``lax.scan``, plus the 2 x 2 point blocks;
            ``"block_jacobi"``: the 3 x 3 / 2 x 2 diagonal blocks only (no sequential
            sweep; more CG iterations).
    """

    rtol: float = eqx.field(static=True, default=1e-8)
    max_iters: int = eqx.field(static=True, default=10000)
    preconditioner: str = eqx.field(static=True, default="chain")

    def __check_init__(self):
        if self.preconditioner not in ("chain", "block_jacobi"):
            raise ValueError(f"BlockJacobiPCG: preconditioner must be 'chain' or 'block_jacobi', "
                             f"got {self.preconditioner!r}")
        if not self.rtol > 0 or self.max_iters < 1:
            raise ValueError(f"BlockJacobiPCG: need rtol > 0 and max_iters >= 1, got "
                             f"{self.rtol!r}, {self.max_iters!r}")

    def build(self, problem, lin: Linearization) -> PCGSystem:
        lay = problem.layout
        n, N = problem.num_variables, problem.num_poses
        free = problem.free_mask()
        g = jnp.zeros((n,), free.dtype)
        blocks = [jnp.zeros((c, t.dim, t.dim), free.dtype) for t, c in zip(lay.types, lay.counts)]
        sub = jnp.zeros((N, 3, 3), free.dtype)
        Js = []
        for grp, r, J in zip(problem.groups, lin.residuals, lin.jacobians):
            cols = _columns(problem, grp)
            Jc = jnp.concatenate(J, 2) * free[cols][:, None, :]
            Js.append(Jc)
            g = g.at[cols.reshape(-1)].add(jnp.einsum("kda,kd->ka", Jc, r).reshape(-1))
            offs, off = [], 0
            for t, idx in zip(grp.variable_types, grp.indices):
                offs.append(off)
                Jb = Jc[:, :, off:off + t.dim]
                i = lay.position(t)
                blocks[i] = blocks[i].at[idx].add(jnp.einsum("kda,kdb->kab", Jb, Jb))
                off += t.dim
            if self.preconditioner == "chain":
                ps = [(o, idx) for t, o, idx in zip(grp.variable_types, offs, grp.indices) if t is Pose2]
                for a in range(len(ps)):
                    for b in range(len(ps)):
                        if a == b:   # a slot with itself is a diagonal block (done above)
                            continue
                        (oa, ia), (ob, ib) = ps[a], ps[b]
                        # H[ia, ib] with ia = ib + 1 lands in sub[ia]
                        hit = (ia == ib + 1).astype(Jc.dtype)
                        blk = jnp.einsum("kda,kdb->kab", Jc[:, :, oa:oa + 3], Jc[:, :, ob:ob + 3])
                        sub = sub.at[ia].add(blk * hit[:, None, None])
        out, diag = [], []
        for t, c, o, B in zip(lay.types, lay.counts, lay.offsets, blocks):
            B = B + jax.vmap(jnp.diag)(1.0 - free[o:o + t.dim * c].reshape(c, t.dim))
            out.append(B)
            diag.append(jnp.diagonal(B, axis1=1, axis2=2).reshape(-1))
        return PCGSystem(tuple(Js), g * free, tuple(out), jnp.concatenate(diag), sub)

    def _cg(self, problem, system: PCGSystem, B, damping):
        """``(H + damping * clip(diag H)) X = B`` for ``B`` ``(n, m)``."""
        lay = problem.layout
        N = problem.num_poses
        free = problem.free_mask()
        cols = [_columns(problem, grp) for grp in problem.groups]
        dd = jnp.zeros_like(system.diag) if damping is None else \
            damping * jnp.clip(system.diag, 1e-9, 1e32)
        damped = [Bt + jax.vmap(jnp.diag)(dd[o:o + t.dim * c].reshape(c, t.dim))
                  for t, c, o, Bt in zip(lay.types, lay.counts, lay.offsets, system.blocks)]
        if self.preconditioner == "chain":
            Cc, Mc = _chol_chain(damped[0], system.pose_sub)
        inv = [jnp.linalg.inv(Bt) if c else Bt for Bt, c in zip(damped, lay.counts)]

        def matvec(x):
            y = (1.0 - free) * x + dd * x
            for J, c in zip(system.jacobians, cols):
                Jx = jnp.einsum("kda,ka->kd", J, x[c])
                y = y.at[c.reshape(-1)].add(jnp.einsum("kda,kd->ka", J, Jx).reshape(-1))
            return y

        def precond(x):
            parts = []
            for i, (t, c, o) in enumerate(zip(lay.types, lay.counts, lay.offsets)):
                xt = x[o:o + t.dim * c].reshape(c, t.dim)
                if i == 0 and self.preconditioner == "chain" and N:
                    parts.append(_apply_chain(Cc, Mc, xt).reshape(-1))
                else:
                    parts.append(jnp.einsum("nab,nb->na", inv[i], xt).reshape(-1))
            return jnp.concatenate(parts)

        def one(b):
            x, _ = jax.scipy.sparse.linalg.cg(matvec, b, tol=self.rtol, atol=0.0,
                                              maxiter=self.max_iters, M=precond)
            return x

        return jax.vmap(one, in_axes=1, out_axes=1)(B)

    def logdet(self, problem, system: PCGSystem):
        """``log det H`` by a dense Cholesky of ``H`` assembled from the factors: exact but
        ``O(n^3)`` (CG gives no determinant); use a direct solver for large problems."""
        n = problem.num_variables
        free = problem.free_mask()
        H = jnp.diag(1.0 - free)
        for J, grp in zip(system.jacobians, problem.groups):
            c = _columns(problem, grp)
            H = H.at[c[:, :, None], c[:, None, :]].add(jnp.einsum("kda,kdb->kab", J, J))
        return logdet_spd(H.reshape(n, n))

    def solve(self, problem, system: PCGSystem, damping):
        free = problem.free_mask()
        return -self._cg(problem, system, system.g[:, None], damping)[:, 0] * free

    def solve_rhs(self, problem, system: PCGSystem, rhs):
        free = problem.free_mask()
        return self._cg(problem, system, (rhs * free)[:, None], None)[:, 0] * free

    def covariance_columns(self, problem, system: PCGSystem, cols):
        n, k = problem.num_variables, cols.shape[0]
        free = problem.free_mask()
        E = jnp.zeros((n, k), free.dtype).at[cols, jnp.arange(k)].set(1.0)
        return self._cg(problem, system, E * free[:, None], None) * free[:, None] * free[cols][None, :]

"""Structured linear solve: block-tridiagonal pose chains plus a dense border (paper eq. 3).

Ordered vehicle by vehicle, poses in time order, the Gauss-Newton matrix ``H = A^T A`` of a
SAM problem is block tridiagonal along each odometry chain (3 x 3 blocks) plus a *border*:
the landmarks (2 x 2 blocks), the anchors, and the few poses (rendezvous, loop closures)
that couple chains or non-consecutive poses::

        [ A    E  ]   A: block tridiagonal, S chain poses (3 x 3 blocks D_s, sub-diagonal L_s)
    H = [ E^T  Hbb]   E: (3S, b) chain-border coupling, Hbb: (b, b) border block

:class:`ChainSchur` factors ``A = Lc Lc^T`` with a block Cholesky ``lax.scan`` along the
chain (hand-written 3 x 3 kernels, so XLA fuses each step), carries the border columns as
extra right-hand sides (``W = Lc^-1 E``), forms the dense Schur complement
``Hbb - W^T W`` (one GEMM) and factors it with LAPACK. Time and memory are
``O(S b (b + m))`` for ``m`` right-hand sides: linear in the trajectory for a fixed border.

The structure (which poses form the chain, which variables are border, and where every
scalar of every factor's ``J_a^T J_b`` block lands) depends only on the index arrays, so it
is computed once with NumPy, outside ``jit``, by ``ChainSchur(problem)`` and reused across
iterations, Monte Carlo trials (stacked problems share their indices) and gradients.
Assembly is one gather of the Jacobian blocks into a per-factor ``(k, D, D)`` product and
one scatter-add per factor group into a flat buffer; no ``n x n`` array is formed.

Fixed variables are handled like :class:`~jaxsam.horizontal.linear.DenseCholesky`:
their Jacobian columns are zeroed and their diagonal set to 1, so the step, ``solve_rhs``
and covariances give 0 there.

Use::

    ls = ChainSchur(problem)
    sol = solve(problem, init, LevenbergMarquardt(linear_solver=ls))
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .linear import AbstractLinearSolver, Linearization, check_structure, scatter_normal_equations
from .variables import Pose2

__all__ = ["ChainSchur", "ChainSystem", "chain_structure", "ChainStructure"]


# --- structure (NumPy, outside jit) ---------------------------------------------------

class ChainStructure(NamedTuple):
    """Static layout of the chain + border ordering (NumPy arrays).

    Attributes:
        chain: ``(S,)`` pose ids of the chain, in chain order.
        border_poses: ``(bp,)`` pose ids in the border.
        chain_cols: ``(S, 3)`` flat variable columns of each chain pose.
        border_cols: ``(b,)`` flat variable columns of the border (poses then points).
        breaks: number of places where consecutive chain entries are not coupled.
    """

    chain: np.ndarray
    border_poses: np.ndarray
    chain_cols: np.ndarray
    border_cols: np.ndarray
    breaks: int


def _np_index(idx):
    return np.asarray(idx).astype(np.int64).reshape(-1)


def chain_structure(problem, border_poses=None) -> ChainStructure:
    """Choose the chain and the border of ``problem`` from its index arrays (NumPy).

    Chain edges are pose pairs with consecutive ids coupled by some factor (odometry);
    every other pose-pose coupling (rendezvous, loop closures, anchors) needs one end in the
    border, chosen greedily by degree (a vertex cover). All points are border.

    Args:
        border_poses: optional pose ids forced into the border.
    """
    N = problem.num_poses
    pairs = []
    for g in problem.groups:
        pose_slots = [_np_index(idx) for t, idx in zip(g.variable_types, g.indices) if t is Pose2]
        for a in range(len(pose_slots)):
            for b in range(a + 1, len(pose_slots)):
                pa, pb = pose_slots[a], pose_slots[b]
                keep = pa != pb
                pairs.append(np.stack([np.minimum(pa, pb)[keep], np.maximum(pa, pb)[keep]], 1))
    pairs = np.unique(np.concatenate(pairs, 0), axis=0) if pairs else np.zeros((0, 2), np.int64)
    extra = pairs[pairs[:, 1] - pairs[:, 0] != 1]
    in_border = np.zeros(N, bool)
    if border_poses is not None:
        in_border[_np_index(border_poses)] = True
    if extra.size:
        deg = np.bincount(extra.reshape(-1), minlength=N)
        order = np.argsort(-np.maximum(deg[extra[:, 0]], deg[extra[:, 1]]), kind="stable")
        for a, b in extra[order]:
            if in_border[a] or in_border[b]:
                continue
            in_border[a if deg[a] >= deg[b] else b] = True
    chain = np.nonzero(~in_border)[0]
    bposes = np.nonzero(in_border)[0]
    # consecutive chain entries coupled? (only for the report; zero blocks are harmless)
    pos = np.full(N, -1)
    pos[chain] = np.arange(chain.size)
    cp = pairs[(pos[pairs[:, 0]] >= 0) & (pos[pairs[:, 1]] >= 0)]
    linked = np.zeros(max(chain.size, 1), bool)
    adj = cp[np.abs(pos[cp[:, 0]] - pos[cp[:, 1]]) == 1]
    linked[np.maximum(pos[adj[:, 0]], pos[adj[:, 1]])] = True
    breaks = int(chain.size - 1 - linked[1:chain.size].sum()) if chain.size else 0
    lay = problem.layout
    chain_cols = lay.columns(Pose2, chain, np)
    # border: its poses, then every non-pose variable (points and other types)
    border_cols = np.concatenate([lay.columns(Pose2, bposes, np).reshape(-1),
                                  np.arange(lay.offsets[1], lay.num_variables)])
    return ChainStructure(chain, bposes, chain_cols, border_cols.astype(np.int64), breaks)


def _group_columns(problem, g):
    """``(k, D)`` flat variable columns of each factor's concatenated slots (NumPy; the layout's)."""
    return problem.layout.group_columns(g, np)


# --- batched 3 x 3 kernels (elementwise, so XLA fuses them inside the scan) -------------

def _chol3(A):
    a00, a10, a11 = A[..., 0, 0], A[..., 1, 0], A[..., 1, 1]
    a20, a21, a22 = A[..., 2, 0], A[..., 2, 1], A[..., 2, 2]
    l00 = jnp.sqrt(a00)
    l10 = a10 / l00
    l20 = a20 / l00
    l11 = jnp.sqrt(a11 - l10 * l10)
    l21 = (a21 - l20 * l10) / l11
    l22 = jnp.sqrt(a22 - l20 * l20 - l21 * l21)
    z = jnp.zeros_like(l00)
    return jnp.stack([jnp.stack([l00, z, z], -1), jnp.stack([l10, l11, z], -1),
                      jnp.stack([l20, l21, l22], -1)], -2)


def _lsolve3(C, B):
    """``C^-1 B`` for lower-triangular ``C`` ``(3, 3)`` and ``B`` ``(3, m)``."""
    x0 = B[0] / C[0, 0]
    x1 = (B[1] - C[1, 0] * x0) / C[1, 1]
    x2 = (B[2] - C[2, 0] * x0 - C[2, 1] * x1) / C[2, 2]
    return jnp.stack([x0, x1, x2])


def _usolve3(C, B):
    """``C^-T B`` for lower-triangular ``C``."""
    x2 = B[2] / C[2, 2]
    x1 = (B[1] - C[2, 1] * x2) / C[1, 1]
    x0 = (B[0] - C[1, 0] * x1 - C[2, 0] * x2) / C[0, 0]
    return jnp.stack([x0, x1, x2])


def _mm3(M, B):
    """``M B`` for ``M`` ``(3, 3)``, ``B`` ``(3, m)`` as fused multiply-adds."""
    return M[:, 0:1] * B[0:1] + M[:, 1:2] * B[1:2] + M[:, 2:3] * B[2:3]


def _mtm3(M, B):
    """``M^T B``."""
    return M[0:1, :].T * B[0:1] + M[1:2, :].T * B[1:2] + M[2:3, :].T * B[2:3]


def _chain_border_solve(D, L, E, Hbb, Rc, Rb, unroll):
    """Solve ``[[A, E], [E^T, Hbb]] [xc; xb] = [Rc; Rb]`` with ``A`` block tridiagonal.

    ``D`` ``(S,3,3)`` diagonal blocks, ``L`` ``(S,3,3)`` with ``L[s] = A[s, s-1]`` (``L[0]``
    unused), ``E`` ``(S,3,b)``, ``Hbb`` ``(b,b)``, ``Rc`` ``(S,3,m)``, ``Rb`` ``(b,m)``.
    """
    S, b, m = E.shape[0], E.shape[2], Rc.shape[2]
    if S == 0:
        c = jax.scipy.linalg.cho_factor(Hbb, lower=True)
        return Rc, jax.scipy.linalg.cho_solve(c, Rb)
    ER = jnp.concatenate([E, Rc], 2)  # (S, 3, b + m)

    def fwd(carry, x):
        Cp, Wp = carry
        Ds, Ls, ERs = x
        M = _lsolve3(Cp, Ls.T).T          # L_s C_{s-1}^-T
        C = _chol3(Ds - _mm3(M, M.T))
        W = _lsolve3(C, ERs - _mm3(M, Wp))
        return (C, W), (C, M, W)

    L = L.at[0].set(0.0)
    init = (jnp.eye(3, dtype=D.dtype), jnp.zeros((3, b + m), D.dtype))
    _, (C, M, W) = jax.lax.scan(fwd, init, (D, L, ER), unroll=unroll)
    Wb, Y = W[:, :, :b], W[:, :, b:]
    if b:
        Wf = Wb.reshape(3 * S, b)
        Sbb = Hbb - Wf.T @ Wf
        rb = Rb - Wf.T @ Y.reshape(3 * S, m)
        xb = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(Sbb, lower=True), rb)
        Z = Y - jnp.einsum("sib,bm->sim", Wb, xb)
    else:
        xb = Rb
        Z = Y
    Mnext = jnp.concatenate([M[1:], jnp.zeros((1, 3, 3), M.dtype)], 0)

    def bwd(xn, x):
        Cs, Mn, Zs = x
        xs = _usolve3(Cs, Zs - _mtm3(Mn, xn))
        return xs, xs

    _, xc = jax.lax.scan(bwd, jnp.zeros((3, m), D.dtype), (C, Mnext, Z), reverse=True, unroll=unroll)
    return xc, xb


def _chain_border_logdet(D, L, E, Hbb, unroll):
    """``log det [[A, E], [E^T, Hbb]]`` with ``A`` block tridiagonal (see
    :func:`_chain_border_solve`): ``2 sum log diag C_s + log det (Hbb - W^T W)``."""
    S, b = E.shape[0], E.shape[2]
    if S == 0:
        return 2.0 * jnp.sum(jnp.log(jnp.diag(jnp.linalg.cholesky(Hbb))))

    def fwd(carry, x):
        Cp, Wp = carry
        Ds, Ls, Es = x
        M = _lsolve3(Cp, Ls.T).T
        C = _chol3(Ds - _mm3(M, M.T))
        W = _lsolve3(C, Es - _mm3(M, Wp))
        return (C, W), (jnp.diagonal(C), W)

    L = L.at[0].set(0.0)
    init = (jnp.eye(3, dtype=D.dtype), jnp.zeros((3, b), D.dtype))
    _, (dC, W) = jax.lax.scan(fwd, init, (D, L, E), unroll=unroll)
    out = 2.0 * jnp.sum(jnp.log(dC))
    if b:
        Wf = W.reshape(3 * S, b)
        out = out + 2.0 * jnp.sum(jnp.log(jnp.diag(jnp.linalg.cholesky(Hbb - Wf.T @ Wf))))
    return out


# --- the solver object ------------------------------------------------------------------

class ChainSystem(NamedTuple):
    """Normal equations in chain + border storage.

    Attributes:
        D: ``(S, 3, 3)`` chain diagonal blocks; L: ``(S, 3, 3)`` sub-diagonal blocks
            ``H[s, s-1]``; E: ``(S, 3, b)`` chain-border coupling; Hbb: ``(b, b)`` border block;
        g: ``(n,)`` gradient ``A^T r`` in flat variable order (fixed entries 0);
        diag: ``(n,)`` diagonal of ``H`` in flat variable order (fixed entries 1).
    """

    D: jax.Array
    L: jax.Array
    E: jax.Array
    Hbb: jax.Array
    g: jax.Array
    diag: jax.Array


class ChainSchur(AbstractLinearSolver):
    """Block-tridiagonal chain elimination + dense Schur complement of the border.

    Exact (a direct factorisation), jit/vmap/grad-able. Build it once per problem
    structure: ``ChainSchur(problem)``; it works for every problem with the same factor
    index arrays (e.g. all Monte Carlo trials of a scenario, or a stacked batch).

    Good when the border (landmarks, anchors, loop-closure poses) is small, up to ~1000
    scalars: cost per iteration ``~ S * 9 * b + b^3 / 3``.

    Attributes:
        num_chain, num_border: chain poses ``S`` and border scalars ``b``.
        num_border_poses, breaks: poses in the border, chain breaks (see
            :func:`chain_structure`).
        unroll: ``lax.scan`` unroll factor of the chain sweeps.
    """

    num_variables: int = eqx.field(static=True)
    num_chain: int = eqx.field(static=True)
    num_border: int = eqx.field(static=True)
    group_sizes: tuple = eqx.field(static=True)
    unroll: int = eqx.field(static=True)
    num_border_poses: int = eqx.field(static=True)
    breaks: int = eqx.field(static=True)
    maps: tuple          # per group (k, D, D) int32: storage index of each J^T J entry
    gcols: tuple         # per group (k, D) int32: flat variable columns
    diag_index: jax.Array  # (n,) storage index of each variable's diagonal
    chain_cols: jax.Array  # (S, 3)
    border_cols: jax.Array  # (b,)

    def __init__(self, problem, *, border_poses=None, unroll: int = 1):
        st = chain_structure(problem, border_poses)
        N, n = problem.num_poses, problem.num_variables
        S, b = st.chain.size, st.border_cols.size
        is_chain = np.zeros(n, bool)
        pos = np.zeros(n, np.int64)
        blk = np.zeros(n, np.int64)
        bidx = np.zeros(n, np.int64)
        is_chain[st.chain_cols.reshape(-1)] = True
        pos[st.chain_cols.reshape(-1)] = np.repeat(np.arange(S), 3)
        blk[st.chain_cols.reshape(-1)] = np.tile(np.arange(3), S)
        bidx[st.border_cols] = np.arange(b)
        offL, offE = 9 * S, 18 * S
        offH = offE + 3 * S * b
        trash = offH + b * b
        maps, gcols, sizes = [], [], []
        for g in problem.groups:
            cols = _group_columns(problem, g)
            ca, cb = cols[:, :, None], cols[:, None, :]
            cha, chb = is_chain[ca], is_chain[cb]
            sa, sb, ia, ib = pos[ca], pos[cb], blk[ca], blk[cb]
            ba, bb = bidx[ca], bidx[cb]
            both = cha & chb
            if np.any(both & (np.abs(sa - sb) > 1)):
                raise ValueError("ChainSchur: internal error, a factor couples non-adjacent chain poses")
            idx = np.full(np.broadcast_shapes(ca.shape, cb.shape), trash, np.int64)
            idx = np.where(both & (sa == sb), sa * 9 + ia * 3 + ib, idx)
            idx = np.where(both & (sa == sb + 1), offL + sa * 9 + ia * 3 + ib, idx)
            idx = np.where(cha & ~chb, offE + sa * 3 * b + ia * b + bb, idx)
            idx = np.where(~cha & ~chb, offH + ba * b + bb, idx)
            if trash >= np.iinfo(np.int32).max:
                raise ValueError("ChainSchur: border too large for int32 storage; use a smaller border")
            maps.append(jnp.asarray(idx.astype(np.int32)))
            gcols.append(jnp.asarray(cols.astype(np.int32)))
            sizes.append((g.kind, cols.shape[0]))
        diag = np.where(is_chain, pos * 9 + blk * 4, offH + bidx * (b + 1))
        self.num_variables, self.num_chain, self.num_border = n, S, b
        self.group_sizes = tuple(sizes)
        self.unroll = int(unroll)
        self.num_border_poses, self.breaks = int(st.border_poses.size), st.breaks
        self.maps, self.gcols = tuple(maps), tuple(gcols)
        self.diag_index = jnp.asarray(diag.astype(np.int32))
        self.chain_cols = jnp.asarray(st.chain_cols.astype(np.int32))
        self.border_cols = jnp.asarray(st.border_cols.astype(np.int32))

    def build(self, problem, lin: Linearization) -> ChainSystem:
        check_structure(self, problem)
        S, b = self.num_chain, self.num_border
        buf, g = scatter_normal_equations(problem, lin, self.maps, self.gcols, self.diag_index,
                                          18 * S + 3 * S * b + b * b + 1)
        D = buf[:9 * S].reshape(S, 3, 3)
        L = buf[9 * S:18 * S].reshape(S, 3, 3)
        E = buf[18 * S:18 * S + 3 * S * b].reshape(S, 3, b)
        Hbb = buf[18 * S + 3 * S * b:-1].reshape(b, b)
        return ChainSystem(D, L, E, Hbb, g, buf[self.diag_index])

    def solve_matrix(self, system: ChainSystem, R, damping=None):
        """``(H + damping * clip(diag H)) X = R`` for ``R`` ``(n, m)`` in flat order."""
        D, Hbb = system.D, system.Hbb
        if damping is not None:
            dd = damping * jnp.clip(system.diag, 1e-9, 1e32)
            D = D + jax.vmap(jnp.diag)(dd[self.chain_cols])
            Hbb = Hbb + jnp.diag(dd[self.border_cols])
        Rc, Rb = R[self.chain_cols], R[self.border_cols]
        xc, xb = _chain_border_solve(D, system.L, system.E, Hbb, Rc, Rb, self.unroll)
        X = jnp.zeros_like(R)
        return X.at[self.chain_cols].set(xc).at[self.border_cols].set(xb)

    def solve(self, problem, system: ChainSystem, damping):
        free = problem.free_mask()
        return -self.solve_matrix(system, system.g[:, None], damping)[:, 0] * free

    def solve_rhs(self, problem, system: ChainSystem, rhs):
        free = problem.free_mask()
        return self.solve_matrix(system, (rhs * free)[:, None])[:, 0] * free

    def logdet(self, problem, system: ChainSystem):
        """``log det H``: the chain's block-Cholesky diagonal plus the Schur complement's."""
        return _chain_border_logdet(system.D, system.L, system.E, system.Hbb, self.unroll)

    def covariance_columns(self, problem, system: ChainSystem, cols):
        n, k = self.num_variables, cols.shape[0]
        free = problem.free_mask()
        E = jnp.zeros((n, k), free.dtype).at[cols, jnp.arange(k)].set(1.0)
        return self.solve_matrix(system, E * free[:, None]) * free[:, None] * free[cols][None, :]

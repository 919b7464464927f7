"""Sparse direct solve through CHOLMOD (SuiteSparse) on the host: the fastest CPU step.

:class:`CholmodCholesky` keeps the normal matrix as the data array of the lower triangle of
``H`` in compressed-column (CSC) storage, assembled in JAX by the same precomputed scatter
maps as :class:`~jaxsam.horizontal.sparse.SparseCholesky`. Each factorisation is a
``jax.pure_callback`` into CHOLMOD (via ``scikit-sparse``): the fill-reducing ordering and
symbolic analysis (AMD) are computed once per structure, each call is a numeric
refactorisation (``cholesky_inplace``) and the solves.

Why beside the pure-JAX :class:`~jaxsam.horizontal.sparse.SparseCholesky`: on M3500 (10,500
scalars) CHOLMOD's AMD ordering gives ``nnz(L)`` 190k against the nested dissection's 455k,
and its simplicial numeric factorisation takes ~7 ms against ~30 ms for the scan schedule
(benchmarks/README.md, ninth session). What it gives up:

- host only (CPU); under ``vmap`` the problems are factored one after another
  (``vmap_method="sequential"``);
- reverse-mode derivatives of solves (``solve``, ``solve_rhs``, covariances) are exact, by a
  custom VJP of ``x = H^-1 b`` (one more solve); ``logdet`` is not differentiable here
  (its gradient needs the selected inverse): use ``SparseCholesky`` or ``DenseCholesky``
  for Laplace losses; forward mode (``jax.jvp``) is not available;
- an executable holding a host callback is not written to JAX's persistent compilation
  cache, so every process compiles the loop (short: no factorisation kernels).

A matrix that is not positive definite (an undamped step on a singular system) gives NaN,
as dense Cholesky does, which the LM loop rejects.

Requires ``scikit-sparse`` (``pip install 'jaxsam[cholmod]'``; it builds against the system
SuiteSparse, e.g. Debian's ``libsuitesparse-dev``). :func:`available` tells.
"""

from __future__ import annotations

import hashlib

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .linear import AbstractLinearSolver, Linearization, scatter_normal_equations
from .sparse import SparseSystem
from .structured import _group_columns

__all__ = ["CholmodCholesky", "available"]


def available() -> bool:
    """Whether ``scikit-sparse`` (CHOLMOD) can be imported."""
    try:
        import sksparse.cholmod  # noqa: F401
    except Exception:   # ImportError, or a build against another SuiteSparse
        return False
    return True


class _Pattern:
    """The CSC pattern of ``tril(H)`` (host side): hashable by content, so it can be a static
    field, and picklable (the CHOLMOD symbolic factor is rebuilt on first use)."""

    def __init__(self, n, indptr, indices):
        self.n, self.indptr, self.indices = int(n), indptr.astype(np.int32), indices.astype(np.int32)
        h = hashlib.sha1(np.int64(n).tobytes())
        h.update(self.indptr.tobytes())
        h.update(self.indices.tobytes())
        self.key = h.hexdigest()

    def __hash__(self):
        return hash(self.key)

    def __eq__(self, other):
        return isinstance(other, _Pattern) and other.key == self.key

    def __getstate__(self):
        return {"n": self.n, "indptr": self.indptr, "indices": self.indices, "key": self.key}

    def __setstate__(self, state):
        self.__dict__.update(state)


_SYMBOLIC: dict = {}     # pattern key -> CHOLMOD Factor (symbolic analysis, refactored in place)


def _factor(pat: _Pattern, data):
    """CHOLMOD numeric factorisation of the matrix ``data`` on ``pat``: ``(Factor, log det)``,
    ``None`` if it is not positive definite."""
    import scipy.sparse as sp
    from sksparse.cholmod import CholmodNotPositiveDefiniteError, analyze

    A = sp.csc_matrix((np.asarray(data[:-1], np.float64), pat.indices, pat.indptr), (pat.n, pat.n))
    F = _SYMBOLIC.get(pat.key)
    if F is None:
        F = _SYMBOLIC[pat.key] = analyze(A, mode="simplicial", ordering_method="amd")
    if not np.all(np.isfinite(A.data)):
        return None
    try:
        F.cholesky_inplace(A)
    except CholmodNotPositiveDefiniteError:
        return None
    with np.errstate(all="ignore"):
        ld = F.logdet()              # simplicial LDL^T: sum log D, not finite unless D > 0
    return (F, ld) if np.isfinite(ld) else None


def _host_solve(pat):
    def f(data, rhs):
        Fl = _factor(pat, data)
        if Fl is None:               # not positive definite: NaN, as dense Cholesky gives
            return np.full(rhs.shape, np.nan, rhs.dtype), np.asarray(np.nan, rhs.dtype)
        x = Fl[0](np.asarray(rhs, np.float64))
        return np.asarray(x, rhs.dtype).reshape(rhs.shape), np.asarray(Fl[1], rhs.dtype)
    return f


def _callback(pat, data, rhs):
    out = (jax.ShapeDtypeStruct(rhs.shape, rhs.dtype), jax.ShapeDtypeStruct((), rhs.dtype))
    return jax.pure_callback(_host_solve(pat), out, data, rhs, vmap_method="sequential")


@jax.custom_vjp
def _solve(pat_box, data, rhs):
    return _callback(pat_box.pat, data, rhs)[0]


def _solve_fwd(pat_box, data, rhs):
    x = _callback(pat_box.pat, data, rhs)[0]
    return x, (pat_box, data, x)


def _solve_bwd(res, xbar):
    pat_box, data, x = res
    lam = _callback(pat_box.pat, data, xbar)[0]          # H^-1 xbar (H symmetric)
    rows, cols = pat_box.rows, pat_box.cols              # (nnz,) each stored entry (a, b), a >= b
    lx = lam.reshape(lam.shape[0], -1)
    xx = x.reshape(x.shape[0], -1)
    off = jnp.sum(lx[rows] * xx[cols] + lx[cols] * xx[rows], axis=1)
    dd = jnp.where(rows == cols, 0.5 * off, off)
    return None, -jnp.concatenate([dd, jnp.zeros((1,), dd.dtype)]), lam


_solve.defvjp(_solve_fwd, _solve_bwd)


class _PatBox(eqx.Module):
    """The pattern (static) and its row / column of each stored entry (arrays, for the VJP)."""

    pat: _Pattern = eqx.field(static=True)
    rows: jax.Array
    cols: jax.Array


@jax.custom_vjp
def _logdet(pat_box, data):
    return _callback(pat_box.pat, data, jnp.zeros((pat_box.pat.n,), data.dtype))[1]


def _logdet_fwd(pat_box, data):
    return _logdet(pat_box, data), None


def _logdet_bwd(res, g):
    raise NotImplementedError("CholmodCholesky.logdet is not differentiable (it needs the selected "
                              "inverse of H): use SparseCholesky or DenseCholesky for gradients of log det")


_logdet.defvjp(_logdet_fwd, _logdet_bwd)


class CholmodCholesky(AbstractLinearSolver):
    """Sparse Cholesky of the normal equations by CHOLMOD (host callback; see the module).

    Build once per problem structure: ``CholmodCholesky(problem)`` (NumPy: the pattern of
    ``tril(H)`` and the scatter maps; CHOLMOD's AMD analysis runs on the first
    factorisation). Fixed variables as in :class:`~jaxsam.horizontal.linear.DenseCholesky`.

    Attributes:
        num_variables: ``n``; nnz: stored entries of ``tril(H)``.

    Raises:
        ImportError: ``scikit-sparse`` is not installed (:func:`available`).
    """

    num_variables: int = eqx.field(static=True)
    group_sizes: tuple = eqx.field(static=True)
    nnz: int = eqx.field(static=True)
    box: _PatBox
    maps: tuple            # per group (k, D, D) int32: data index of each J^T J entry (upper: trash)
    gcols: tuple           # per group (k, D) int32: flat variable columns
    diag_index: jax.Array  # (n,) data index of each variable's diagonal

    def __init__(self, problem):
        if not available():
            raise ImportError("CholmodCholesky needs scikit-sparse (pip install 'jaxsam[cholmod]', "
                              "with SuiteSparse's headers installed, e.g. apt install libsuitesparse-dev)")
        n = problem.num_variables
        gcols = [_group_columns(problem, g).astype(np.int64) for g in problem.groups]
        a_all, b_all = [np.arange(n)], [np.arange(n)]      # the diagonal is always stored
        for cols in gcols:
            a = np.broadcast_to(cols[:, :, None], (cols.shape[0],) + (cols.shape[1],) * 2)
            b = np.broadcast_to(cols[:, None, :], a.shape)
            low = a >= b
            a_all.append(a[low])
            b_all.append(b[low])
        a, b = np.concatenate(a_all), np.concatenate(b_all)
        keys = np.unique(b * n + a)                          # CSC order: by column, then row
        rows, cols = keys % n, keys // n
        indptr = np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=n))])
        nnz = keys.size
        TRASH = nnz

        def target(a, b):
            lo, hi = np.maximum(a, b), np.minimum(a, b)
            idx = np.searchsorted(keys, hi * n + lo)
            return np.where(a >= b, idx, TRASH)

        maps, sizes = [], []
        for g, c in zip(problem.groups, gcols):
            A = np.broadcast_to(c[:, :, None], (c.shape[0],) + (c.shape[1],) * 2)
            B = np.broadcast_to(c[:, None, :], A.shape)
            maps.append(jax.device_put(target(A, B).astype(np.int32)))
            sizes.append((g.kind, c.shape[0]))
        pat = _Pattern(n, indptr, rows)
        self.num_variables, self.group_sizes, self.nnz = n, tuple(sizes), int(nnz)
        self.box = _PatBox(pat, jax.device_put(rows.astype(np.int32)), jax.device_put(cols.astype(np.int32)))
        self.maps = tuple(maps)
        self.gcols = tuple(jax.device_put(c.astype(np.int32)) for c in gcols)
        self.diag_index = jax.device_put(target(np.arange(n), np.arange(n)).astype(np.int32))

    def _check(self, problem):
        sizes = tuple((g.kind, g.size) for g in problem.groups)
        if problem.num_variables != self.num_variables or sizes != self.group_sizes:
            raise ValueError(f"CholmodCholesky: built for {self.num_variables} variables and groups "
                             f"{self.group_sizes}, got {problem.num_variables} and {sizes}: "
                             "build CholmodCholesky(problem) for this problem structure")

    def build(self, problem, lin: Linearization) -> SparseSystem:
        """``tril(H)``'s CSC data (then a trash slot), ``g`` and ``diag H``."""
        self._check(problem)
        buf, g = scatter_normal_equations(problem, lin, self.maps, self.gcols, self.diag_index, self.nnz + 1)
        return SparseSystem(buf, g, buf[self.diag_index])

    def solve(self, problem, system: SparseSystem, damping):
        free = problem.free_mask()
        data = system.buf.at[self.diag_index].add(damping * jnp.clip(system.diag, 1e-9, 1e32))
        return -_solve(self.box, data, system.g) * free

    def solve_rhs(self, problem, system: SparseSystem, rhs):
        free = problem.free_mask()
        return _solve(self.box, system.buf, rhs * free) * free

    def covariance_columns(self, problem, system: SparseSystem, cols):
        n, k = self.num_variables, cols.shape[0]
        free = problem.free_mask()
        E = jnp.zeros((n, k), free.dtype).at[cols, jnp.arange(k)].set(1.0)
        X = _solve(self.box, system.buf, E * free[:, None])
        return X * free[:, None] * free[cols][None, :]

    def covariance_blocks(self, problem, system: SparseSystem, blocks):
        """Marginal blocks ``H^-1[b_i, b_i]`` for ``blocks`` ``(k, d)`` flat columns: ``(k, d, d)``."""
        blocks = jnp.asarray(blocks)
        k, d = blocks.shape
        C = self.covariance_columns(problem, system, blocks.reshape(-1)).reshape(self.num_variables, k, d)
        return C[blocks, jnp.arange(k)[:, None], :]

    def logdet(self, problem, system: SparseSystem):
        """``log det H`` (fixed variables contribute 0); not differentiable (see the module)."""
        return _logdet(self.box, system.buf)

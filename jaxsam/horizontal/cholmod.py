"""Sparse direct solve through CHOLMOD (SuiteSparse) as an XLA custom call: the fastest CPU step.

:class:`CholmodCholesky` keeps the normal matrix as the data array of the lower triangle of
``H`` in compressed-column (CSC) storage, assembled in JAX by precomputed scatter maps as
:class:`~jaxsam.horizontal.sparse.SparseCholesky` does. Each factorisation is one XLA FFI
custom call, ``jaxsam_cholmod`` (``_cholmod_ffi.cc``, 150 lines of C++ against CHOLMOD): the
AMD ordering and symbolic analysis are computed once per pattern in the process, each call is
a numeric refactorisation (simplicial ``LDL^T``) and the solves.

Why beside the pure-JAX :class:`~jaxsam.horizontal.sparse.SparseCholesky`: on M3500 (10,500
scalars) AMD stores ``nnz(L)`` 190k against the nested dissection's 455k, and CHOLMOD's
numeric factorisation takes ~7 ms against ~30 ms for the scan schedule (benchmarks/README.md,
ninth session). Why a custom call and not a ``jax.pure_callback``: an executable with a
Python callback is never written to JAX's persistent compilation cache (a rerun recompiles,
2.3 s on M3500); a named FFI target is, like LAPACK's. What it gives up:

- CPU only; under ``vmap`` the problems are factored one after another
  (``vmap_method="sequential"``);
- reverse-mode derivatives of solves (``solve``, ``solve_rhs``, covariances) are exact, by a
  custom VJP of ``x = H^-1 b`` (one more solve); ``logdet`` is not differentiable here (its
  gradient needs the selected inverse): use ``SparseCholesky`` or ``DenseCholesky`` for
  Laplace losses; forward mode (``jax.jvp``) is not available.

A matrix that is not positive definite (an undamped step on a singular system) gives NaN, as
dense Cholesky does, which the LM loop rejects.

The shared library is compiled at first use with the system C++ compiler against the system
SuiteSparse (Debian: ``apt install g++ libsuitesparse-dev``; ``JAXSAM_SUITESPARSE_INCLUDE``
names another folder holding ``cholmod.h``) into
``$JAXSAM_CACHE_DIR/ffi`` (else a temporary folder) and loaded with ``ctypes``;
:func:`available` tells whether that worked (the reason: :func:`unavailable_reason`).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .linear import AbstractLinearSolver, Linearization, check_structure, scatter_normal_equations
from .sparse import SparseSystem
from .structured import _group_columns

__all__ = ["CholmodCholesky", "available", "unavailable_reason"]

_TARGET = "jaxsam_cholmod"
_SOURCE = Path(__file__).with_name("_cholmod_ffi.cc")
_STATE: dict = {}        # "ok": bool, "why": str, "lib": the loaded library


def _library_folder() -> Path:
    from ..cache import cache_dir

    base = cache_dir()
    return (base / "ffi") if base is not None else Path(tempfile.gettempdir()) / f"jaxsam-ffi-{os.getuid()}"


def _build() -> Path:
    """Compile ``_cholmod_ffi.cc`` (once per source, JAX version and Python) into a shared library."""
    inc = jax.ffi.include_dir()
    src = _SOURCE.read_bytes()
    tag = hashlib.sha256(src + jax.__version__.encode() + inc.encode() + sys.version.encode()).hexdigest()[:16]
    out = _library_folder() / f"jaxsam_cholmod_{tag}.so"
    if out.exists():
        return out
    cxx = os.environ.get("CXX", "g++")
    header = Path(os.environ.get("JAXSAM_SUITESPARSE_INCLUDE", "/usr/include/suitesparse")) / "cholmod.h"
    if not header.exists():     # checked before running the compiler: a missing header costs nothing
        raise FileNotFoundError(f"no {header} (install SuiteSparse's headers, e.g. apt install "
                                "libsuitesparse-dev, or set JAXSAM_SUITESPARSE_INCLUDE)")
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)
    os.close(fd)
    cmd = [cxx, "-O2", "-std=c++17", "-shared", "-fPIC", f"-I{inc}", f"-I{header.parent}",
           str(_SOURCE), "-o", tmp, "-lcholmod"]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        if r.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed: {r.stderr.strip()[-600:]}")
        os.replace(tmp, out)          # atomic: a half-written library is never loaded
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return out


def _load() -> bool:
    if "ok" in _STATE:
        return _STATE["ok"]
    try:
        if jax.default_backend() != "cpu":
            raise RuntimeError(f"CHOLMOD runs on the CPU; the default backend is {jax.default_backend()}")
        lib = ctypes.cdll.LoadLibrary(str(_build()))
        jax.ffi.register_ffi_target(_TARGET, jax.ffi.pycapsule(lib.JaxsamCholmod), platform="cpu")
        _STATE.update(ok=True, why="", lib=lib)
    except Exception as e:           # no compiler, no SuiteSparse headers, another backend
        _STATE.update(ok=False, why=f"{type(e).__name__}: {e}")
    return _STATE["ok"]


def available() -> bool:
    """Whether the CHOLMOD custom call could be built and registered (CPU, g++, SuiteSparse)."""
    return _load()


def unavailable_reason() -> str:
    """Why :func:`available` is false (``""`` when it is true)."""
    _load()
    return _STATE["why"]


def _call(box, data, rhs):
    """``(H^-1 rhs, log det H)`` by the custom call; ``H`` is ``data`` on ``box``'s pattern."""
    dt = rhs.dtype
    out = (jax.ShapeDtypeStruct(rhs.shape, jnp.float64), jax.ShapeDtypeStruct((), jnp.float64))
    x, ld = jax.ffi.ffi_call(_TARGET, out, vmap_method="sequential")(
        data.astype(jnp.float64), rhs.astype(jnp.float64), box.indptr, box.indices)
    return x.astype(dt), ld.astype(dt)


class _Pattern(eqx.Module):
    """The CSC pattern of ``tril(H)`` (``indices``: each stored entry's row) and each stored
    entry's column (for the VJP)."""

    indptr: jax.Array
    indices: jax.Array
    cols: jax.Array


@jax.custom_vjp
def _solve(box, data, rhs):
    return _call(box, data, rhs)[0]


def _solve_fwd(box, data, rhs):
    x = _call(box, data, rhs)[0]
    return x, (box, data, x)


def _solve_bwd(res, xbar):
    box, data, x = res
    lam = _call(box, data, xbar)[0]                       # H^-1 xbar (H symmetric)
    lx = lam.reshape(lam.shape[0], -1)
    xx = x.reshape(x.shape[0], -1)
    off = jnp.sum(lx[box.indices] * xx[box.cols] + lx[box.cols] * xx[box.indices], axis=1)
    dd = jnp.where(box.indices == box.cols, 0.5 * off, off)   # d/dH_ab of b^T H^-1 ... over tril entries
    return None, -jnp.concatenate([dd, jnp.zeros((1,), dd.dtype)]), lam


_solve.defvjp(_solve_fwd, _solve_bwd)


@jax.custom_vjp
def _logdet(box, data):
    return _call(box, data, jnp.zeros((box.indptr.shape[0] - 1,), data.dtype))[1]


def _logdet_fwd(box, data):
    return _logdet(box, data), None


def _logdet_bwd(res, g):
    raise NotImplementedError("CholmodCholesky.logdet is not differentiable (it needs the selected "
                              "inverse of H): use SparseCholesky or DenseCholesky for gradients of log det")


_logdet.defvjp(_logdet_fwd, _logdet_bwd)


class CholmodCholesky(AbstractLinearSolver):
    """Sparse Cholesky of the normal equations by CHOLMOD (an XLA custom call; see the module).

    Build once per problem structure: ``CholmodCholesky(problem)`` (NumPy: the pattern of
    ``tril(H)`` and the scatter maps; CHOLMOD's AMD analysis runs on the first
    factorisation, once per process). The pattern is an input of the compiled code, not a
    constant. Fixed variables as in :class:`~jaxsam.horizontal.linear.DenseCholesky`.

    Args:
        problem: the structure to analyse.
        bucket: round the stored entries up to :func:`~jaxsam.horizontal.bucket.bucket_size`
            (with :func:`~jaxsam.horizontal.bucket.pad_problem`: similar problems share one
            compiled solve).

    Attributes:
        num_variables: ``n``; nnz: stored entries of ``tril(H)`` (with ``bucket``, padded).

    Raises:
        RuntimeError: the custom call could not be built (:func:`unavailable_reason`).
    """

    num_variables: int = eqx.field(static=True)
    group_sizes: tuple = eqx.field(static=True)
    nnz: int = eqx.field(static=True)
    box: _Pattern
    maps: tuple            # per group (k, D, D) int32: data index of each J^T J entry (upper: trash)
    gcols: tuple           # per group (k, D) int32: flat variable columns
    diag_index: jax.Array  # (n,) data index of each variable's diagonal

    def __init__(self, problem, *, bucket: bool = False):
        if not available():
            raise RuntimeError("CholmodCholesky: the CHOLMOD custom call is not available (it needs the CPU "
                               "backend, g++ and SuiteSparse's headers, e.g. apt install libsuitesparse-dev): "
                               + unavailable_reason())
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
        if bucket:      # stored entries rounded up (padding ignored by the custom call): one shape
            from .bucket import bucket_size
            nnz = bucket_size(nnz)
        pad = nnz - keys.size
        rows = np.concatenate([rows, np.zeros(pad, rows.dtype)])
        cols = np.concatenate([cols, np.zeros(pad, cols.dtype)])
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
        self.num_variables, self.group_sizes, self.nnz = n, tuple(sizes), int(nnz)
        self.box = _Pattern(*(jax.device_put(a.astype(np.int32)) for a in (indptr, rows, cols)))
        self.maps = tuple(maps)
        self.gcols = tuple(jax.device_put(c.astype(np.int32)) for c in gcols)
        self.diag_index = jax.device_put(target(np.arange(n), np.arange(n)).astype(np.int32))

    def build(self, problem, lin: Linearization) -> SparseSystem:
        """``tril(H)``'s CSC data (then a trash slot), ``g`` and ``diag H``."""
        check_structure(self, problem)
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

    def logdet(self, problem, system: SparseSystem):
        """``log det H`` (fixed variables contribute 0); not differentiable (see the module)."""
        return _logdet(self.box, system.buf)

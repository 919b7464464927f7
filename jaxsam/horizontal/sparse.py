"""Sparse direct solve: supernodal Cholesky of the normal equations on a static symbolic analysis.

For a SAM problem of any structure (pose graphs with loop closures, landmarks seen from
far apart poses), ``H = A^T A`` is sparse with one dense block per pair of coupled
variables. :class:`SparseCholesky` factors ``P H P^T = L L^T`` in pure JAX:

- **Ordering** (NumPy, once): nested dissection of the *variable* graph (one vertex per
  pose or point, an edge per pair of variables sharing a factor), by recursive
  breadth-first level-structure bisection: a pseudo-peripheral vertex, its BFS levels, the
  median level thinned to the vertices that touch the next level is the separator. The
  recursion stops at ``leaf_size`` variables.
- **Supernodes = the dissection tree**: every leaf and every separator is one supernode,
  a dense panel ``[L11; L21]`` of ``c`` columns (its scalars) and ``c + r`` rows, the ``r``
  rows being the fill-closed structure below it (ancestors' separator scalars it couples
  to). Explicit zeros inside a leaf or separator block are kept (they are few).
- **Schedule**: supernodes at the same height of the tree are independent (disjoint
  subtrees), so each height is one batch, split into buckets of equal padded shape
  ``(C, R)`` (sizes rounded up to a short geometric list, padding is an identity block).
  Per bucket, right-looking: gather the panels from a flat buffer, batched
  ``cholesky(A11)``, ``L21 = A21 L11^-T``, and scatter-add ``-L21 L21^T`` into the
  ancestors' panels (static index maps). The forward and backward triangular solves run
  the same schedule.

Cost per factorisation: ``sum_s (c^3/3 + r c^2 + r^2 c)`` flops over the supernodes (see
:meth:`SparseCholesky.flops`), in ``~2 * height`` batched steps; memory ``sum_s (c + r) c``.
Everything (ordering, tree, panel layout, the scatter map of every factor's ``J^T J``
entries into the panels) is computed once with NumPy by ``SparseCholesky(problem)``; each
iteration is only gathers, batched dense LAPACK kernels and scatter-adds, so it is
jit-able, ``vmap``-able (stacked same-structure problems share the analysis), reverse-
differentiable by ordinary autodiff (``logdet`` included), free of host callbacks and
pointers (the persistent compilation cache works) and runs batched on accelerators.

Fixed variables are handled like :class:`~jaxsam.horizontal.linear.DenseCholesky`: their
Jacobian columns are zeroed and their diagonal set to 1, so steps, ``solve_rhs`` and
covariances give 0 there and they add 0 to ``logdet``.

Use::

    ls = SparseCholesky(problem)
    sol = solve(problem, init, LevenbergMarquardt(linear_solver=ls))
"""

from __future__ import annotations

import sys
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph

from .linear import AbstractLinearSolver, Linearization, scatter_normal_equations
from .structured import _group_columns, _np_index

__all__ = ["SparseCholesky", "SparseSystem", "sparse_structure", "SparseStructure"]

_SIZES = np.array([1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64, 96, 128, 192, 256, 384, 512, 768,
                   1024, 1536, 2048, 3072, 4096, 6144, 8192, 12288, 16384])


def _panel_cost(C, R):
    """Work of one padded panel (flops + entries moved), for grouping."""
    return C ** 3 / 3.0 + R * C * C + R * R * C + 4.0 * (C + R) * C


def _group_level(at, c, r, slack):
    """Split the supernodes ``at`` of one level into groups sharing one padded shape.

    Greedy, largest first: a supernode joins the current group while the group's padded
    work stays within 1.5 times its members' own (padded) work plus ``slack`` (the fixed cost
    of one more batched step, in flop-equivalents); otherwise it opens a new group.
    """
    order = at[np.lexsort((-r[at], -c[at]))]
    groups, cur = [], []
    for s in order:
        cs, rs = _bucket(int(c[s])), _bucket(int(r[s]))
        own = _panel_cost(cs, rs)
        if cur:
            C2, R2 = max(C, cs), max(R, rs)
            if (len(cur) + 1) * _panel_cost(C2, R2) <= 1.5 * (tot + own) + slack:
                cur.append(s)
                C, R, tot = C2, R2, tot + own
                continue
            groups.append(np.array(cur))
        cur, C, R, tot = [s], cs, rs, own
    if cur:
        groups.append(np.array(cur))
    return groups


def _bucket(x):
    """Padded size of a panel dimension: exact up to 4, then 6, 8, 12, 16, multiples of 8 up to
    64, of 32 above (padding waste at most ~1.3x per dimension)."""
    x = int(x)
    if x <= 4:
        return x
    if x <= 16:
        return int(_SIZES[np.searchsorted(_SIZES, x)])
    if x <= 64:
        return -(-x // 8) * 8
    return -(-x // 32) * 32


# --- symbolic analysis (NumPy, outside jit) ------------------------------------------------

def _variables(problem):
    """Scalar columns grouped into variables: ``(var_of (n,), var_ptr, var_cols)`` and group columns."""
    n = problem.num_variables
    owner = np.arange(n)
    gcols = []
    for g in problem.groups:
        cols = _group_columns(problem, g)
        gcols.append(cols)
        off = 0
        for t in g.variable_types:
            d = t.dim
            blk = cols[:, off:off + d]
            owner[blk.reshape(-1)] = np.repeat(blk[:, 0], d)
            off += d
    _, var_of = np.unique(owner, return_inverse=True)
    V = int(var_of.max()) + 1 if n else 0
    order = np.argsort(var_of, kind="stable")
    var_ptr = np.concatenate([[0], np.cumsum(np.bincount(var_of, minlength=V))])
    return var_of.astype(np.int64), var_ptr.astype(np.int64), order.astype(np.int64), gcols


def _variable_graph(var_of, gcols, V):
    rows, cols = [], []
    for c in gcols:
        vs = var_of[c]                     # (k, D)
        rows.append(np.repeat(vs, vs.shape[1], axis=1).reshape(-1))
        cols.append(np.tile(vs, (1, vs.shape[1])).reshape(-1))
    r = np.concatenate(rows) if rows else np.zeros(0, np.int64)
    c = np.concatenate(cols) if cols else np.zeros(0, np.int64)
    keep = r != c
    A = sp.csr_matrix((np.ones(int(keep.sum())), (r[keep], c[keep])), shape=(V, V))
    A.sum_duplicates()
    A.data[:] = 1.0
    return A


def _bisect(sub):
    """Vertex separator of a connected graph ``sub`` (csr): ``(a, sep, b)`` local index arrays."""
    m = sub.shape[0]
    deg = np.diff(sub.indptr)
    start = int(np.argmin(deg))
    d = csgraph.shortest_path(sub, unweighted=True, indices=start)
    start = int(np.argmax(d))
    lev = csgraph.shortest_path(sub, unweighted=True, indices=start).astype(np.int64)
    top = int(lev.max())
    if top < 2:
        return None
    cum = np.cumsum(np.bincount(lev, minlength=top + 1))
    mid = int(np.clip(np.searchsorted(cum, m / 2.0), 0, top - 1))
    best = None
    for ell in range(max(0, mid - 1), min(top - 1, mid + 1) + 1):
        # edge cut between levels <= ell and > ell; its smallest vertex cover is the separator
        sep = _min_cover(sub, lev <= ell)
        na = int(np.sum((lev <= ell) & ~sep))
        nb = m - na - int(sep.sum())
        if na == 0 or nb == 0:
            continue
        score = sep.sum() * (1.0 + 2.0 * abs(na - nb) / m)     # small and balanced
        if best is None or score < best[0]:
            best = (score, ell, sep)
    if best is None:
        return None
    _, ell, sep = best
    a = (lev <= ell) & ~sep
    b = (lev > ell) & ~sep
    return np.nonzero(a)[0], np.nonzero(sep)[0], np.nonzero(b)[0]


def _min_cover(sub, left):
    """Smallest vertex cover of the edges of ``sub`` between ``left`` and ``~left`` (König)."""
    m = sub.shape[0]
    right = ~left
    bl = np.nonzero(left & ((sub @ right.astype(np.float64)) > 0))[0]
    br = np.nonzero(right & ((sub @ left.astype(np.float64)) > 0))[0]
    sep = np.zeros(m, bool)
    if bl.size == 0:
        return sep
    B = _submatrix(sub, bl, br)
    match = csgraph.maximum_bipartite_matching(B, perm_type="column")   # row -> column or -1
    rmatch = np.full(br.size, -1)
    rmatch[match[match >= 0]] = np.nonzero(match >= 0)[0]
    zl = match < 0                                   # reachable left rows (alternating paths)
    zr = np.zeros(br.size, bool)
    front = zl.copy()
    while front.any():
        reach = (B.T @ front.astype(np.float64)) > 0
        newr = reach & ~zr
        zr |= newr
        nl = rmatch[newr]
        nl = nl[nl >= 0]
        front = np.zeros(bl.size, bool)
        front[nl] = True
        front &= ~zl
        zl |= front
    sep[bl[~zl]] = True
    sep[br[zr]] = True
    return sep


def _submatrix(S, rows, cols):
    """``S[rows][:, cols]`` for a CSR pattern ``S`` (NumPy, without scipy's fancy indexing)."""
    ip, ix = S.indptr, S.indices
    cnt = ip[rows + 1] - ip[rows]
    tot = int(cnt.sum())
    first = np.cumsum(cnt) - cnt
    at = np.repeat(ip[rows] - first, cnt) + np.arange(tot)
    lc = np.full(S.shape[1], -1, np.int64)
    lc[cols] = np.arange(cols.size)
    c = lc[ix[at]]
    keep = c >= 0
    r = np.repeat(np.arange(rows.size), cnt)[keep]
    indptr = np.concatenate([[0], np.cumsum(np.bincount(r, minlength=rows.size))])
    return sp.csr_matrix((np.ones(r.size), c[keep], indptr), shape=(rows.size, cols.size))


def _dissect(A, leaf_size):
    """Nested-dissection tree of ``A``: nodes ``(vertices, children)`` in postorder."""
    nodes = []

    def build(vs):
        if vs.size <= leaf_size:
            nodes.append((vs, []))
            return len(nodes) - 1
        sub = _submatrix(A, vs, vs)
        ncomp, lab = csgraph.connected_components(sub, directed=False)
        parts = None
        if ncomp > 1:
            sizes = np.bincount(lab)
            side = np.zeros(ncomp, bool)
            tot = [0, 0]
            for cpt in np.argsort(-sizes, kind="stable"):
                k = int(tot[1] < tot[0])
                side[cpt] = bool(k)
                tot[k] += sizes[cpt]
            parts = (np.nonzero(~side[lab])[0], np.zeros(0, np.int64), np.nonzero(side[lab])[0])
        else:
            parts = _bisect(sub)
            if parts is not None and (parts[2].size == 0 or parts[0].size == 0
                                      or parts[1].size >= vs.size // 2):
                parts = None
        if parts is None:                 # too dense to split: one dense supernode
            nodes.append((vs, []))
            return len(nodes) - 1
        a, sep, b = parts
        kids = [build(vs[a]), build(vs[b])]
        nodes.append((vs[sep], kids))
        return len(nodes) - 1

    old = sys.getrecursionlimit()
    sys.setrecursionlimit(max(old, 10000))
    try:
        if A.shape[0]:
            build(np.arange(A.shape[0]))
    finally:
        sys.setrecursionlimit(old)
    return nodes


class SparseStructure(NamedTuple):
    """Symbolic factorisation (NumPy).

    Attributes:
        cols: per supernode, its scalar columns (flat variable indices) in elimination order.
        rows: per supernode, the scalars of its off-diagonal rows (ancestors), in order.
        level: per supernode, its height in the dissection tree (0: leaf).
        perm: ``(n,)`` elimination order of the scalars.
    """

    cols: list
    rows: list
    level: np.ndarray
    perm: np.ndarray

    @property
    def nnz(self) -> int:
        """Stored entries of ``L`` (panels, explicit zeros of dense blocks included)."""
        return int(sum(c.size * (c.size + 1) // 2 + c.size * r.size for c, r in zip(self.cols, self.rows)))

    @property
    def flops(self) -> float:
        """Flops of one numeric factorisation (``c^3/3 + r c^2 + r^2 c`` per supernode)."""
        return float(sum(c.size ** 3 / 3 + r.size * c.size ** 2 + r.size ** 2 * c.size
                         for c, r in zip(self.cols, self.rows)))


def sparse_structure(problem, leaf_size: int = 8):
    """Ordering and supernodal structure of ``problem``'s normal matrix (NumPy).

    Returns ``(SparseStructure, group_columns)``.
    """
    n = problem.num_variables
    var_of, var_ptr, var_order, gcols = _variables(problem)
    V = var_ptr.size - 1
    A = _variable_graph(var_of, gcols, V)
    nodes = _dissect(A, leaf_size)
    # vertex positions in postorder
    vorder = np.concatenate([vs for vs, _ in nodes]) if nodes else np.zeros(0, np.int64)
    vpos = np.empty(V, np.int64)
    vpos[vorder] = np.arange(V)
    height = np.zeros(len(nodes), np.int64)
    vrows = [None] * len(nodes)
    Acsr = A.tocsr()
    for i, (vs, kids) in enumerate(nodes):
        if kids:
            height[i] = 1 + max(height[k] for k in kids)
        parts = [Acsr.indices[Acsr.indptr[v]:Acsr.indptr[v + 1]] for v in vs] if vs.size else []
        parts += [vrows[k] for k in kids]
        cand = np.unique(np.concatenate(parts)) if parts else np.zeros(0, np.int64)
        if vs.size:
            cand = cand[vpos[cand] > vpos[vs].max()]
        vrows[i] = cand[np.argsort(vpos[cand], kind="stable")]
    # expand variables to scalars
    def scal(vs):
        if vs.size == 0:
            return np.zeros(0, np.int64)
        lo, hi = var_ptr[vs], var_ptr[vs + 1]
        return np.concatenate([var_order[a:b] for a, b in zip(lo, hi)])
    cols, rows, level = [], [], []
    for i, (vs, _) in enumerate(nodes):
        if vs.size == 0:
            continue
        cols.append(scal(vs))
        rows.append(scal(vrows[i]))
        level.append(height[i])
    perm = np.concatenate(cols) if cols else np.zeros(0, np.int64)
    assert perm.size == n and np.unique(perm).size == n
    return SparseStructure(cols, rows, np.asarray(level, np.int64), perm), gcols


# --- the solver object --------------------------------------------------------------------

class SparseSystem(NamedTuple):
    """Normal equations in supernodal panel storage.

    Attributes:
        buf: flat buffer: every supernode's ``(c + r, c)`` panel of the lower triangle of
            ``P H P^T`` (row-major), then a zero slot and a trash slot.
        g: ``(n,)`` gradient ``A^T r`` in flat variable order (fixed entries 0).
        diag: ``(n,)`` diagonal of ``H`` (fixed entries 1).
    """

    buf: jax.Array
    g: jax.Array
    diag: jax.Array


class _Bucket(eqx.Module):
    gidx: jax.Array   # (nb, C + R, C) buffer index of each panel entry (pads: zero slot)
    usel: jax.Array   # (u,) flat positions in the (nb, R, R) update -L21 L21^T that are kept
    utgt: jax.Array   # (u,) their buffer indices, sorted (lower triangle, no pads)
    colv: jax.Array   # (nb, C) scalar columns (pads: n, a zero slot)
    rowv: jax.Array   # (nb, R) scalar rows (pads: n)
    pad: jax.Array    # (nb, C) 1.0 on padded columns


class SparseCholesky(AbstractLinearSolver):
    """Supernodal sparse Cholesky on a nested-dissection ordering (pure JAX).

    Exact (a direct factorisation), jit/vmap/grad-able. Build once per problem structure:
    ``SparseCholesky(problem)``; it serves every problem with the same factor index arrays
    (Monte Carlo trials, a stacked batch).

    Attributes:
        num_variables: ``n``.
        num_supernodes, height: supernodes and batched steps (tree height + 1).
        nnz: stored entries of ``L``; flops: flops of one factorisation.
        leaf_size: variables per dissection leaf.
    """

    num_variables: int = eqx.field(static=True)
    group_sizes: tuple = eqx.field(static=True)
    num_supernodes: int = eqx.field(static=True)
    height: int = eqx.field(static=True)
    nnz: int = eqx.field(static=True)
    flops: float = eqx.field(static=True)
    leaf_size: int = eqx.field(static=True)
    buf_size: int = eqx.field(static=True)
    maps: tuple            # per group (k, D, D) int32: buffer index of each J^T J entry
    gcols: tuple           # per group (k, D) int32: flat variable columns
    diag_index: jax.Array  # (n,) buffer index of each variable's diagonal
    buckets: tuple         # _Bucket, in schedule order (by level)

    def __init__(self, problem, *, leaf_size: int = 8, merge_slack: float = 2e5):
        st, gcols = sparse_structure(problem, leaf_size)
        n = problem.num_variables
        S = len(st.cols)
        c = np.array([x.size for x in st.cols], np.int64)
        r = np.array([x.size for x in st.rows], np.int64)
        off = np.concatenate([[0], np.cumsum((c + r) * c)])
        ZERO, TRASH = int(off[-1]), int(off[-1]) + 1
        if TRASH + 1 >= np.iinfo(np.int32).max:
            raise ValueError("SparseCholesky: factor too large for int32 storage")
        sn = np.empty(n, np.int64)
        loc = np.empty(n, np.int64)
        spos = np.empty(n, np.int64)
        spos[st.perm] = np.arange(n)
        for s, cs in enumerate(st.cols):
            sn[cs] = s
            loc[cs] = np.arange(cs.size)
        # (supernode, scalar) -> local panel row
        keys = np.concatenate([s * n + np.concatenate([cs, rs]) for s, (cs, rs) in
                               enumerate(zip(st.cols, st.rows))]) if S else np.zeros(0, np.int64)
        lrow = np.concatenate([np.arange(cs.size + rs.size) for cs, rs in zip(st.cols, st.rows)]) \
            if S else np.zeros(0, np.int64)
        ko = np.argsort(keys)
        keys, lrow = keys[ko], lrow[ko]

        def lookup(t, a):
            k = t * n + a
            i = np.searchsorted(keys, k)
            i = np.minimum(i, keys.size - 1)
            if not np.all(keys[i] == k):
                raise AssertionError("SparseCholesky: internal error, entry outside the symbolic structure")
            return lrow[i]

        def target(a, b):
            """Buffer index of lower-triangle entry (a, b) (``spos[a] >= spos[b]``), else TRASH."""
            lower = spos[a] >= spos[b]
            aa, bb = np.where(lower, a, b), np.where(lower, b, a)  # lookups only on valid pairs
            t = sn[bb]
            idx = off[t] + lookup(t, aa) * c[t] + loc[bb]
            return np.where(lower, idx, TRASH)

        maps, gc, sizes = [], [], []
        for g, cols in zip(problem.groups, gcols):
            idx = target(cols[:, :, None] + 0 * cols[:, None, :], cols[:, None, :] + 0 * cols[:, :, None])
            maps.append(jax.device_put(idx.astype(np.int32)))
            gc.append(jax.device_put(cols.astype(np.int32)))
            sizes.append((g.kind, cols.shape[0]))
        diag = off[sn] + loc * c[sn] + loc
        # buckets: by level, then padded shape
        buckets = []
        for lev in np.unique(st.level):
            at = np.nonzero(st.level == lev)[0]
            for ss in _group_level(at, c, r, merge_slack):
                C, R = _bucket(int(c[ss].max())), _bucket(int(r[ss].max()))
                nb = ss.size
                gidx = np.full((nb, C + R, C), ZERO, np.int64)
                uidx = np.full((nb, R, R), TRASH, np.int64)
                colv = np.full((nb, C), n, np.int64)
                rowv = np.full((nb, R), n, np.int64)
                pad = np.ones((nb, C))
                for q, s in enumerate(ss):
                    cs, rs = c[s], r[s]
                    blk = off[s] + np.arange((cs + rs) * cs).reshape(cs + rs, cs)
                    gidx[q, :cs, :cs] = blk[:cs]
                    gidx[q, C:C + rs, :cs] = blk[cs:]
                    colv[q, :cs] = st.cols[s]
                    rowv[q, :rs] = st.rows[s]
                    pad[q, :cs] = 0.0
                    if rs:
                        rr = st.rows[s]
                        uidx[q, :rs, :rs] = target(rr[:, None] + 0 * rr[None, :], rr[None, :] + 0 * rr[:, None])
                # only the lower-triangle, unpadded entries of the update are scattered (22% of
                # the R x R blocks on M3500): XLA's CPU scatter is serial, per element
                uflat = uidx.reshape(-1)
                keep = np.nonzero(uflat != TRASH)[0]
                keep = keep[np.argsort(uflat[keep], kind="stable")]
                buckets.append(_Bucket(*(jax.device_put(x.astype(np.int32))
                                         for x in (gidx, keep, uflat[keep], colv, rowv)),
                                       jax.device_put(pad)))
        self.num_variables = n
        self.group_sizes = tuple(sizes)
        self.num_supernodes = S
        self.height = int(st.level.max()) + 1 if S else 0
        self.nnz, self.flops = st.nnz, st.flops
        self.leaf_size = int(leaf_size)
        self.buf_size = TRASH + 1
        self.maps, self.gcols = tuple(maps), tuple(gc)
        self.diag_index = jax.device_put(diag.astype(np.int32))
        self.buckets = tuple(buckets)

    # -- checks and assembly -------------------------------------------------------------

    def _check(self, problem):
        sizes = tuple((g.kind, g.size) for g in problem.groups)
        if problem.num_variables != self.num_variables or sizes != self.group_sizes:
            raise ValueError(f"SparseCholesky: built for {self.num_variables} variables and groups "
                             f"{self.group_sizes}, got {problem.num_variables} and {sizes}: "
                             "build SparseCholesky(problem) for this problem structure")

    def build(self, problem, lin: Linearization) -> SparseSystem:
        self._check(problem)
        buf, g = scatter_normal_equations(problem, lin, self.maps, self.gcols, self.diag_index, self.buf_size)
        return SparseSystem(buf, g, buf[self.diag_index])

    # -- numeric factorisation and solves ------------------------------------------------

    def _factor(self, buf):
        """Supernodal Cholesky of the panel buffer: per bucket ``(L11, L21)``."""
        out = []
        for b in self.buckets:
            C = b.gidx.shape[-1]
            P = buf[b.gidx]
            A11 = P[:, :C, :]
            eye = jnp.eye(C, dtype=buf.dtype)[None]
            A11 = A11 + jnp.swapaxes(A11, 1, 2) * (1.0 - eye) + b.pad[:, :, None] * eye
            L11 = jnp.linalg.cholesky(A11)
            L21 = None
            if b.gidx.shape[1] > C:
                L21 = jax.lax.linalg.triangular_solve(L11, P[:, C:, :], left_side=False, lower=True,
                                                      transpose_a=True)
                U = jnp.einsum("qik,qjk->qij", L21, L21).reshape(-1)
                buf = buf.at[b.utgt].add(-U[b.usel], indices_are_sorted=True)
            out.append((L11, L21))
        return tuple(out)

    def _solve_factored(self, Ls, R):
        """``H^-1 R`` for ``R`` ``(n, m)`` from the factor ``Ls``."""
        y = jnp.concatenate([R, jnp.zeros((1, R.shape[1]), R.dtype)], 0)
        for b, (L11, L21) in zip(self.buckets, Ls):
            Z = jax.lax.linalg.triangular_solve(L11, y[b.colv], left_side=True, lower=True)
            y = y.at[b.colv].set(Z)
            if L21 is not None:
                y = y.at[b.rowv].add(-jnp.einsum("qik,qkm->qim", L21, Z))
        for b, (L11, L21) in reversed(list(zip(self.buckets, Ls))):
            Z = y[b.colv]
            if L21 is not None:
                Z = Z - jnp.einsum("qik,qim->qkm", L21, y[b.rowv])
            X = jax.lax.linalg.triangular_solve(L11, Z, left_side=True, lower=True, transpose_a=True)
            y = y.at[b.colv].set(X)
        return y[:-1]

    def _damped(self, system, damping):
        dd = damping * jnp.clip(system.diag, 1e-9, 1e32)
        return system.buf.at[self.diag_index].add(dd)

    def solve(self, problem, system: SparseSystem, damping):
        free = problem.free_mask()
        Ls = self._factor(self._damped(system, damping))
        return -self._solve_factored(Ls, system.g[:, None])[:, 0] * free

    def solve_rhs(self, problem, system: SparseSystem, rhs):
        free = problem.free_mask()
        Ls = self._factor(system.buf)
        return self._solve_factored(Ls, (rhs * free)[:, None])[:, 0] * free

    def covariance_columns(self, problem, system: SparseSystem, cols):
        n, k = self.num_variables, cols.shape[0]
        free = problem.free_mask()
        E = jnp.zeros((n, k), free.dtype).at[cols, jnp.arange(k)].set(1.0)
        X = self._solve_factored(self._factor(system.buf), E * free[:, None])
        return X * free[:, None] * free[cols][None, :]

    def covariance_blocks(self, problem, system: SparseSystem, blocks):
        """Marginal blocks ``H^-1[b_i, b_i]`` for ``blocks`` ``(k, d)`` flat columns: ``(k, d, d)``.

        One factorisation and ``k d`` right-hand sides; returns only the ``k`` blocks.
        """
        blocks = jnp.asarray(blocks)
        k, d = blocks.shape
        C = self.covariance_columns(problem, system, blocks.reshape(-1))   # (n, k d)
        C = C.reshape(self.num_variables, k, d)
        return C[blocks, jnp.arange(k)[:, None], :]                        # (k, d, d)

    def logdet(self, problem, system: SparseSystem):
        """``log det H`` (fixed variables contribute 0); reverse-differentiable."""
        Ls = self._factor(system.buf)
        return 2.0 * sum(jnp.sum(jnp.log(jnp.diagonal(L11, axis1=1, axis2=2))) for L11, _ in Ls)

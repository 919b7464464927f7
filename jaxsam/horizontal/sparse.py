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
- **Compiled form** (``schedule``; ``"auto"`` unrolls small trees): ``"unrolled"`` emits every bucket as its own kernels
  (about ten each: the fastest step, but XLA compiles ~0.9 s per bucket, 27-66 s for Intel
  and M3500). ``"scan"`` pads the buckets to a few panel classes and runs them as
  ``lax.scan`` steps that ``lax.switch`` to their class: one set of kernels per class and
  phase (a range of levels), so compile no longer grows with the bucket count (Intel 6.4 s,
  M3500 10.0-10.5 s through ``jaxsam solve``), at ~2x the factorisation time (M3500 ~37
  against ~15-19 ms; padding and per-step overhead). The scatters run outside the switch, with the
  same shapes in every class: inside a branch XLA copies the updated buffer at every step.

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

from .linear import AbstractLinearSolver, Linearization, check_structure, scatter_normal_equations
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


class _Class(eqx.Module):
    """One padded panel shape ``(NB, C, R)``: the stacked gather tables of its ``S`` steps."""

    gidx: jax.Array   # (S, NB, C + R, C) buffer index of each panel entry (pads: zero slot)
    colv: jax.Array   # (S, NB, C) scalar columns (pads: n, a zero slot)
    rowv: jax.Array   # (S, NB, R) scalar rows (pads: n)
    pad: jax.Array    # (S, NB, C) 1.0 on padded columns


class _Steps(eqx.Module):
    """The schedule, one row per step (same shapes for every class: the scatters run outside
    ``lax.switch``, where XLA updates the buffers in place; inside a branch it copies them)."""

    cls: jax.Array    # (T,) class of each step
    slot: jax.Array   # (T,) its row in that class's tables
    usel: jax.Array   # (T, U) flat positions in the step's (NB, R, R) update -L21 L21^T kept
    utgt: jax.Array   # (T, U) their buffer indices, sorted (lower triangle; pads: trash slot)
    vidx: jax.Array   # (T, V) the step's solve rows: its columns then rows per panel (pads: n)


class _Phase(eqx.Module):
    classes: tuple    # _Class per padded panel shape used in this phase
    steps: _Steps
    dpos: jax.Array   # (T, D) positions of the diagonal of L11 in each step's row of L (pads: -1)


#: Cost model of one scan step (nanoseconds on one CPU core, measured on M3500's factor): a
#: fixed overhead; per padded panel entry gathered and factored; per entry of the step's row of
#: ``L`` (the phase's width W: written, then read by both solves); per update entry scattered (U).
_STEP_NS, _PANEL_NS, _W_NS, _U_NS, _FLOP_NS = 5000.0, 6.0, 4.0, 10.0, 0.2
#: ``schedule="auto"`` unrolls up to this many buckets (about 10 s of compile), else scans.
UNROLL_MAX = 12

#: A class's weight against compile time (ns of run time per factorisation it must save).
_CLASS_NS = 1e6


def _merge_shapes(buckets, max_classes):
    """Merge the buckets' padded ``(C, R)`` into at most ``max_classes`` shapes (greedy: the pair
    whose union adds the least padded work). ``buckets``: ``(level, members, C, R)``. Returns
    the class of each bucket and the classes' ``(C, R)``."""
    groups = {}
    for i, (_, ss, C, R) in enumerate(buckets):
        groups.setdefault((C, R), []).append(i)
    keys = list(groups)
    Cs = np.array([k[0] for k in keys], np.float64)
    Rs = np.array([k[1] for k in keys], np.float64)
    Ns = np.array([sum(buckets[i][1].size for i in groups[k]) for k in keys], np.float64)
    Ws = Ns * _panel_cost(Cs, Rs)
    mem = [list(groups[k]) for k in keys]
    while len(mem) > max(1, int(max_classes)):
        Cm, Rm = np.maximum.outer(Cs, Cs), np.maximum.outer(Rs, Rs)
        inc = np.add.outer(Ns, Ns) * _panel_cost(Cm, Rm) - np.add.outer(Ws, Ws)
        inc[np.tril_indices(len(mem))] = np.inf
        a, b = np.unravel_index(int(np.argmin(inc)), inc.shape)
        C, R, N = max(Cs[a], Cs[b]), max(Rs[a], Rs[b]), Ns[a] + Ns[b]
        m = mem[a] + mem[b]
        keep = [k for k in range(len(mem)) if k not in (a, b)]
        mem = [mem[k] for k in keep] + [m]
        Cs, Rs, Ns = (np.append(x[keep], y) for x, y in ((Cs, C), (Rs, R), (Ns, N)))
        Ws = np.append(Ws[keep], N * _panel_cost(C, R))
    of = np.empty(len(buckets), np.int64)
    for k, m in enumerate(mem):
        of[m] = k
    return of, [(int(C), int(R)) for C, R in zip(Cs, Rs)]


def _chunking(bidx, buckets, of, shapes, r, W, U, steps=False):
    """Steps of one phase for row width ``W`` and update count ``U``: per class ``NB`` (panels
    per step, at most what fits both; the count that minimises the modelled cost of its buckets),
    the steps ``[(class, supernodes)]`` (with ``steps``, else None), the widest row and largest
    update used, and the cost."""
    members = {}
    for i in bidx:
        members.setdefault(of[i], []).append(buckets[i][1].size)
    NB = {}
    for k, nbs in members.items():
        C, R = shapes[k]
        fit = max(1, min(W // ((C + R) * C), U // max(1, R * (R + 1) // 2)))
        per = _FLOP_NS * _panel_cost(C, R) + _PANEL_NS * (C + R) * C
        x = np.array(nbs)
        cands = {min(fit, v) for v in nbs} | {min(fit, -(-v // m)) for v in nbs for m in (2, 3, 4)}
        NB[k] = min(sorted(cands), key=lambda q: float(np.sum(-(-x // q)) * (_STEP_NS + q * per)))
    out, Um, cost, T = [] if steps else None, 1, 0.0, 0
    for i in bidx:
        k, ss = of[i], buckets[i][1]
        C, R = shapes[k]
        q = r[ss] * (r[ss] + 1) // 2
        los = np.arange(0, ss.size, NB[k])
        Um = max(Um, int(np.max(np.add.reduceat(q, los))))
        T += los.size
        cost += los.size * (_STEP_NS + NB[k] * (_FLOP_NS * _panel_cost(C, R) + _PANEL_NS * (C + R) * C))
        if steps:
            out.extend((k, ss[lo:lo + NB[k]]) for lo in los)
    Wm = max(NB[k] * (shapes[k][0] + shapes[k][1]) * shapes[k][0] for k in NB)
    return NB, out, Um, Wm, cost + T * (_W_NS * Wm + _U_NS * Um)


def _phase_plan(buckets, r, max_classes, max_phases):
    """Split the level-ordered buckets into at most ``max_phases`` phases (contiguous level ranges,
    each its own scan with its own row width and update size), minimising the cost model
    (:data:`_STEP_NS`); each phase merges its buckets' shapes into at most ``max_classes``.
    Returns ``[(NB per class, steps, U, class shapes)]``."""
    levels = np.unique([b[0] for b in buckets])
    by_level = [[i for i, b in enumerate(buckets) if b[0] == lev] for lev in levels]
    H = len(levels)
    memo = {}

    def best(a, b):                      # levels a..b-1 as one phase
        if (a, b) not in memo:
            bidx = [i for lv in by_level[a:b] for i in lv]
            sub, shp = _merge_shapes([buckets[i] for i in bidx], max_classes)
            of = dict(zip(bidx, sub))
            wmin = max((shp[of[i]][0] + shp[of[i]][1]) * shp[of[i]][0] for i in bidx)
            umin = max(int(np.max(r[buckets[i][1]] * (r[buckets[i][1]] + 1) // 2)) for i in bidx)
            out = None
            for jw in range(3):
                for ju in range(3):
                    args = (bidx, buckets, of, shp, r, wmin << jw, max(1, umin) << ju)
                    cost = _chunking(*args)[-1] + _CLASS_NS * len(shp)
                    if out is None or cost < out[0]:
                        out = (cost, args)
            memo[a, b] = out
        return memo[a, b]

    # dynamic programme over split points: f[p][b] = best cost of levels 0..b-1 in p phases
    INF = (float("inf"), None)
    f = [[INF] * (H + 1) for _ in range(max_phases + 1)]
    f[0][0] = (0.0, [])
    for p in range(1, max_phases + 1):
        for b in range(1, H + 1):
            for a in range(b):
                if f[p - 1][a][1] is None:
                    continue
                c, args = best(a, b)
                tot = f[p - 1][a][0] + c
                if tot < f[p][b][0]:
                    f[p][b] = (tot, f[p - 1][a][1] + [args])
    plan = min((f[p][H] for p in range(1, max_phases + 1)), key=lambda x: x[0])[1]
    out = []
    for args in plan:
        NB, steps, U, _, _ = _chunking(*args, steps=True)
        out.append((NB, steps, U, args[3]))
    return out


class SparseCholesky(AbstractLinearSolver):
    """Supernodal sparse Cholesky on a nested-dissection ordering (pure JAX).

    Exact (a direct factorisation), jit/vmap/grad-able. Build once per problem structure:
    ``SparseCholesky(problem)``; it serves every problem with the same factor index arrays
    (Monte Carlo trials, a stacked batch).

    Args:
        problem: the structure to analyse.
        leaf_size: variables per dissection leaf.
        merge_slack: bucket merging within a level (flop-equivalents of one batched step).
        schedule: ``"scan"`` (short compile) or ``"unrolled"`` (fast step, compile growing
            with the bucket count: for many solves of one structure); ``"auto"`` (default)
            unrolls up to :data:`UNROLL_MAX` buckets. See the module docstring.
        max_classes, max_phases: ``"scan"``: padded panel shapes per phase, and phases.

    Attributes:
        num_variables: ``n``.
        num_supernodes, height: supernodes and tree levels.
        num_steps: steps of the compiled schedule (buckets, or scan steps).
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
    num_steps: int = eqx.field(static=True)
    phases: tuple          # _Phase: scans over the schedule, in order

    def __init__(self, problem, *, leaf_size: int = 8, merge_slack: float = 2e5,
                 schedule: str = "auto", max_classes: int = 3, max_phases: int = 4):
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
                buckets.append((int(lev), ss, _bucket(int(c[ss].max())), _bucket(int(r[ss].max()))))
        # a few padded panel shapes (classes), each compiled once and run in a scan: a handful
        # of kernels to compile instead of ~10 per bucket; a phase is a range of levels
        if schedule == "auto":      # unrolled while its compile is short (~0.7 s per bucket)
            schedule = "unrolled" if len(buckets) <= UNROLL_MAX else "scan"
        if schedule == "scan":
            plan = _phase_plan(buckets, r, max_classes, max_phases)
        elif schedule == "unrolled":     # one phase (a scan of one step, inlined) per bucket
            plan = [({0: ss.size}, [(0, ss)], max(1, int(np.sum(r[ss] * (r[ss] + 1) // 2))), [(C, R)])
                    for _, ss, C, R in buckets]
        else:
            raise ValueError(f"SparseCholesky: schedule must be 'auto', 'scan' or 'unrolled', got {schedule!r}")
        phases = []
        for NB, steps, U, shapes in plan:
            ks = sorted(NB)
            tabs = {k: dict(gidx=[], colv=[], rowv=[], pad=[]) for k in ks}
            V = max(NB[k] * sum(shapes[k]) for k in ks)
            T = len(steps)
            cls, slot = np.zeros(T, np.int64), np.zeros(T, np.int64)
            usel, utgt = np.zeros((T, U), np.int64), np.full((T, U), TRASH, np.int64)   # pads: trash, sorted
            vidx = np.full((T, V), n, np.int64)
            D = max(NB[k] * shapes[k][0] for k in ks)
            dpos = np.full((T, D), -1, np.int64)
            for j, (k, part) in enumerate(steps):
                C, R = shapes[k]
                nbk = NB[k]
                q, i = np.divmod(np.arange(nbk * C), C)     # every panel's diagonal (pads: 1)
                dpos[j, :nbk * C] = q * (C + R) * C + i * C + i
                gidx = np.full((nbk, C + R, C), ZERO, np.int64)
                uidx = np.full((nbk, R, R), TRASH, np.int64)
                colv = np.full((nbk, C), n, np.int64)
                rowv = np.full((nbk, R), n, np.int64)
                pad = np.ones((nbk, C))
                for q, s in enumerate(part):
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
                usel[j, :keep.size], utgt[j, :keep.size] = keep, uflat[keep]
                w = np.concatenate([colv, rowv], 1).reshape(-1)
                vidx[j, :w.size] = w
                t = tabs[k]
                cls[j], slot[j] = ks.index(k), len(t["gidx"])
                for f, x in (("gidx", gidx), ("colv", colv), ("rowv", rowv), ("pad", pad)):
                    t[f].append(x)
            classes = tuple(_Class(*(jax.device_put(np.stack(tabs[k][f]).astype(np.int32))
                                     for f in ("gidx", "colv", "rowv")),
                                   jax.device_put(np.stack(tabs[k]["pad"]))) for k in ks)
            ints = (cls, slot, usel, utgt, vidx)
            phases.append(_Phase(classes, _Steps(*(jax.device_put(x.astype(np.int32)) for x in ints)),
                                 jax.device_put(dpos.astype(np.int32))))
        self.num_variables = n
        self.group_sizes = tuple(sizes)
        self.num_supernodes = S
        self.height = int(st.level.max()) + 1 if S else 0
        self.nnz, self.flops = st.nnz, st.flops
        self.leaf_size = int(leaf_size)
        self.buf_size = TRASH + 1
        self.maps, self.gcols = tuple(maps), tuple(gc)
        self.diag_index = jax.device_put(diag.astype(np.int32))
        self.num_steps = sum(int(p.steps.cls.size) for p in phases)
        self.phases = tuple(phases)

    # -- checks and assembly -------------------------------------------------------------

    def build(self, problem, lin: Linearization) -> SparseSystem:
        check_structure(self, problem)
        buf, g = scatter_normal_equations(problem, lin, self.maps, self.gcols, self.diag_index, self.buf_size)
        return SparseSystem(buf, g, buf[self.diag_index])

    # -- numeric factorisation and solves ------------------------------------------------

    @staticmethod
    def _width(phase):
        return max(int(np.prod(cl.gidx.shape[1:])) for cl in phase.classes)

    def _factor(self, buf):
        """Supernodal Cholesky of the panel buffer: ``(L, log det)``.

        ``L``: per phase ``(steps, width)``, each step's padded panels ``[L11; L21]``, flat. Per
        phase one ``lax.scan`` over its steps; each step ``lax.switch``es to its class, which
        gathers its ``NB`` panels, factors ``cholesky(A11)``, ``L21 = A21 L11^-T`` and returns
        the kept entries of ``-L21 L21^T``; the scan scatter-adds them into the ancestors.
        """
        def branch(cl, W):
            def f(buf, s, usel):
                gi = cl.gidx[s]
                C = gi.shape[-1]
                P = buf[gi]
                eye = jnp.eye(C, dtype=buf.dtype)[None]
                A11 = P[:, :C, :]
                A11 = A11 + jnp.swapaxes(A11, 1, 2) * (1.0 - eye) + cl.pad[s][:, :, None] * eye
                L11 = jax.lax.linalg.cholesky(A11, symmetrize_input=False)
                if gi.shape[1] > C:
                    L21 = jax.lax.linalg.triangular_solve(L11, P[:, C:, :], left_side=False, lower=True,
                                                          transpose_a=True)
                    upd = -jnp.einsum("qik,qjk->qij", L21, L21).reshape(-1)[usel]
                    L = jnp.concatenate([L11, L21], 1).reshape(-1)
                else:
                    upd = jnp.zeros(usel.shape, buf.dtype)
                    L = L11.reshape(-1)
                return jnp.pad(L, (0, W - L.size)), upd
            return f

        out, ld = [], jnp.zeros((), buf.dtype)
        for ph in self.phases:
            branches = [branch(cl, self._width(ph)) for cl in ph.classes]

            def body(buf, x, branches=branches):
                k, s, usel, utgt = x
                L, upd = jax.lax.switch(k, branches, buf, s, usel)
                return buf.at[utgt].add(upd, indices_are_sorted=True), L

            st = ph.steps
            buf, L = jax.lax.scan(body, buf, (st.cls, st.slot, st.usel, st.utgt))
            d = jnp.take_along_axis(L, jnp.maximum(ph.dpos, 0), axis=1)
            ld = ld + 2.0 * jnp.sum(jnp.log(jnp.where(ph.dpos >= 0, d, 1.0)))
            out.append(L)
        return tuple(out), ld

    def _solve_factored(self, Ls, R):
        """``H^-1 R`` for ``R`` ``(n, m)`` from the factor ``Ls`` of :meth:`_factor`."""

        def panels(cl, Lt):
            NB, CR, C = cl.gidx.shape[1:]
            P = Lt[:NB * CR * C].reshape(NB, CR, C)
            return P[:, :C, :], P[:, C:, :], NB * CR

        def fwd(cl, V):
            def f(y, s, Lt):
                L11, L21, w = panels(cl, Lt)
                yc = y[cl.colv[s]]
                Z = jax.lax.linalg.triangular_solve(L11, yc, left_side=True, lower=True)
                d = [Z - yc]
                if L21.shape[1]:
                    d.append(-jnp.einsum("qik,qkm->qim", L21, Z))
                d = jnp.concatenate(d, 1).reshape(w, -1)
                return jnp.pad(d, ((0, V - w), (0, 0)))
            return f

        def bwd(cl, V):
            def f(y, s, Lt):
                L11, L21, w = panels(cl, Lt)
                yc = y[cl.colv[s]]
                Z = yc
                if L21.shape[1]:
                    Z = Z - jnp.einsum("qik,qim->qkm", L21, y[cl.rowv[s]])
                X = jax.lax.linalg.triangular_solve(L11, Z, left_side=True, lower=True, transpose_a=True)
                d = jnp.concatenate([X - yc, jnp.zeros(L21.shape[:2] + yc.shape[2:], yc.dtype)], 1)
                return jnp.pad(d.reshape(w, -1), ((0, V - w), (0, 0)))
            return f

        def run(y, ph, L, make, reverse):
            st = ph.steps
            branches = [make(cl, st.vidx.shape[1]) for cl in ph.classes]

            def body(y, x):
                k, s, vi, Lt = x
                return y.at[vi].add(jax.lax.switch(k, branches, y, s, Lt)), None
            return jax.lax.scan(body, y, (st.cls, st.slot, st.vidx, L), reverse=reverse)[0]

        y = jnp.concatenate([R, jnp.zeros((1, R.shape[1]), R.dtype)], 0)
        for ph, L in zip(self.phases, Ls):
            y = run(y, ph, L, fwd, False)
        for ph, L in reversed(list(zip(self.phases, Ls))):
            y = run(y, ph, L, bwd, True)
        return y[:-1]

    def _damped(self, system, damping):
        dd = damping * jnp.clip(system.diag, 1e-9, 1e32)
        return system.buf.at[self.diag_index].add(dd)

    def solve(self, problem, system: SparseSystem, damping):
        free = problem.free_mask()
        L, _ = self._factor(self._damped(system, damping))
        return -self._solve_factored(L, system.g[:, None])[:, 0] * free

    def solve_rhs(self, problem, system: SparseSystem, rhs):
        free = problem.free_mask()
        L, _ = self._factor(system.buf)
        return self._solve_factored(L, (rhs * free)[:, None])[:, 0] * free

    def covariance_columns(self, problem, system: SparseSystem, cols):
        n, k = self.num_variables, cols.shape[0]
        free = problem.free_mask()
        E = jnp.zeros((n, k), free.dtype).at[cols, jnp.arange(k)].set(1.0)
        X = self._solve_factored(self._factor(system.buf)[0], E * free[:, None])
        return X * free[:, None] * free[cols][None, :]

    def logdet(self, problem, system: SparseSystem):
        """``log det H`` (fixed variables contribute 0); reverse-differentiable."""
        return self._factor(system.buf)[1]

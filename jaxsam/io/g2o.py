"""g2o 2D files: read into a :class:`~jaxsam.horizontal.Problem`, write optimised vertices back.

Records and g2o's own error conventions (so :func:`jaxsam.horizontal.cost` of a read file
equals g2o's ``chi2 = sum e^T Omega e``):

=================  ======================================  ======================================
record             fields                                  factor kind / error ``e``
=================  ======================================  ======================================
``VERTEX_SE2``     ``id x y theta``                        a pose ``[x, y, psi]`` (m, m, rad)
``VERTEX_XY``      ``id x y``                              a point (m)
``EDGE_SE2``       ``i j dx dy dth I11 I12 I13 I22 I23     ``between``: ``t2v(z^-1 (x_i^-1 x_j))``
                   I33``
``EDGE_SE2_XY``    ``i j x y I11 I12 I22``                 ``point``: ``x_i^-1 l_j - z`` (body
                                                           frame of pose ``i``)
``EDGE_PRIOR_SE2`` ``i x y th I11 I12 I13 I22 I23 I33``    ``prior``: ``t2v(z^-1 x_i)``
``FIX``            ``id [id ...]``                         the vertices are held fixed
=================  ======================================  ======================================

Information matrices are the upper triangle of ``Omega``, row-major; they must be positive
definite. ``FIX`` ed vertices are fixed variables; with no ``FIX`` and no prior the first pose
is held fixed (gauge, with a warning); a vertex that no edge touches is held fixed (warning). Pose and point vertex ids share one id space; a pose's index in the problem is its
rank among the ``VERTEX_SE2`` lines in file order (likewise for points), and the maps back to
the ids are kept so :func:`write_g2o` writes the original ids and every input line (other
records, comments and unknown record types verbatim; vertices with their new values).

Parsing is vectorised per record type (one ``str.split`` per line, then NumPy), so files of
many thousand vertices (Victoria Park, M3500) load in a fraction of a second. Everything here
runs outside ``jit``.
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass, field

import equinox as eqx
import jax
import numpy as np

from ..horizontal.factors import FactorGroup
from .errors import InputError
from ..horizontal.problem import Layout, Problem, Values, cost, gauge_from_graph
from ..horizontal.variables import Point2, Pose2

__all__ = ["G2oGraph", "G2oError", "read_g2o", "parse_g2o", "write_g2o", "format_g2o",
           "g2o_chi2", "to_gtsam", "from_gtsam", "gtsam_error_from_g2o"]

# record -> number of whitespace-separated fields including the tag
_FIELDS = {"VERTEX_SE2": 5, "VERTEX_XY": 4, "EDGE_SE2": 12, "EDGE_SE2_XY": 8,
           "EDGE_PRIOR_SE2": 11}
# record -> number of leading integer id fields (after the tag)
_NIDS = {"VERTEX_SE2": 1, "VERTEX_XY": 1, "EDGE_SE2": 2, "EDGE_SE2_XY": 2, "EDGE_PRIOR_SE2": 1}
_POSE, _POINT = 0, 1


class G2oError(InputError):
    """A malformed g2o file; the message names the file, the line and the problem."""


@dataclass(frozen=True, eq=False)
class G2oGraph:
    """A g2o file read into a jaxsam problem.

    Attributes:
        path: the file's name (as given) for messages.
        problem: the :class:`Problem`; groups in the order ``between`` (EDGE_SE2), ``point``
            (EDGE_SE2_XY), ``prior`` (EDGE_PRIOR_SE2), empty ones dropped.
        values: initial :class:`Values` from the vertices, ``poses`` ``(N, 3)``,
            ``points`` ``(M, 2)``.
        pose_ids: ``(N,)`` int64 g2o id of each pose index.
        point_ids: ``(M,)`` int64 g2o id of each point index.
        lines: every line of the file, without line ends.
        pose_lines, point_lines: ``(N,)``, ``(M,)`` 0-based index into ``lines`` of each
            vertex's record (-1: created by ``missing_vertices="odometry"``).
        factor_lines: kind -> ``(k,)`` 0-based line index of each factor of that group.
        unknown: record tag -> count of lines skipped as unknown.
    """

    path: str
    problem: Problem
    values: Values
    pose_ids: np.ndarray
    point_ids: np.ndarray
    lines: tuple
    pose_lines: np.ndarray
    point_lines: np.ndarray
    factor_lines: dict = field(default_factory=dict)
    unknown: dict = field(default_factory=dict)

    @property
    def num_poses(self) -> int:
        return int(self.pose_ids.shape[0])

    @property
    def num_points(self) -> int:
        return int(self.point_ids.shape[0])

    def pose_index(self, vertex_id: int) -> int:
        """Index into ``values.poses`` of the ``VERTEX_SE2`` with g2o id ``vertex_id``."""
        return _lookup(self.pose_ids, vertex_id, "VERTEX_SE2")

    def point_index(self, vertex_id: int) -> int:
        """Index into ``values.points`` of the ``VERTEX_XY`` with g2o id ``vertex_id``."""
        return _lookup(self.point_ids, vertex_id, "VERTEX_XY")


def _lookup(ids, vertex_id, what):
    hit = np.flatnonzero(ids == int(vertex_id))
    if hit.size == 0:
        raise KeyError(f"no {what} with id {vertex_id}")
    return int(hit[0])


def g2o_chi2(graph: G2oGraph, values: Values | None = None) -> float:
    """g2o's ``chi2 = sum_k e_k^T Omega_k e_k`` of the file at ``values`` (default: initial)."""
    v = graph.values if values is None else values
    return float(_cost_jit(graph.problem, Values(jax.device_put(np.asarray(v.poses, np.float64)),
                                                 jax.device_put(np.asarray(v.points, np.float64)))))


_cost_jit = eqx.filter_jit(cost)


# --- reading ----------------------------------------------------------------------------

def read_g2o(path, *, gauge: str = "auto", missing_vertices: str = "error",
             init: str | None = None) -> G2oGraph:
    """Read a 2D g2o file.

    Args:
        path: file name.
        gauge: as in :func:`jaxsam.horizontal.make_problem`: with ``"auto"``, a file with no ``FIX`` and
            no ``EDGE_PRIOR_SE2`` holds its first pose fixed (and warns).

    Raises:
        G2oError: a malformed line (too few or too many fields, a field that is not a number
            or not an integer id, NaN/inf, an edge referring to an unknown vertex id or to a
            vertex of the wrong type, a duplicate vertex id, an information matrix that is
            not positive definite), naming the file and the 1-based line number.
        missing_vertices: ``"error"`` (default): an edge to an undefined vertex id is an
            error; ``"odometry"``: such vertices are created (files like M3500 carry only
            edges), poses initialised by composing ``EDGE_SE2`` measurements along a
            breadth-first spanning tree from the defined poses (or from the lowest id, at
            the origin), points from their first ``EDGE_SE2_XY``; :func:`write_g2o` writes
            them as new ``VERTEX_*`` lines at the top of the file.
        init: ``None`` (default): the ``VERTEX`` lines give the initial values, and a file
            with edges but no ``VERTEX`` line is an error that names this option;
            ``"odometry"``: every pose is initialised along the chain of consecutive ids,
            ``x_0`` the identity and ``x_k = x_{k-1} (+) z`` of the ``EDGE_SE2`` between the
            ``(k-1)``-th and ``k``-th pose id (inverted when it runs ``k -> k-1``);
            ``"spanning-tree"``: g2o's ``-guess``, composing ``EDGE_SE2`` measurements along a
            breadth-first spanning tree from the lowest pose id (at the identity; each
            further connected component from its own lowest id, with a warning). Vertices
            no ``VERTEX`` line defines are created; points start at their first
            ``EDGE_SE2_XY`` seen from the initialised pose.
        OSError: the file cannot be read.
    Warns:
        UserWarning: unknown record types were skipped (one warning with the counts).
    """
    path = str(path)
    with open(path, "rb") as f:
        raw = f.read()
    return parse_g2o(decode_text(raw, path), name=path, gauge=gauge,
                     missing_vertices=missing_vertices, init=init)


def decode_text(raw: bytes, name: str, error=None) -> str:
    """UTF-8 ``raw`` as text, a leading byte-order mark dropped.

    Raises:
        G2oError (or ``error``): the bytes are not UTF-8 text (a binary file, Latin-1, ...),
            naming the file, the line and the byte offset.
    """
    error = G2oError if error is None else error
    if raw.startswith(b"\xef\xbb\xbf"):
        raw = raw[3:]
    try:
        text = raw.decode("utf-8", errors="strict")
    except UnicodeDecodeError as e:
        line = raw.count(b"\n", 0, e.start) + 1
        raise error(f"{name}:{line}: not UTF-8 text (byte 0x{raw[e.start]:02x} at offset "
                    f"{e.start}): a binary file, or another encoding such as Latin-1") from None
    if "\x00" in text:
        line = text.count("\n", 0, text.index("\x00")) + 1
        raise error(f"{name}:{line}: a NUL byte: this is a binary file, not text")
    return text


def parse_g2o(text: str, *, name: str = "<string>", gauge: str = "auto",
              missing_vertices: str = "error", init: str | None = None) -> G2oGraph:
    """Parse the contents of a g2o file (see :func:`read_g2o`); ``name`` is used in messages."""
    if init not in (None, "odometry", "spanning-tree"):
        raise ValueError(f"parse_g2o: init must be None, 'odometry' or 'spanning-tree', got {init!r}")
    if text.startswith("\ufeff"):
        text = text[1:]
    lines = tuple(text.splitlines())
    rows: dict[str, list] = {t: [] for t in _FIELDS}
    rowline: dict[str, list] = {t: [] for t in _FIELDS}
    fix_rows, fix_lines = [], []
    unknown: dict[str, int] = {}
    for n, line in enumerate(lines):
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        tag = tok[0]
        if tag in rows:
            rows[tag].append(tok)
            rowline[tag].append(n)
        elif tag == "FIX":
            fix_rows.append(tok)
            fix_lines.append(n)
        else:
            unknown[tag] = unknown.get(tag, 0) + 1

    def err(line_idx, msg):
        return G2oError(f"{name}:{line_idx + 1}: {msg}")

    parsed = {}
    for tag, toks in rows.items():
        parsed[tag] = _parse_block(tag, toks, np.asarray(rowline[tag], dtype=np.int64), err)

    # vertices: one id space
    pid, pval, pline = parsed["VERTEX_SE2"]
    lid, lval, lline = parsed["VERTEX_XY"]
    pid, lid = pid[:, 0], lid[:, 0]
    if missing_vertices not in ("error", "odometry"):
        raise ValueError(f"parse_g2o: missing_vertices must be 'error' or 'odometry', "
                         f"got {missing_vertices!r}")
    n_edges = sum(parsed[t][2].size for t in ("EDGE_SE2", "EDGE_SE2_XY", "EDGE_PRIOR_SE2"))
    if (not pid.size and not lid.size and n_edges and missing_vertices == "error"
            and init is None):
        first = min(int(parsed[t][2][0]) for t in ("EDGE_SE2", "EDGE_SE2_XY", "EDGE_PRIOR_SE2")
                    if parsed[t][2].size)
        raise err(first, "the file has edges but no VERTEX lines (an edge-only file): give "
                         "initial values with --init odometry or --init spanning-tree "
                         "(read_g2o(..., init='odometry' | 'spanning-tree'))")
    if missing_vertices == "odometry" or init is not None:
        # vertices that edges refer to but no VERTEX_* line defines: created, line -1,
        # values filled in below from the edges
        known = np.concatenate([pid, lid])
        pref = np.concatenate([parsed["EDGE_SE2"][0].reshape(-1), parsed["EDGE_PRIOR_SE2"][0].reshape(-1),
                               parsed["EDGE_SE2_XY"][0][:, 0]])
        lref = parsed["EDGE_SE2_XY"][0][:, 1]
        new_p = np.setdiff1d(np.unique(pref), known)
        new_l = np.setdiff1d(np.setdiff1d(np.unique(lref), known), new_p)
        if new_p.size or new_l.size:
            pid = np.concatenate([pid, new_p])
            pval = np.concatenate([pval, np.full((new_p.size, 3), np.nan)])
            pline = np.concatenate([pline, np.full(new_p.size, -1, np.int64)])
            lid = np.concatenate([lid, new_l])
            lval = np.concatenate([lval, np.full((new_l.size, 2), np.nan)])
            lline = np.concatenate([lline, np.full(new_l.size, -1, np.int64)])
    all_ids = np.concatenate([pid, lid])
    all_lines = np.concatenate([pline, lline])
    all_kind = np.concatenate([np.full(pid.shape, _POSE), np.full(lid.shape, _POINT)])
    all_index = np.concatenate([np.arange(pid.size), np.arange(lid.size)])
    order = np.lexsort((all_lines, all_ids))
    sid = all_ids[order]
    dup = np.flatnonzero(sid[1:] == sid[:-1])
    if dup.size:
        first, second = all_lines[order][dup], all_lines[order][dup + 1]
        k = int(np.argmin(second))
        raise err(int(second[k]), f"duplicate vertex id {int(sid[dup[k] + 1])} "
                                  f"(first defined on line {int(first[k]) + 1})")
    skind, sindex = all_kind[order], all_index[order]

    def resolve(ids, want, lines_, tag, slot):
        """g2o ids -> pose/point indices, checking existence and vertex type."""
        if ids.size == 0:
            return ids.astype(np.int64)
        pos = np.searchsorted(sid, ids)
        pos_c = np.minimum(pos, max(sid.size - 1, 0))
        found = (pos < sid.size) & (sid[pos_c] == ids) if sid.size else np.zeros(ids.shape, bool)
        if not found.all():
            b = int(np.flatnonzero(~found)[0])
            raise err(int(lines_[b]), f"{tag} refers to unknown vertex id {int(ids[b])} ({slot})")
        kinds = skind[pos_c]
        if np.any(kinds != want):
            b = int(np.flatnonzero(kinds != want)[0])
            need, got = ("VERTEX_SE2", "VERTEX_XY") if want == _POSE else ("VERTEX_XY", "VERTEX_SE2")
            raise err(int(lines_[b]), f"{tag} {slot} id {int(ids[b])} is a {got}, expected a {need}")
        return sindex[pos_c].astype(np.int64)

    groups, factor_lines = [], {}
    # tag -> (kind, (vertex type, slot name) per vertex, dimension)
    for tag, (kind, slots, m) in {"EDGE_SE2": ("between", ((_POSE, "first vertex"), (_POSE, "second vertex")), 3),
                                  "EDGE_SE2_XY": ("point", ((_POSE, "pose"), (_POINT, "point")), 2),
                                  "EDGE_PRIOR_SE2": ("prior", ((_POSE, "vertex"),), 3)}.items():
        ids, vals, lines_at = parsed[tag]
        if lines_at.size:
            idx = tuple(resolve(ids[:, c], want, lines_at, tag, slot) for c, (want, slot) in enumerate(slots))
            groups.append(_group(kind, idx, vals[:, :m], _sqrt_info(vals[:, m:], m, lines_at, tag, err)))
            factor_lines[kind] = lines_at
    eline = parsed["EDGE_SE2"][2]

    if init is not None:
        pval, lval, ncomp = _initial_guess(pid, pval, lval, groups, init, name, eline, err)
        if ncomp > 1:
            warnings.warn(f"{name}: --init {init}: the EDGE_SE2 graph has {ncomp} connected "
                          "components; each starts at the identity", stacklevel=3)
    elif np.isnan(pval).any() or np.isnan(lval).any():
        pval, lval = _initialise(pval, lval, groups)

    fixed_p = np.zeros(pid.size, bool)
    fixed_l = np.zeros(lid.size, bool)
    for tok, n in zip(fix_rows, fix_lines):
        if len(tok) < 2:
            raise err(n, "FIX: too few fields (expected at least one vertex id)")
        ids = _ints(tok[1:], n, "FIX", err)
        if not sid.size:
            raise err(n, f"FIX refers to unknown vertex id {int(ids[0])}")
        pos = np.minimum(np.searchsorted(sid, ids), sid.size - 1)
        bad = sid[pos] != ids
        if bad.any():
            raise err(n, f"FIX refers to unknown vertex id {int(ids[np.flatnonzero(bad)[0]])}")
        fixed_p[sindex[pos][skind[pos] == _POSE]] = True
        fixed_l[sindex[pos][skind[pos] == _POINT]] = True

    # A vertex no factor touches has a singular normal-equation block: hold it fixed
    # (after the gauge decision, which only FIX records and priors take part in).
    used_p = np.zeros(pid.size, bool)
    used_l = np.zeros(lid.size, bool)
    for g in groups:
        for slot, idx in zip(g.slots, g.indices):
            (used_p if slot == "pose" else used_l)[np.asarray(idx)] = True
    lonely = np.concatenate([pid[~used_p & ~fixed_p], lid[~used_l & ~fixed_l]])
    if unknown:
        total = sum(unknown.values())
        detail = ", ".join(f"{t}: {c}" for t, c in sorted(unknown.items()))
        warnings.warn(f"{name}: skipped {total} records of unknown type ({detail})", stacklevel=3)

    if gauge not in ("auto", "none"):
        raise ValueError(f"parse_g2o: gauge must be 'auto' or 'none', got {gauge!r}")
    note = ""
    if lonely.size:
        warnings.warn(f"{name}: {lonely.size} vertices are in no edge and are held fixed "
                      f"(ids {', '.join(map(str, lonely[:10].tolist()))}"
                      f"{', ...' if lonely.size > 10 else ''})", stacklevel=3)
        fixed_p |= ~used_p
        fixed_l |= ~used_l
    if gauge == "auto":
        # the gauge rule of make_problem: one fixed pose per component with no FIX or prior
        lay = Layout((Pose2, Point2), (int(pid.size), int(lid.size)))
        (fixed_p, fixed_l), notes = gauge_from_graph(lay, groups, [fixed_p, fixed_l])
        ids = {"pose": pid, "point": lid}
        notes = [n_ + " (g2o id " + ", ".join(str(int(ids[k][int(i)])) for k, i in
                                             re.findall(r"\b(pose|point) (\d+)\b", n_)) + ")" for n_ in notes]
        note = "; ".join(notes)
        for n_ in notes:
            warnings.warn(f"{name}: jaxsam: {n_}", stacklevel=3)
    _warn_components(name, groups, fixed_p, fixed_l)
    problem = Problem(groups=tuple(groups), num_poses=int(pid.size), num_points=int(lid.size),
                      fixed_poses=_dev(fixed_p), fixed_points=_dev(fixed_l), gauge_note=note)
    values = Values(np.asarray(pval, dtype=np.float64).reshape(-1, 3),
                    np.asarray(lval, dtype=np.float64).reshape(-1, 2))
    values = Values(_dev(values.poses), _dev(values.points))
    return G2oGraph(path=name, problem=problem, values=values, pose_ids=pid, point_ids=lid,
                    lines=lines, pose_lines=pline, point_lines=lline,
                    factor_lines=factor_lines, unknown=unknown)


def components(num_poses: int, num_points: int, groups) -> np.ndarray:
    """Connected-component label of every variable (poses, then points) over the edges."""
    parent = np.arange(num_poses + num_points)

    def find(a):
        root = a
        while parent[root] != root:
            root = parent[root]
        while parent[a] != root:
            parent[a], a = root, parent[a]
        return root

    for g in groups:
        if len(g.indices) < 2:
            continue
        cols = [np.asarray(ix) + (num_poses if slot == "point" else 0)
                for slot, ix in zip(g.slots, g.indices)]
        for a, b in zip(cols[0].tolist(), cols[1].tolist()):
            ra, rb = find(a), find(b)
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
    return np.array([find(a) for a in range(parent.size)], dtype=np.int64)


def _warn_components(name, groups, fixed_p, fixed_l):
    """Warn when the graph falls apart into pieces, naming how many have no gauge."""
    n, m = fixed_p.size, fixed_l.size
    lab = components(n, m, groups)
    anchored = np.concatenate([fixed_p, fixed_l]).copy()
    for g in groups:
        if g.kind == "prior":
            anchored[np.asarray(g.indices[0])] = True
    roots = np.unique(lab)
    if roots.size <= 1:
        return
    held = np.zeros(lab.size, bool)
    np.logical_or.at(held, lab, anchored)
    free = int((~held[roots]).sum())
    warnings.warn(f"{name}: the graph has {roots.size} connected components; "
                  + (f"{free} of them have no FIX, prior or gauge vertex, so their position is "
                     "not determined and the solve fails" if free else "each holds a fixed "
                     "vertex or a prior"), stacklevel=4)


def _dev(a):
    """NumPy -> device array without a compile (``jnp.asarray`` compiles once per shape)."""
    return jax.device_put(np.ascontiguousarray(a))


def _group(kind, idx, z, W):
    """A :class:`FactorGroup` from arrays already validated here (no JAX compile on load)."""
    return FactorGroup(kind=kind, indices=tuple(_dev(a.astype(np.int32)) for a in idx),
                       measurement=_dev(np.asarray(z, np.float64)),
                       sqrt_info=_dev(np.asarray(W, np.float64)),
                       weight=_dev(np.ones(z.shape[0])))


def _initialise(pval, lval, groups):
    """Fill NaN (created) vertices: poses by a BFS spanning tree of the between edges."""
    from collections import deque

    pval, lval = pval.copy(), lval.copy()
    bet = [g for g in groups if g.kind == "between"]
    n = pval.shape[0]
    adj = [[] for _ in range(n)]
    if bet:
        gi, gj = (np.asarray(a) for a in bet[0].indices)
        z = np.asarray(bet[0].measurement)
        for e, (a, b) in enumerate(zip(gi.tolist(), gj.tolist())):
            adj[a].append((b, e, True))
            adj[b].append((a, e, False))
    done = ~np.isnan(pval).any(1)
    queue = deque(np.flatnonzero(done).tolist())
    while True:
        while queue:
            a = queue.popleft()
            for b, e, forward in adj[a]:
                if done[b]:
                    continue
                if forward:
                    pval[b] = _np_compose(pval[a], z[e])
                else:
                    pval[b] = _np_compose(pval[a], _np_inverse(z[e]))
                done[b] = True
                queue.append(b)
        rest = np.flatnonzero(~done)
        if not rest.size:
            break
        pval[rest[0]] = 0.0  # a component without a defined vertex: start at the origin
        done[rest[0]] = True
        queue.append(int(rest[0]))
    missing = np.isnan(lval).any(1)
    if missing.any():
        for g in groups:
            if g.kind != "point":
                continue
            pi, li = (np.asarray(a) for a in g.indices)
            z = np.asarray(g.measurement)
            for a, b, zz in zip(pi.tolist(), li.tolist(), z):
                if missing[b]:
                    c, s_ = np.cos(pval[a, 2]), np.sin(pval[a, 2])
                    lval[b] = pval[a, :2] + np.array([c * zz[0] - s_ * zz[1], s_ * zz[0] + c * zz[1]])
                    missing[b] = False
    return pval, lval


def _initial_guess(pid, pval, lval, groups, init, name, eline, err):
    """``--init odometry`` / ``spanning-tree`` (see :func:`read_g2o`): ``(poses, points, components)``."""
    from collections import deque

    n = pid.size
    order = np.argsort(pid, kind="stable")          # pose indices in ascending id order
    bet = [g for g in groups if g.kind == "between"]
    gi = np.asarray(bet[0].indices[0]) if bet else np.zeros(0, int)
    gj = np.asarray(bet[0].indices[1]) if bet else np.zeros(0, int)
    z = np.asarray(bet[0].measurement) if bet else np.zeros((0, 3))
    pval = np.full((n, 3), np.nan)
    ncomp = 0
    if init == "odometry":
        if n:
            pval[order[0]] = 0.0
            ncomp = 1
        fwd = {(a, b): e for e, (a, b) in reversed(list(enumerate(zip(gi.tolist(), gj.tolist()))))}
        for a, b in zip(order[:-1].tolist(), order[1:].tolist()):
            if (a, b) in fwd:
                pval[b] = _np_compose(pval[a], z[fwd[(a, b)]])
            elif (b, a) in fwd:
                pval[b] = _np_compose(pval[a], _np_inverse(z[fwd[(b, a)]]))
            else:
                raise G2oError(f"{name}: --init odometry: no EDGE_SE2 between consecutive pose "
                               f"ids {int(pid[a])} and {int(pid[b])}; use --init spanning-tree")
    else:
        adj = [[] for _ in range(n)]
        for e, (a, b) in enumerate(zip(gi.tolist(), gj.tolist())):
            adj[a].append((b, e, True))
            adj[b].append((a, e, False))
        done = np.zeros(n, bool)
        for root in order.tolist():
            if done[root]:
                continue
            ncomp += 1
            pval[root] = 0.0
            done[root] = True
            queue = deque([root])
            while queue:
                a = queue.popleft()
                for b, e, forward in adj[a]:
                    if not done[b]:
                        pval[b] = _np_compose(pval[a], z[e] if forward else _np_inverse(z[e]))
                        done[b] = True
                        queue.append(b)
    lval = np.asarray(lval, float).copy()
    for g in groups:  # observed points are re-initialised in the new pose frame
        if g.kind == "point":
            lval[np.asarray(g.indices[1])] = np.nan
    pval_, lval_ = _initialise(pval, lval, [g for g in groups if g.kind == "point"])
    return pval_, lval_, ncomp


def _np_compose(a, b):
    c, s = np.cos(a[2]), np.sin(a[2])
    t = a[2] + b[2]
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1],
                     np.arctan2(np.sin(t), np.cos(t))])


def _np_inverse(a):
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.array([-c * a[0] - s * a[1], s * a[0] - c * a[1], -a[2]])


def _ints(fields, line_idx, tag, err):
    try:
        return np.asarray(fields, dtype=np.int64)
    except (ValueError, OverflowError):
        for f_ in fields:
            try:
                v = int(f_)
            except ValueError:
                raise err(line_idx, f"{tag}: vertex id {str(f_)!r} is not an integer") from None
            if not -2 ** 63 <= v < 2 ** 63:
                raise err(line_idx, f"{tag}: vertex id {str(f_)!r} is out of range "
                                    "(ids are 64-bit integers)") from None
        raise


def _parse_block(tag, toks, line_idx, err):
    """Rows of one record type -> (ids (k, nid) int64, floats (k, nf) float64, line indices)."""
    nf, nid = _FIELDS[tag], _NIDS[tag]
    if not toks:
        return (np.zeros((0, nid), np.int64), np.zeros((0, nf - 1 - nid)), line_idx)
    lens = np.fromiter((len(t) for t in toks), dtype=np.int64, count=len(toks))
    if np.any(lens != nf):
        b = int(np.flatnonzero(lens != nf)[0])
        what = "too few" if lens[b] < nf else "too many"
        raise err(int(line_idx[b]), f"{tag}: {what} fields (expected {nf} including the tag, "
                                    f"got {int(lens[b])})")
    arr = np.asarray(toks, dtype=object)[:, 1:].astype(str)
    try:
        ids = arr[:, :nid].astype(np.int64)
    except (ValueError, OverflowError):
        for r in range(arr.shape[0]):
            _ints(arr[r, :nid], int(line_idx[r]), tag, err)
        raise
    try:
        vals = arr[:, nid:].astype(np.float64)
    except ValueError:
        for r in range(arr.shape[0]):
            for c, s in enumerate(arr[r, nid:]):
                try:
                    float(s)
                except ValueError:
                    raise err(int(line_idx[r]), f"{tag}: field {nid + c + 2} ({str(s)!r}) is not "
                                                "a number") from None
        raise
    bad = ~np.isfinite(vals)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise err(int(line_idx[r]), f"{tag}: field {nid + c + 2} is {str(arr[r, nid + c])!r} "
                                    "(NaN or infinite values are not allowed)")
    return ids, vals, line_idx


_TRIU = {3: np.triu_indices(3), 2: np.triu_indices(2)}


def _sqrt_info(upper, d, line_idx, tag, err):
    """Upper-triangle rows ``(k, d(d+1)/2)`` -> upper-triangular ``W`` ``(k, d, d)``, ``W^T W = Omega``."""
    k = upper.shape[0]
    r, c = _TRIU[d]
    om = np.zeros((k, d, d))
    om[:, r, c] = upper
    om[:, c, r] = upper
    ev = np.linalg.eigvalsh(om)
    bad = ~(ev[:, 0] > 0)
    if bad.any():
        b = int(np.flatnonzero(bad)[0])
        raise err(int(line_idx[b]), f"{tag}: information matrix is not positive definite "
                                    f"(smallest eigenvalue {ev[b, 0]:.6g})")
    L = np.linalg.cholesky(om)
    return np.swapaxes(L, -1, -2)


# --- writing ----------------------------------------------------------------------------

def _fmt(a) -> list:
    return [repr(float(x)) for x in a]


def format_g2o(graph: G2oGraph, values: Values | None = None) -> str:
    """The file's text with every vertex line replaced by ``values`` (default: initial).

    All other lines (edges, FIX, comments, unknown records) are kept verbatim. Floats are
    written with Python's shortest round-trip repr, so reading back gives the same values.
    """
    values = graph.values if values is None else values
    poses = np.asarray(values.poses, dtype=np.float64)
    points = np.asarray(values.points, dtype=np.float64).reshape(-1, 2)
    if poses.shape != (graph.num_poses, 3) or points.shape != (graph.num_points, 2):
        raise ValueError(f"format_g2o: values have shapes {poses.shape}, {points.shape}; "
                         f"{graph.path} has {graph.num_poses} poses and {graph.num_points} points")
    if not (np.all(np.isfinite(poses)) and np.all(np.isfinite(points))):
        raise ValueError("format_g2o: non-finite values")
    out = list(graph.lines)
    head = []  # created vertices (line -1) go first, poses then points, in index order
    for n, vid, (x, y, t) in zip(graph.pose_lines.tolist(), graph.pose_ids.tolist(), poses.tolist()):
        rec = f"VERTEX_SE2 {vid} {x!r} {y!r} {t!r}"
        if n < 0:
            head.append(rec)
        else:
            out[n] = rec
    for n, vid, (x, y) in zip(graph.point_lines.tolist(), graph.point_ids.tolist(), points.tolist()):
        rec = f"VERTEX_XY {vid} {x!r} {y!r}"
        if n < 0:
            head.append(rec)
        else:
            out[n] = rec
    out = head + out
    return "\n".join(out) + ("\n" if out else "")


def write_g2o(path, graph: G2oGraph, values: Values | None = None) -> None:
    """Write ``graph`` with vertex ``values`` to ``path`` atomically (temp file + rename).

    Every input line is kept: vertices get the new values with their original ids, all
    other records are written verbatim.
    """
    from .atomic import atomic_write

    atomic_write(path, format_g2o(graph, values))


# --- GTSAM bridge (cross-checks and benchmarks; gtsam is an optional dependency) ---------

def to_gtsam(graph: G2oGraph, values: Values | None = None, *, gauge_sigma: float = 1e-6,
             se2: str = "native"):
    """The same problem as a GTSAM factor graph, keys = g2o vertex ids.

    - ``EDGE_SE2`` / ``EDGE_PRIOR_SE2`` with ``se2="native"``: ``BetweenFactorPose2`` /
      ``PriorFactorPose2``, noise ``Gaussian.Information(Omega)``. GTSAM's error is
      ``Logmap(z^-1 x_i^-1 x_j)`` (``Logmap(z^-1 x)`` for priors), g2o's ``t2v(...)``: the
      same zero set, equal up to the translation being multiplied by ``V(theta_e)^-1``
      (:func:`gtsam_error_from_g2o`), so the costs differ slightly away from a
      zero-residual fit. With ``se2="g2o"``: ``CustomFactor`` s with g2o's exact ``t2v``
      error (Jacobians from GTSAM's ``between`` chain rule; Python callbacks, slow): GTSAM
      then minimises exactly g2o's cost.
    - ``EDGE_SE2_XY`` -> ``CustomFactor`` with g2o's exact error ``x_i^-1 l_j - z``
      (Python callback: slow, but the same cost function).
    - fixed vertices (FIX, gauge) -> priors with standard deviation ``gauge_sigma``, in a
      separate graph so costs can be compared without them.

    Returns:
        ``(cost_graph, gauge_graph, initial)``: two ``gtsam.NonlinearFactorGraph`` and the
        ``gtsam.Values`` at ``values`` (default: the file's initial values). Solve
        ``cost_graph + gauge_graph``; ``2 * cost_graph.error(v)`` is GTSAM's chi2.
    """
    import gtsam

    v = graph.values if values is None else values
    poses, points = np.asarray(v.poses), np.asarray(v.points).reshape(-1, 2)
    pid, lid = graph.pose_ids.tolist(), graph.point_ids.tolist()
    initial = gtsam.Values()
    for k, p in zip(pid, poses):
        initial.insert(k, gtsam.Pose2(*p))
    for k, p in zip(lid, points):
        initial.insert(k, np.asarray(p, dtype=np.float64))
    fg, gauge = gtsam.NonlinearFactorGraph(), gtsam.NonlinearFactorGraph()
    Gauss = gtsam.noiseModel.Gaussian.Information
    for g in graph.problem.groups:
        z = np.asarray(g.measurement)
        W = np.asarray(g.sqrt_info)
        info = np.einsum("kji,kjl->kil", W, W)
        idx = [np.asarray(a).tolist() for a in g.indices]
        keep = np.asarray(g.weight) > 0
        if se2 not in ("native", "g2o"):
            raise ValueError(f"to_gtsam: se2 must be 'native' or 'g2o', got {se2!r}")
        for n in np.flatnonzero(keep).tolist():
            if g.kind == "between" and se2 == "native":
                fg.add(gtsam.BetweenFactorPose2(pid[idx[0][n]], pid[idx[1][n]],
                                                gtsam.Pose2(*z[n]), Gauss(info[n])))
            elif g.kind == "between":
                fg.add(gtsam.CustomFactor(Gauss(info[n]), [pid[idx[0][n]], pid[idx[1][n]]],
                                          _se2_error(gtsam.Pose2(*z[n]))))
            elif g.kind == "prior" and se2 == "native":
                fg.add(gtsam.PriorFactorPose2(pid[idx[0][n]], gtsam.Pose2(*z[n]), Gauss(info[n])))
            elif g.kind == "prior":
                fg.add(gtsam.CustomFactor(Gauss(info[n]), [pid[idx[0][n]]],
                                          _se2_error(gtsam.Pose2(*z[n]))))
            elif g.kind == "point":
                fg.add(gtsam.CustomFactor(Gauss(info[n]), [pid[idx[0][n]], lid[idx[1][n]]],
                                          _xy_error(z[n].copy())))
            else:  # not produced by the reader
                raise ValueError(f"to_gtsam: factor kind {g.kind!r} has no GTSAM counterpart here")
    fixed_p = np.flatnonzero(np.asarray(graph.problem.fixed_poses)).tolist()
    fixed_l = np.flatnonzero(np.asarray(graph.problem.fixed_points)).tolist()
    for i in fixed_p:
        gauge.add(gtsam.PriorFactorPose2(pid[i], gtsam.Pose2(*poses[i]),
                                         gtsam.noiseModel.Isotropic.Sigma(3, gauge_sigma)))
    for i in fixed_l:
        gauge.add(gtsam.PriorFactorPoint2(lid[i], points[i],
                                          gtsam.noiseModel.Isotropic.Sigma(2, gauge_sigma)))
    return fg, gauge, initial


def _se2_error(z):
    """g2o's ``t2v(z^-1 x_i^-1 x_j)`` (two keys) or ``t2v(z^-1 x)`` (one key) for CustomFactor."""
    def error(this, v, H):
        keys = this.keys()
        want = H is not None
        Hz = np.zeros((3, 3), order="F")
        Hr = np.zeros((3, 3), order="F")
        if len(keys) == 2:
            xi, xj = v.atPose2(keys[0]), v.atPose2(keys[1])
            H1 = np.zeros((3, 3), order="F")
            H2 = np.zeros((3, 3), order="F")
            rel = xi.between(xj, H1, H2) if want else xi.between(xj)
        else:
            rel = v.atPose2(keys[0])
        T = z.between(rel, Hz, Hr) if want else z.between(rel)
        e = np.array([T.x(), T.y(), T.theta()])
        if want:
            # t2v under T <- T Exp(xi): d[t, theta] = [[R_T, 0], [0, 1]] dxi
            c, s_ = np.cos(T.theta()), np.sin(T.theta())
            D = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
            if len(keys) == 2:
                H[0], H[1] = D @ Hr @ H1, D @ Hr @ H2
            else:
                H[0] = D @ Hr
        return e
    return error


def _xy_error(z):
    def error(this, v, H):
        kp, kl = this.keys()
        p, l = v.atPose2(kp), v.atPoint2(kl)
        if H is None:
            return p.transformTo(l) - z
        H1 = np.zeros((2, 3), order="F")
        H2 = np.zeros((2, 2), order="F")
        e = p.transformTo(l, H1, H2) - z
        H[0], H[1] = H1, H2
        return e
    return error


def from_gtsam(graph: G2oGraph, result) -> Values:
    """jaxsam :class:`Values` (pose and point order of ``graph``) from GTSAM ``Values``."""
    poses = np.array([[p.x(), p.y(), p.theta()] for p in
                      (result.atPose2(k) for k in graph.pose_ids.tolist())]).reshape(-1, 3)
    points = np.array([result.atPoint2(k) for k in graph.point_ids.tolist()]).reshape(-1, 2)
    return Values(poses, points)


def gtsam_error_from_g2o(e):
    """GTSAM's Pose2 error ``Logmap(T)`` from g2o's ``t2v(T) = [t, theta]`` ``(..., 3)``.

    ``Logmap = [V(theta)^-1 t, theta]`` with ``V^-1 = (theta/2) [[cot(theta/2), 1],
    [-1, cot(theta/2)]]`` (NumPy; used to evaluate GTSAM's cost with jaxsam's errors).
    """
    e = np.asarray(e, dtype=np.float64)
    th = e[..., 2]
    h = 0.5 * th
    small = np.abs(th) < 1e-8
    a = np.where(small, 1.0 - th ** 2 / 12.0, h / np.tan(np.where(small, 1.0, h)))
    x, y = e[..., 0], e[..., 1]
    return np.stack([a * x + h * y, -h * x + a * y, th], -1)


def problem_to_g2o(problem: Problem, values: Values) -> str:
    """A problem and its values as g2o text: ``VERTEX_SE2`` / ``VERTEX_XY`` (ids: poses
    ``0..N-1``, points ``N..N+M-1``), one edge per factor of a kind with a g2o tag
    (``between`` -> ``EDGE_SE2``, ``point`` -> ``EDGE_SE2_XY``, ``prior`` ->
    ``EDGE_PRIOR_SE2``; information ``W^T W`` upper-triangular, row-major, times the
    weight squared), and ``FIX`` for fixed variables. Masked factors (weight 0) are left out.

    Raises:
        ValueError: a factor kind with no g2o tag (e.g. a user-declared kind), a variable type
            g2o cannot hold, or a robust kernel (g2o files carry none).
    """
    lay = problem.layout
    if any(c for c in lay.counts[2:]):
        names = [t.name for t, c in zip(lay.types[2:], lay.counts[2:]) if c]
        raise ValueError(f"problem_to_g2o: g2o has no vertex type for {', '.join(names)}")
    N = problem.num_poses
    lines = [f"VERTEX_SE2 {i} {x!r} {y!r} {t!r}" for i, (x, y, t) in enumerate(np.asarray(values.poses).tolist())]
    lines += [f"VERTEX_XY {N + i} {x!r} {y!r}" for i, (x, y) in enumerate(np.asarray(values.points).tolist())]
    for g in problem.groups:
        tag = g.spec.g2o
        if tag is None:
            raise ValueError(f"problem_to_g2o: factor kind {g.kind!r} has no g2o tag "
                             "(declare it with @factor(..., g2o='TAG') if g2o has one)")
        if g.robust is not None:
            raise ValueError(f"problem_to_g2o: {g.kind} factors have a robust kernel, which g2o files do not carry")
        ids = [np.asarray(i) + (N if t is Point2 else 0) for t, i in zip(g.variable_types, g.indices)]
        W = np.asarray(g.sqrt_info) * np.asarray(g.weight)[:, None, None]
        info = np.einsum("kji,kjl->kil", W, W)
        iu = np.triu_indices(g.dim)
        for k in np.flatnonzero(np.asarray(g.weight) != 0):
            vals = " ".join(repr(float(v)) for v in np.asarray(g.measurement[k]).reshape(-1))
            inf = " ".join(repr(float(v)) for v in info[k][iu])
            lines.append(f"{tag} {' '.join(str(int(a[k])) for a in ids)} {vals} {inf}")
    for t, f, o in ((Pose2, problem.fixed_poses, 0), (Point2, problem.fixed_points, N)):
        lines += [f"FIX {o + int(i)}" for i in np.flatnonzero(np.asarray(f))]
    return "\n".join(lines) + "\n"

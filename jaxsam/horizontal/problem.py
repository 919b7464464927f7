"""A smoothing problem: typed variables and factor groups, one column layout, as one pytree.

Unknowns ``theta`` (paper eq. 1): variables of several types
(:mod:`jaxsam.horizontal.variables`): ``poses`` ``(num_poses, 3)`` ``[x, y, psi]`` (m, m,
rad) of every vehicle, anchors included, ``points`` ``(num_points, 2)`` landmark positions
(m), and any other declared type (a range bias, a clock offset, ...).

The :class:`Layout` is computed once by :func:`make_problem`: the flat variable vector
holds the types in order (poses, then points, then the other types in the order given),
``dim`` columns per variable. Every linear solver, the adjoint, the tuning code and the
association read their columns from it (:meth:`Layout.group_columns`); nothing else
derives them.

The gauge is read from the graph (:func:`make_problem`, ``gauge="auto"``): a factor on a
single variable is a prior; each connected component of the factor graph with no prior and
no fixed variable gets one fixed pose (with a warning naming it); a variable no factor
touches is held at its initial value (with a warning) and is never the gauge of the rest.

The problem holds only arrays and static sizes, so one compiled solve serves every problem
of the same structure (same kinds and numbers of factors), and problems that share their
index arrays stack along a leading axis (:func:`stack_problems`) for a ``vmap`` batch.
"""

from __future__ import annotations

import dataclasses
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .factors import FactorGroup
from .variables import Point2, Pose2, Values, VariableType

__all__ = ["Values", "Layout", "Problem", "make_problem", "gauge_from_graph", "stack_problems", "problem_batch_axes",
           "cost", "residuals", "dof", "check_values"]


@dataclasses.dataclass(frozen=True)
class Layout:
    """Where every variable's tangent columns sit in the flat vector (static, hashable).

    Attributes:
        types: the variable types, in column order (``Pose2``, ``Point2``, then others).
        counts: number of variables of each type.
    """

    types: tuple
    counts: tuple

    @property
    def offsets(self) -> tuple:
        out, o = [], 0
        for t, c in zip(self.types, self.counts):
            out.append(o)
            o += t.dim * c
        return tuple(out)

    @property
    def num_variables(self) -> int:
        return sum(t.dim * c for t, c in zip(self.types, self.counts))

    def position(self, vtype) -> int:
        name = vtype if isinstance(vtype, str) else vtype.name
        for i, t in enumerate(self.types):
            if t.name == name:
                return i
        raise ValueError(f"the problem has no variables of type {name!r} "
                         f"(types: {', '.join(t.name for t in self.types)})")

    def count(self, vtype) -> int:
        return self.counts[self.position(vtype)]

    def columns(self, vtype, idx, xp=jnp):
        """``(k, dim)`` flat columns of variables ``idx`` of type ``vtype`` (``xp``: jnp or np)."""
        i = self.position(vtype)
        t = self.types[i]
        idx = xp.asarray(idx)
        return self.offsets[i] + t.dim * idx[:, None] + xp.arange(t.dim)[None, :]

    def group_columns(self, group, xp=jnp):
        """``(k, D)`` flat columns of each factor's concatenated slots (``D`` = sum of dims)."""
        parts = [self.columns(t, idx, xp) for t, idx in zip(group.variable_types, group.indices)]
        return xp.concatenate(parts, 1)

    def flatten(self, values: Values):
        """The flat vector ``(n,)`` of ``values``."""
        parts = [values[t].reshape(-1) for t, c in zip(self.types, self.counts)]
        return jnp.concatenate(parts) if parts else jnp.zeros((0,))

    def unflatten(self, x) -> Values:
        """:class:`Values` from a flat vector (or tangent step) ``x`` ``(n,)``."""
        out = {}
        for t, c, o in zip(self.types, self.counts, self.offsets):
            out[t.name] = x[o:o + t.dim * c].reshape(c, t.dim)
        extra = {k: v for k, v in out.items() if k not in (Pose2.name, Point2.name)}
        return Values(out[Pose2.name], out[Point2.name], extra)

    def retract(self, values: Values, delta) -> Values:
        """``values`` moved by the flat tangent step ``delta`` (each type's retraction)."""
        d = self.unflatten(delta)
        moved = {t.name: t.retract(values[t], d[t]) for t in self.types}
        extra = {k: v for k, v in moved.items() if k not in (Pose2.name, Point2.name)}
        return Values(moved[Pose2.name], moved[Point2.name], extra)

    def describe(self, column: int) -> str:
        """``"pose 4"``, ``"point 0"``, ... for a flat column."""
        for t, c, o in zip(self.types, self.counts, self.offsets):
            if o <= column < o + t.dim * c:
                return f"{t.name} {(column - o) // t.dim}"
        return f"column {column}"


def _layout(num_poses, num_points, variables=None) -> Layout:
    types, counts = [Pose2, Point2], [int(num_poses), int(num_points)]
    for t, c in (variables or {}).items():
        if not (isinstance(t, type) and issubclass(t, VariableType)):
            raise ValueError(f"make_problem: variables keys must be variable types, got {t!r}")
        if t.name in (Pose2.name, Point2.name) or t.name in [u.name for u in types]:
            raise ValueError(f"make_problem: variable type {t.name!r} given twice")
        if int(c) < 0:
            raise ValueError(f"make_problem: negative count {c} for {t.name}")
        types.append(t)
        counts.append(int(c))
    return Layout(tuple(types), tuple(counts))


class Problem(eqx.Module):
    """Factor groups over typed variables.

    Attributes:
        groups: tuple of :class:`FactorGroup`.
        layout: the static :class:`Layout` (types, counts, columns).
        fixed: one ``(count,)`` bool array per type of the layout: variables held at their
            initial value (gauge, anchors).
        gauge_note: static text saying how the gauge was fixed (empty if by the user).

    ``Problem(groups=..., num_poses=N, num_points=M, fixed_poses=..., fixed_points=...)``
    builds a poses-and-points problem without checks; use :func:`make_problem`.
    """

    groups: tuple
    layout: Layout = eqx.field(static=True)
    fixed: tuple
    gauge_note: str = eqx.field(static=True, default="")

    def __init__(self, groups, num_poses=None, num_points=None, fixed_poses=None, fixed_points=None,
                 gauge_note="", *, layout=None, fixed=None):
        self.groups = tuple(groups)
        self.layout = _layout(num_poses or 0, num_points or 0) if layout is None else layout
        if fixed is None:
            fixed = (fixed_poses, fixed_points) + tuple(
                jnp.zeros((c,), bool) for c in self.layout.counts[2:])
        self.fixed = tuple(fixed)
        self.gauge_note = gauge_note

    @property
    def num_poses(self) -> int:
        return self.layout.counts[0]

    @property
    def num_points(self) -> int:
        return self.layout.counts[1]

    @property
    def fixed_poses(self):
        return self.fixed[0]

    @property
    def fixed_points(self):
        return self.fixed[1]

    @property
    def num_variables(self) -> int:
        return self.layout.num_variables

    @property
    def num_residuals(self) -> int:
        return sum(g.size * g.dim for g in self.groups)

    def free_mask(self) -> jax.Array:
        """``(n,)`` float: 1 for free scalar variables, 0 for fixed ones."""
        parts = [jnp.repeat(~jnp.asarray(f, bool), t.dim) for t, f in zip(self.layout.types, self.fixed)]
        return jnp.concatenate(parts).astype(jnp.float64) if parts else jnp.zeros((0,))


def _concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _mask(fixed, n, name):
    if fixed is None:
        return np.zeros(n, bool)
    a = np.asarray(fixed)
    if a.dtype == bool:
        if a.shape != (n,):
            raise ValueError(f"make_problem: {name} mask must have shape ({n},), got {a.shape}")
        return a.copy()
    m = np.zeros(n, bool)
    a = a.astype(np.int64).ravel()
    if a.size and (a.max() >= n or a.min() < 0):
        raise ValueError(f"make_problem: {name} refers to unknown id {int(a[(a >= n) | (a < 0)][0])} "
                         f"(the problem has {n})")
    m[a] = True
    return m


def gauge_from_graph(layout: Layout, groups, masks):
    """Fix one pose per prior-free connected component and every untouched free variable.

    Returns ``(masks, notes)`` (NumPy); see the module docstring for the rule.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    starts = np.cumsum((0,) + layout.counts)
    total = int(starts[-1])
    if total == 0:
        return masks, []
    touched = np.zeros(total, bool)
    prior = np.concatenate(masks) if masks else np.zeros(0, bool)
    prior = prior.copy()
    rows, cols = [], []
    for g in groups:
        ids = [starts[layout.position(t)] + np.asarray(idx, np.int64).reshape(-1)
               for t, idx in zip(g.variable_types, g.indices)]
        for a in ids:
            touched[a] = True
        if len(ids) == 1:
            prior[ids[0]] = True
        for a in ids[1:]:
            rows.append(ids[0])
            cols.append(a)
    r = np.concatenate(rows) if rows else np.zeros(0, np.int64)
    c = np.concatenate(cols) if cols else np.zeros(0, np.int64)
    graph = coo_matrix((np.ones(r.size), (r, c)), shape=(total, total))
    ncomp, label = connected_components(graph, directed=False)
    fixed = np.concatenate(masks)
    notes = []

    def name(node):
        k = int(np.searchsorted(starts, node, side="right") - 1)
        return f"{layout.types[k].name} {int(node - starts[k])}"

    lone = np.flatnonzero(~touched & ~fixed)
    if lone.size:
        shown = ", ".join(name(v) for v in lone[:5]) + (f" and {lone.size - 5} more" if lone.size > 5 else "")
        notes.append(f"{lone.size} variable(s) touched by no factor are held at their initial value: {shown}")
        fixed[lone] = True
    anchored = np.zeros(ncomp, bool)
    anchored[label[prior | fixed]] = True
    live = np.zeros(ncomp, bool)
    live[label[touched]] = True
    need = np.flatnonzero(live & ~anchored)
    if need.size:
        pose_nodes = np.arange(starts[0], starts[1])
        size = np.bincount(label, minlength=ncomp)
        picks = []
        for comp in need:       # one per prior-free component (a handful, not per variable)
            members = np.flatnonzero(label == comp)
            poses = members[(members >= starts[0]) & (members < starts[1])] if pose_nodes.size else members[:0]
            node = int(poses[0] if poses.size else members[0])
            fixed[node] = True
            picks.append(f"{name(node)} fixed (gauge of a component of {int(size[comp])} variables)")
        head = ("no prior and no fixed variable" if ncomp - (~live).sum() == 1 and need.size == 1
                else f"{need.size} connected component(s) have no prior")
        notes.append(f"{head}: holding {', '.join(picks[:5])}"
                     f"{f' and {len(picks) - 5} more' if len(picks) > 5 else ''}")
    out = [fixed[starts[i]:starts[i + 1]] for i in range(len(layout.types))]
    return out, notes


def make_problem(num_poses: int = 0, num_points: int = 0, groups=(), *, fixed_poses=None,
                 fixed_points=None, variables=None, fixed=None, gauge: str = "auto") -> Problem:
    """Build and validate a :class:`Problem`.

    Args:
        num_poses, num_points: numbers of :class:`~jaxsam.horizontal.variables.Pose2` and
            ``Point2`` variables.
        groups: iterable of :class:`FactorGroup` (empty groups are dropped).
        fixed_poses, fixed_points: indices (or a bool mask) of poses / points held fixed.
        variables: ``{VariableType: count}`` for the other types the factors use.
        fixed: ``{VariableType: indices or mask}`` held fixed, for any type.
        gauge: ``"auto"`` (default): the gauge read from the graph (module docstring), with
            a warning for every component fixed this way; ``"none"``: leave it (the normal
            equations may then be singular).

    Raises:
        ValueError: an index out of range, a variable type without a count, an unknown
            gauge option, or sizes that do not match.
    """
    num_poses, num_points = int(num_poses), int(num_points)
    if num_poses < 0 or num_points < 0:
        raise ValueError("make_problem: num_poses and num_points must be >= 0")
    if gauge not in ("auto", "none"):
        raise ValueError(f"make_problem: gauge must be 'auto' or 'none', got {gauge!r}")
    layout = _layout(num_poses, num_points, variables)
    groups = tuple(g for g in groups if g.size > 0)
    concrete = True
    for g in groups:
        if not isinstance(g, FactorGroup):
            raise ValueError(f"make_problem: expected FactorGroup, got {type(g).__name__}")
        for pos, (t, idx) in enumerate(zip(g.variable_types, g.indices)):
            try:
                n = layout.count(t)
            except ValueError:
                raise ValueError(f"make_problem: {g.kind} factors use variables of type {t.name!r}: "
                                 f"give their number in variables={{{t.__name__}: n}}") from None
            if not _concrete(idx):
                concrete = False
                continue
            a = np.asarray(idx)
            if a.size and (a.max() >= n or a.min() < 0):
                bad = int(a[(a >= n) | (a < 0)][0])
                raise ValueError(f"make_problem: {g.kind} factor slot {pos} ({t.name}) refers to "
                                 f"unknown {t.name} id {bad} (the problem has {n} {t.name}s)")
    masks = [_mask(fixed_poses, num_poses, "fixed_poses"), _mask(fixed_points, num_points, "fixed_points")]
    masks += [np.zeros(c, bool) for c in layout.counts[2:]]
    for t, ids in (fixed or {}).items():
        i = layout.position(t)
        masks[i] = masks[i] | _mask(ids, layout.counts[i], f"fixed[{t.name}]")
    note = ""
    if gauge == "auto":
        if concrete:
            masks, notes = gauge_from_graph(layout, groups, masks)
        else:   # traced index arrays (a problem built inside jit): the simple rule
            notes = []
            if not any(g.is_prior for g in groups) and not any(m.any() for m in masks) and num_poses > 0:
                masks[0][0] = True
                notes = ["no prior and no fixed variable: holding pose 0 fixed (gauge)"]
        note = "; ".join(notes)
        for n_ in notes:
            warnings.warn(f"jaxsam: {n_}", stacklevel=2)
    return Problem(groups=groups, layout=layout, fixed=tuple(jnp.asarray(m) for m in masks), gauge_note=note)


def check_values(problem: Problem, values: Values) -> Values:
    """Validate initial values (shapes, finiteness) outside jit; returns float64 arrays."""
    lay = problem.layout
    extra_in = dict(getattr(values, "extra", None) or {})
    out = {}
    for t, c in zip(lay.types, lay.counts):
        if t.name == Pose2.name:
            a = values.poses
        elif t.name == Point2.name:
            a = values.points
        else:
            if t.name not in extra_in:
                raise ValueError(f"values.extra: missing {t.name!r} ({c}, {t.dim}) initial values")
            a = extra_in.pop(t.name)
        if np.size(a) == 0 and c == 0:
            a = jnp.zeros((0, t.dim))
        arr = jnp.asarray(a, dtype=jnp.float64)
        if arr.shape != (c, t.dim):
            what = {"pose": "poses", "point": "points"}.get(t.name, f"extra[{t.name!r}]")
            raise ValueError(f"values.{what}: expected shape ({c}, {t.dim}), got {arr.shape}")
        # NumPy on concrete inputs only: inside a jit trace even a captured constant's
        # jnp result is a tracer
        if _concrete(a) and not np.all(np.isfinite(np.asarray(a))):
            raise ValueError(f"values.{t.name}: non-finite initial value")
        out[t.name] = arr
    if extra_in:
        raise ValueError(f"values.extra: unknown variable type(s) {sorted(extra_in)} for this problem")
    extra = {k: v for k, v in out.items() if k not in (Pose2.name, Point2.name)}
    return Values(out[Pose2.name], out[Point2.name], extra)


def residuals(problem: Problem, values: Values) -> jax.Array:
    """Stacked whitened residual vector ``r(theta)`` (paper eq. 2), unit covariance."""
    parts = [g.whitened(values).reshape(-1) for g in problem.groups]
    return jnp.concatenate(parts) if parts else jnp.zeros((0,))


def cost(problem: Problem, values: Values) -> jax.Array:
    """``chi2 = sum r^2``: twice the negative log-likelihood up to a constant (eq. 1)."""
    return sum((jnp.sum(g.whitened(values) ** 2) for g in problem.groups), jnp.zeros(()))


def dof(problem: Problem) -> jax.Array:
    """Degrees of freedom of chi2: active residuals minus free variables."""
    m = sum(jnp.sum(g.weight > 0) * g.dim for g in problem.groups)
    return m - jnp.sum(problem.free_mask())


def stack_problems(problems) -> Problem:
    """Stack problems of one structure (same kinds, sizes and index arrays) for ``vmap``.

    Measurements, square-root informations and weights gain a leading batch axis; the
    index arrays, fixed masks and robust kernels are shared. Use with
    :func:`problem_batch_axes`.

    Raises:
        ValueError: the problems differ in structure (naming the first difference).
    """
    problems = list(problems)
    if not problems:
        raise ValueError("stack_problems: no problems given")
    p0 = problems[0]
    for n, p in enumerate(problems[1:], 1):
        if p.layout != p0.layout:
            raise ValueError(f"stack_problems: problem {n} has variables {p.layout.counts} of types "
                             f"{[t.name for t in p.layout.types]}, problem 0 has {p0.layout.counts} "
                             f"of {[t.name for t in p0.layout.types]} (poses / points first)")
        if [(g.kind, g.size) for g in p.groups] != [(g.kind, g.size) for g in p0.groups]:
            raise ValueError(f"stack_problems: problem {n} has factor groups "
                             f"{[(g.kind, g.size) for g in p.groups]}, problem 0 has "
                             f"{[(g.kind, g.size) for g in p0.groups]}")
        for g, g0 in zip(p.groups, p0.groups):
            for a, b in zip(g.indices, g0.indices):
                if not np.array_equal(np.asarray(a), np.asarray(b)):
                    raise ValueError(f"stack_problems: problem {n} connects its {g.kind} factors "
                                     "to other variables than problem 0 (different graph)")
        if not all(np.array_equal(a, b) for a, b in zip(p.fixed, p0.fixed)):
            raise ValueError(f"stack_problems: problem {n} fixes other variables than problem 0")
    groups = []
    for gi, g0 in enumerate(p0.groups):
        groups.append(FactorGroup(
            kind=g0.spec, indices=g0.indices,
            measurement=jnp.stack([p.groups[gi].measurement for p in problems]),
            sqrt_info=jnp.stack([p.groups[gi].sqrt_info for p in problems]),
            weight=jnp.stack([p.groups[gi].weight for p in problems]),
            robust=g0.robust))
    return Problem(groups=tuple(groups), layout=p0.layout, fixed=p0.fixed, gauge_note=p0.gauge_note)


def problem_batch_axes(problem: Problem) -> Problem:
    """``in_axes`` for ``jax.vmap`` over a stacked problem: 0 for data, None for structure."""
    groups = tuple(FactorGroup(kind=g.spec, indices=tuple(None for _ in g.indices),
                               measurement=0, sqrt_info=0, weight=0) for g in problem.groups)
    return Problem(groups=groups, layout=problem.layout, fixed=tuple(None for _ in problem.fixed),
                   gauge_note=problem.gauge_note)

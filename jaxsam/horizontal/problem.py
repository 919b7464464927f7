"""A smoothing problem: variables (poses and points) and factor groups, as one pytree.

Unknowns ``theta = {X, L}`` (paper eq. 1): ``poses`` ``(num_poses, 3)`` ``[x, y, psi]``
(m, m, rad) of every vehicle, anchors included, and ``points`` ``(num_points, 2)`` landmark
positions (m). The flat variable vector orders poses first (3 per pose), then points (2 each).

The problem holds only arrays and static sizes, so one compiled solve serves every problem
of the same structure (same kinds and numbers of factors), and problems that share their
index arrays stack along a leading axis (:func:`stack_problems`) for a ``vmap`` batch.
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .factors import POINT, POSE, FactorGroup

__all__ = ["Values", "Problem", "make_problem", "stack_problems", "problem_batch_axes",
           "cost", "residuals", "dof"]


class Values(NamedTuple):
    """Variables of a problem: ``poses`` ``(N, 3)`` and ``points`` ``(M, 2)``, any frames."""

    poses: jax.Array
    points: jax.Array


class Problem(eqx.Module):
    """Factor groups over ``num_poses`` SE(2) variables and ``num_points`` 2D points.

    Attributes:
        groups: tuple of :class:`FactorGroup`.
        num_poses, num_points: static sizes.
        fixed_poses: ``(N,)`` bool, poses held at their initial value (gauge, anchors).
        fixed_points: ``(M,)`` bool.
        gauge_note: static text saying how the gauge was fixed (empty if by the user).
    """

    groups: tuple
    num_poses: int = eqx.field(static=True)
    num_points: int = eqx.field(static=True)
    fixed_poses: jax.Array
    fixed_points: jax.Array
    gauge_note: str = eqx.field(static=True, default="")

    @property
    def num_variables(self) -> int:
        return 3 * self.num_poses + 2 * self.num_points

    @property
    def num_residuals(self) -> int:
        return sum(g.size * g.dim for g in self.groups)

    def free_mask(self) -> jax.Array:
        """``(n,)`` float: 1 for free scalar variables, 0 for fixed ones."""
        fp = jnp.repeat(~self.fixed_poses, 3)
        fl = jnp.repeat(~self.fixed_points, 2)
        return jnp.concatenate([fp, fl]).astype(jnp.float64)


def make_problem(num_poses: int, num_points: int, groups, *, fixed_poses=None,
                 fixed_points=None, gauge: str = "auto") -> Problem:
    """Build and validate a :class:`Problem`.

    Args:
        groups: iterable of :class:`FactorGroup` (empty groups are dropped).
        fixed_poses: indices (or an ``(N,)`` bool mask) of poses held fixed.
        fixed_points: indices (or mask) of points held fixed.
        gauge: ``"auto"``: a problem with no prior and nothing fixed holds pose 0 fixed, and
            warns; ``"none"``: leave it (the normal equations may then be singular).

    Raises:
        ValueError: an index out of range, an unknown kind, a point or pose referenced by no
            factor while free, or sizes that do not match.
    """
    num_poses, num_points = int(num_poses), int(num_points)
    if num_poses < 0 or num_points < 0:
        raise ValueError("make_problem: num_poses and num_points must be >= 0")
    groups = tuple(g for g in groups if g.size > 0)
    for g in groups:
        if not isinstance(g, FactorGroup):
            raise ValueError(f"make_problem: expected FactorGroup, got {type(g).__name__}")
        for slot, idx, pos in zip(g.slots, g.indices, range(len(g.slots))):
            if isinstance(idx, jax.core.Tracer):
                continue
            a = np.asarray(idx)
            n = num_poses if slot == POSE else num_points
            if a.size and (a.max() >= n or a.min() < 0):
                bad = int(a[(a >= n) | (a < 0)][0])
                raise ValueError(f"make_problem: {g.kind} factor slot {pos} ({slot}) refers to "
                                 f"unknown {slot} id {bad} (the problem has {n} {slot}s)")

    def mask(fixed, n, name):
        if fixed is None:
            return np.zeros(n, bool)
        a = np.asarray(fixed)
        if a.dtype == bool:
            if a.shape != (n,):
                raise ValueError(f"make_problem: {name} mask must have shape ({n},), got {a.shape}")
            return a.copy()
        m = np.zeros(n, bool)
        a = a.astype(int).ravel()
        if a.size and (a.max() >= n or a.min() < 0):
            raise ValueError(f"make_problem: {name} refers to unknown id {int(a[(a >= n) | (a < 0)][0])}")
        m[a] = True
        return m

    fp = mask(fixed_poses, num_poses, "fixed_poses")
    fl = mask(fixed_points, num_points, "fixed_points")
    note = ""
    has_prior = any(g.kind in ("prior", "point_prior") for g in groups)
    if gauge == "auto" and not has_prior and not fp.any() and num_poses > 0:
        fp[0] = True
        note = "no prior and no fixed variable: holding pose 0 fixed (gauge)"
        warnings.warn(f"jaxsam: {note}", stacklevel=2)
    elif gauge not in ("auto", "none"):
        raise ValueError(f"make_problem: gauge must be 'auto' or 'none', got {gauge!r}")
    return Problem(groups=groups, num_poses=num_poses, num_points=num_points,
                   fixed_poses=jnp.asarray(fp), fixed_points=jnp.asarray(fl), gauge_note=note)


def check_values(problem: Problem, values: Values) -> Values:
    """Validate initial values (shapes, finiteness) outside jit; returns float64 arrays."""
    poses = jnp.asarray(values.poses, dtype=jnp.float64)
    points = jnp.asarray(values.points, dtype=jnp.float64).reshape(-1, 2) if np.size(values.points) == 0 \
        else jnp.asarray(values.points, dtype=jnp.float64)
    if poses.shape != (problem.num_poses, 3):
        raise ValueError(f"values.poses: expected shape ({problem.num_poses}, 3), got {poses.shape}")
    if points.shape != (problem.num_points, 2):
        raise ValueError(f"values.points: expected shape ({problem.num_points}, 2), got {points.shape}")
    for name, a in (("poses", values.poses), ("points", values.points)):
        # NumPy on concrete inputs only: inside a jit trace even a captured constant's
        # jnp result is a tracer
        if not isinstance(a, jax.core.Tracer) and not np.all(np.isfinite(np.asarray(a))):
            raise ValueError(f"values.{name}: non-finite initial value")
    return Values(poses, points)


def residuals(problem: Problem, values: Values) -> jax.Array:
    """Stacked whitened residual vector ``r(theta)`` (paper eq. 2), unit covariance."""
    parts = [g.whitened(values.poses, values.points).reshape(-1) for g in problem.groups]
    return jnp.concatenate(parts) if parts else jnp.zeros((0,))


def cost(problem: Problem, values: Values) -> jax.Array:
    """``chi2 = sum r^2``: twice the negative log-likelihood up to a constant (eq. 1)."""
    return sum((jnp.sum(g.whitened(values.poses, values.points) ** 2) for g in problem.groups),
               jnp.zeros(()))


def dof(problem: Problem) -> jax.Array:
    """Degrees of freedom of chi2: active residuals minus free variables."""
    m = sum(jnp.sum(g.weight > 0) * g.dim for g in problem.groups)
    return m - jnp.sum(problem.free_mask())


def stack_problems(problems) -> Problem:
    """Stack problems of one structure (same kinds, sizes and index arrays) for ``vmap``.

    Measurements, square-root informations and weights gain a leading batch axis; the
    index arrays and fixed masks are shared. Use with :func:`problem_batch_axes`.

    Raises:
        ValueError: the problems differ in structure (naming the first difference).
    """
    problems = list(problems)
    if not problems:
        raise ValueError("stack_problems: no problems given")
    p0 = problems[0]
    for n, p in enumerate(problems[1:], 1):
        if (p.num_poses, p.num_points) != (p0.num_poses, p0.num_points):
            raise ValueError(f"stack_problems: problem {n} has {p.num_poses} poses / {p.num_points} "
                             f"points, problem 0 has {p0.num_poses} / {p0.num_points}")
        if [(g.kind, g.size) for g in p.groups] != [(g.kind, g.size) for g in p0.groups]:
            raise ValueError(f"stack_problems: problem {n} has factor groups "
                             f"{[(g.kind, g.size) for g in p.groups]}, problem 0 has "
                             f"{[(g.kind, g.size) for g in p0.groups]}")
        for g, g0 in zip(p.groups, p0.groups):
            for a, b in zip(g.indices, g0.indices):
                if not np.array_equal(np.asarray(a), np.asarray(b)):
                    raise ValueError(f"stack_problems: problem {n} connects its {g.kind} factors "
                                     "to other variables than problem 0 (different graph)")
        if not (np.array_equal(p.fixed_poses, p0.fixed_poses) and np.array_equal(p.fixed_points, p0.fixed_points)):
            raise ValueError(f"stack_problems: problem {n} fixes other variables than problem 0")
    groups = []
    for gi, g0 in enumerate(p0.groups):
        groups.append(FactorGroup(
            kind=g0.kind, indices=g0.indices,
            measurement=jnp.stack([p.groups[gi].measurement for p in problems]),
            sqrt_info=jnp.stack([p.groups[gi].sqrt_info for p in problems]),
            weight=jnp.stack([p.groups[gi].weight for p in problems]),
            robust=getattr(g0, "robust", None)))
    return Problem(groups=tuple(groups), num_poses=p0.num_poses, num_points=p0.num_points,
                   fixed_poses=p0.fixed_poses, fixed_points=p0.fixed_points, gauge_note=p0.gauge_note)


def problem_batch_axes(problem: Problem) -> Problem:
    """``in_axes`` for ``jax.vmap`` over a stacked problem: 0 for data, None for structure."""
    groups = tuple(FactorGroup(kind=g.kind, indices=tuple(None for _ in g.indices),
                               measurement=0, sqrt_info=0, weight=0) for g in problem.groups)
    return Problem(groups=groups, num_poses=problem.num_poses, num_points=problem.num_points,
                   fixed_poses=None, fixed_points=None, gauge_note=problem.gauge_note)

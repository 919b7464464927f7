"""Gauss-Newton and Levenberg-Marquardt over the stacked whitened residuals (paper eq. 1-3).

One call, :func:`solve`, runs the whole nonlinear least-squares problem of every vehicle as a
single jit-compiled ``lax.while_loop``. Each iteration linearises every factor group (one
vmapped ``jacfwd`` per kind), builds the normal equations with the solver's
``linear_solver`` (an :class:`~jaxsam.horizontal.linear.AbstractLinearSolver`; ``None``
chooses one by a cost model, :func:`default_linear_solver`), solves for the step, and moves
every variable by its type's retraction (headings wrapped to ``(-pi, pi]``).

There is one damped loop (:func:`damped_loop`); Gauss-Newton is LM without damping, and
the exact-Hessian Newton polish of the implicit adjoint is the same loop with
``hessian="exact"``.

Gradients: ``jax.grad`` of any function of ``solve(...)``'s result works out of the box, by
implicit differentiation at the optimum (``adjoint=ImplicitAdjoint()``, the default; see
:mod:`jaxsam.horizontal.adjoint`), in optimistix's style.

Why not ``optimistix.least_squares`` directly: its Gauss-Newton and LM solve each step with
a lineax solver over the Jacobian as a linear operator, which (QR, the default) materialises
the dense ``m x n`` Jacobian; our step is the block-structured normal equation. The loop
is otherwise optimistix's design (solver objects, a ``Solution`` with a status code), and
:func:`solve_optimistix` runs the same problem through optimistix for cross-checks.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .linear import DenseCholesky, DenseSystem, dense_normal_equations, linearize, marquardt_diagonal
from .problem import Problem, Values, check_values, cost, problem_batch_axes, residuals
from .variables import Point2, Pose2

__all__ = ["GaussNewton", "LevenbergMarquardt", "Solution", "solve", "solve_batch", "damped_loop",
           "default_linear_solver", "marginal_covariances", "marginal_covariance", "solve_optimistix",
           "CONVERGED", "MAX_ITERS", "FAILED"]

CONVERGED, MAX_ITERS, FAILED = 0, 1, 2


class GaussNewton(eqx.Module):
    """Undamped Gauss-Newton; stops when the relative cost decrease is below ``rtol``.

    ``linear_solver=None`` (default): chosen by :func:`default_linear_solver`.
    """

    max_iters: int = eqx.field(static=True, default=50)
    rtol: float = eqx.field(static=True, default=1e-10)
    atol: float = eqx.field(static=True, default=1e-12)
    linear_solver: eqx.Module = None


class LevenbergMarquardt(eqx.Module):
    """Levenberg-Marquardt with Marquardt's diagonal scaling ``H + lambda diag(H)``.

    A step that lowers the cost (by more than ``-accept_rtol * cost``) is taken, otherwise
    rejected. The damping then follows ``damping_update``:

    - ``"nielsen"`` (default): by the gain ratio ``rho`` = actual / predicted decrease of the
      chi2 (predicted by the linear model: ``-g.delta + lambda delta^T D delta``). Taken:
      ``lambda *= max(1/3, 1 - (2 rho - 1)^3)``; rejected: ``lambda *= nu``, ``nu *= 2``
      (``nu`` back to 2 after a taken step). Nielsen's rule (Madsen, Nielsen & Tingleff,
      *Methods for non-linear least squares problems*, 2004, eq. 3.16), the trust-region
      update Ceres uses; it keeps the damping where the model is trusted, which matters on
      landmark graphs: Victoria Park, from ``initial_lambda = 1e-8`` (the default), reaches
      chi2 17588.7 in 118 iterations, where the x10 rule was still at ~25000 after 200.
      The small start matters on badly conditioned pose graphs (M3500 from odometry: 9
      iterations from 1e-8, 23 from 1e-5).
    - ``"multiplicative"``: taken: ``lambda /= lambda_down`` (set to 0 below
      ``min_lambda`` when that is positive); rejected: ``lambda *= lambda_up``.

    Both keep ``lambda >= lambda_floor`` and fail above ``max_lambda``. Converged: a taken
    step lowering the cost by at most ``rtol * cost + atol``, or moving every variable by at
    most ``step_tol``.

    Attributes:
        linear_solver: an :class:`~jaxsam.horizontal.linear.AbstractLinearSolver`;
            ``None`` (default): chosen by :func:`default_linear_solver`.
        hessian: ``"gauss_newton"`` (``J^T J``, default) or ``"exact"`` (``J^T J`` plus the
            residual curvature, dense: Newton's method, quadratic at the optimum; used by
            the implicit adjoint's polish).
    """

    max_iters: int = eqx.field(static=True, default=100)
    rtol: float = eqx.field(static=True, default=1e-10)
    atol: float = eqx.field(static=True, default=1e-12)
    initial_lambda: float = 1e-8      # not static: a traced value continues a chunked solve
    lambda_up: float = eqx.field(static=True, default=10.0)
    lambda_down: float = eqx.field(static=True, default=10.0)
    max_lambda: float = eqx.field(static=True, default=1e12)
    min_lambda: float = eqx.field(static=True, default=0.0)
    lambda_floor: float = eqx.field(static=True, default=1e-12)
    step_tol: float = eqx.field(static=True, default=1e-12)
    accept_rtol: float = eqx.field(static=True, default=0.0)
    hessian: str = eqx.field(static=True, default="gauss_newton")
    damping_update: str = eqx.field(static=True, default="nielsen")
    linear_solver: eqx.Module = None

    def __check_init__(self):
        if self.hessian not in ("gauss_newton", "exact"):
            raise ValueError(f"LevenbergMarquardt: hessian must be 'gauss_newton' or 'exact', got {self.hessian!r}")
        if self.damping_update not in ("nielsen", "multiplicative"):
            raise ValueError("LevenbergMarquardt: damping_update must be 'nielsen' or 'multiplicative', "
                             f"got {self.damping_update!r}")


class Solution(NamedTuple):
    """Result of :func:`solve`.

    Attributes:
        values: optimised :class:`Values` (differentiable, see :mod:`~jaxsam.horizontal.adjoint`).
        cost: final chi2 (sum of squared whitened residuals).
        initial_cost: chi2 at the initial values.
        iterations: iterations run (linear solves).
        status: ``CONVERGED`` (0), ``MAX_ITERS`` (1) or ``FAILED`` (2, non-finite or LM
            damping exhausted without meeting the tolerance).
        damping: the LM damping ``lambda`` the loop ended with (0 for Gauss-Newton): pass it
            as ``initial_lambda`` to continue a solve where it stopped.
    """

    values: Values
    cost: jax.Array
    initial_cost: jax.Array
    iterations: jax.Array
    status: jax.Array
    damping: jax.Array = None

    @property
    def converged(self):
        return self.status == CONVERGED


# --- choosing the linear solver ----------------------------------------------------------

def _indices_concrete(problem) -> bool:
    return all(not isinstance(i, jax.core.Tracer) for g in problem.groups for i in g.indices)


_CHOSEN: dict = {}


def _structure_key(problem):
    """Hashable structure of a problem: layout, groups, index bytes, fixed masks."""
    import hashlib
    h = hashlib.sha1()
    for g in problem.groups:
        h.update(g.kind.encode())
        for i in g.indices:
            h.update(np.ascontiguousarray(np.asarray(i)).tobytes())
    for f in problem.fixed:
        h.update(np.asarray(f).tobytes())
    return (problem.layout, tuple((g.kind, g.size) for g in problem.groups), h.hexdigest())


def default_linear_solver(problem: Problem):
    """The linear solver ``solve`` uses when none is given: a cost model on the structure
    (:func:`jaxsam.horizontal.auto.choose_linear_solver`). Inside a trace whose index arrays
    are traced (no structure to analyse), ``DenseCholesky`` up to 3000 variables, else
    ``BlockJacobiPCG``; build the solver outside ``jit`` to get the structured choice."""
    if _indices_concrete(problem):
        from .auto import choose_linear_solver
        key = _structure_key(problem)
        if key not in _CHOSEN:
            if len(_CHOSEN) > 32:
                _CHOSEN.clear()
            _CHOSEN[key] = choose_linear_solver(problem)
        return _CHOSEN[key]
    from .iterative import BlockJacobiPCG
    return DenseCholesky() if problem.num_variables <= 3000 else BlockJacobiPCG()


def with_linear_solver(problem: Problem, solver):
    """``solver`` (default LM) with its ``linear_solver`` chosen if it is ``None``."""
    solver = LevenbergMarquardt() if solver is None else solver
    if not isinstance(solver, (GaussNewton, LevenbergMarquardt)):
        raise ValueError(f"solve: solver must be GaussNewton or LevenbergMarquardt, got {type(solver).__name__}")
    if solver.linear_solver is None:
        solver = eqx.tree_at(lambda s: s.linear_solver, solver, default_linear_solver(problem),
                             is_leaf=lambda x: x is None)
    return solver


# --- the one damped loop ------------------------------------------------------------------

def _exact_system(problem, values) -> DenseSystem:
    from .adjoint import exact_hessian
    free = problem.free_mask()
    H, g = exact_hessian(problem, values)
    return DenseSystem(H * free[:, None] * free[None, :] + jnp.diag(1.0 - free), g * free)


def damped_loop(problem: Problem, values: Values, solver):
    """The damped Gauss-Newton / LM / Newton iteration (jit-safe, ``lax.while_loop``).

    Returns ``(Solution, system)``: ``system`` is the last linear system built, at the values
    of the last iteration's start (one taken step before the final values, or zeros when
    ``max_iters`` is 0).
    """
    damped = isinstance(solver, LevenbergMarquardt)
    exact = damped and solver.hessian == "exact"
    ls = DenseCholesky() if exact else solver.linear_solver
    lay = problem.layout
    c0 = cost(problem, values)

    def build(v):
        return _exact_system(problem, v) if exact else ls.build(problem, linearize(problem, v))

    nielsen = damped and solver.damping_update == "nielsen"
    lam0 = jnp.asarray(solver.initial_lambda if damped else 0.0)
    # the system is built at the top of an iteration when the values moved (one instance of
    # linearize + build in the compiled loop, not two: ~1-2 s less compile on large files)
    if exact or isinstance(ls, DenseCholesky):
        # the dense system's shape is known: no eval_shape (a trace of the whole build, the
        # exact Hessian's included: seconds of a cold ``jaxsam tune``)
        n = problem.num_variables
        blank = DenseSystem(jnp.zeros((n, n), c0.dtype), jnp.zeros((n,), c0.dtype))
    else:
        blank = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), jax.eval_shape(build, values))
    init = (values, c0, blank, lam0, jnp.asarray(2.0), jnp.asarray(0), jnp.asarray(False),
            jnp.asarray(MAX_ITERS), jnp.asarray(True), jnp.asarray(False))

    def cond(c):
        return (c[5] < solver.max_iters) & (~c[6])

    def body(c):
        v, f, system, lam, nu, it, _, _, stale, pending = c
        system = jax.lax.cond(stale, build, lambda _: system, v)
        delta = ls.solve(problem, system, lam)
        if nielsen:      # predicted chi2 decrease of the damped step (before system changes)
            g, diag = ls.gradient_and_diagonal(system)
            pred = -jnp.dot(g, delta) + lam * jnp.dot(marquardt_diagonal(diag) * delta, delta)
        v_new = lay.retract(v, delta)
        f_new = cost(problem, v_new)
        finite = jnp.isfinite(f_new) & jnp.all(jnp.isfinite(delta))
        if damped:
            accept = finite & (f_new <= f + solver.accept_rtol * jnp.abs(f))
        else:
            accept = finite
        decrease = f - f_new
        step = jnp.max(jnp.abs(delta)) if delta.size else jnp.zeros(())
        small = (jnp.abs(decrease) <= solver.rtol * f + solver.atol) | \
                (step <= (solver.step_tol if damped else 1e-12))
        conv = accept & small
        v_next = jax.tree.map(lambda a, b: jnp.where(accept, a, b), v_new, v)
        f_next = jnp.where(accept, f_new, f)
        nu_next = nu
        if nielsen:
            rho = decrease / jnp.maximum(pred, jnp.finfo(f.dtype).tiny)
            down = lam * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * jnp.clip(rho, 0.0, 1.0) - 1.0) ** 3)
            lam_next = jnp.maximum(jnp.where(accept, down, lam * nu), solver.lambda_floor)
            nu_next = jnp.where(accept, 2.0, 2.0 * nu)
        elif damped:
            if solver.min_lambda > 0:   # Newton-style: back to undamped steps near the optimum
                down = jnp.where(lam > solver.min_lambda, lam / solver.lambda_down, 0.0)
            else:
                down = jnp.maximum(lam / solver.lambda_down, solver.lambda_floor)
            lam_next = jnp.where(accept, down, jnp.maximum(lam * solver.lambda_up, solver.lambda_floor))
        if damped:
            exhausted = lam_next > solver.max_lambda
            # a rejected step with tiny damping-free change is convergence at the optimum
            conv = conv | (~accept & finite & (jnp.abs(decrease) <= solver.rtol * f + solver.atol))
        else:
            lam_next = lam
            exhausted = ~finite
        done = conv | exhausted
        status = jnp.where(conv, CONVERGED, jnp.where(exhausted, FAILED, MAX_ITERS))
        if exact:
            # one more iteration once converged: the system it builds (returned: the exact
            # Hessian of the implicit backward) is then at the converged values, and its
            # step (~ step_tol^2 by quadratic convergence) is taken if it lowers the cost
            status = jnp.where(pending, CONVERGED, status)
            done = pending | (exhausted & ~conv)
            pending = conv & ~pending
        return (v_next, f_next, system, lam_next, nu_next, it + 1, done, status, accept, pending)

    v, f, system, lam, _, it, _, status, _, _ = jax.lax.while_loop(cond, body, init)
    status = jnp.where(jnp.isfinite(f), status, FAILED)
    return Solution(v, f, c0, it, status, lam), system


def _solve_impl(problem, values, solver, adjoint):
    if adjoint is None:
        return damped_loop(problem, values, solver)[0]
    return adjoint.solve(problem, values, solver)


_solve_jit = eqx.filter_jit(_solve_impl)


def solve(problem: Problem, values: Values, solver=None, *, adjoint="implicit") -> Solution:
    """Solve ``problem`` from initial ``values`` with ``solver`` (default LM).

    One jit-compiled call; problems of the same structure reuse the compiled code. Safe to
    call inside ``jax.jit`` / ``vmap`` (validation is skipped for traced inputs) and to
    differentiate: ``jax.grad`` of a function of the result with respect to the problem's
    measurements, square-root informations, weights (and so the noise sigmas they are made
    from) goes through the implicit function theorem at the optimum.

    Args:
        solver: :class:`LevenbergMarquardt` (default) or :class:`GaussNewton`; a ``None``
            ``linear_solver`` is chosen by :func:`default_linear_solver`.
        adjoint: ``"implicit"`` (default, :class:`~jaxsam.horizontal.adjoint.ImplicitAdjoint`
            with its defaults), an ``ImplicitAdjoint(...)``, or ``None`` (no custom
            derivative: reverse mode then fails on the ``while_loop``).
    """
    from .adjoint import ImplicitAdjoint

    if isinstance(adjoint, str):
        if adjoint != "implicit":
            raise ValueError(f"solve: adjoint must be 'implicit', an ImplicitAdjoint or None, got {adjoint!r}")
        adjoint = ImplicitAdjoint()
    if not (adjoint is None or isinstance(adjoint, ImplicitAdjoint)):
        raise ValueError(f"solve: adjoint must be 'implicit', an ImplicitAdjoint or None, got {type(adjoint).__name__}")
    solver = with_linear_solver(problem, solver)
    values = check_values(problem, values)
    return _solve_jit(problem, values, solver, adjoint)


@eqx.filter_jit
def _solve_batch(problem, values, solver, batch_size=None):
    axes = problem_batch_axes(problem)
    if batch_size is None:
        return jax.vmap(lambda p, v: damped_loop(p, v, solver)[0], in_axes=(axes, 0))(problem, values)
    # lax.map over the batch: split the stacked data from the shared structure
    isl = lambda x: x is None  # noqa: E731
    data = jax.tree.map(lambda a, x: x if a == 0 else None, axes, problem, is_leaf=isl)
    shared = jax.tree.map(lambda a, x: None if a == 0 else x, axes, problem, is_leaf=isl)

    def one(args):
        d, v = args
        p = jax.tree.map(lambda a, x, y: x if a == 0 else y, axes, d, shared, is_leaf=isl)
        return damped_loop(p, v, solver)[0]

    return jax.lax.map(one, (data, values), batch_size=None if batch_size == 1 else batch_size)


def solve_batch(problems: Problem, values: Values, solver=None, *, batch_size="auto") -> Solution:
    """Solve a stack of same-structure problems (:func:`stack_problems`) in one compiled call.

    ``values`` has a leading batch axis on every array. The linear solver is chosen as in
    :func:`solve` (the stacked problems share their structure).

    Args:
        batch_size: problems advanced together by ``vmap`` inside a ``lax.map`` over the
            batch. ``None``: one ``vmap`` over the whole batch (every problem then runs to the
            slowest one's iteration count, with a large working set: right for accelerators);
            ``1``: one after another in one compiled loop. ``"auto"`` (default): 1 on CPU,
            where it is measured fastest (benchmarks/README.md), else ``None``.
    """
    solver = with_linear_solver(problems, solver)
    if batch_size == "auto":
        batch_size = 1 if jax.default_backend() == "cpu" else None
    if batch_size is not None and (not isinstance(batch_size, int) or batch_size < 1):
        raise ValueError(f"solve_batch: batch_size must be None, 'auto' or an int >= 1, got {batch_size!r}")
    values = Values(jnp.asarray(values.poses), jnp.asarray(values.points),
                    {k: jnp.asarray(v) for k, v in (getattr(values, "extra", None) or {}).items()})
    return _solve_batch(problems, values, solver, batch_size)


# --- marginal covariances -------------------------------------------------------------------

@eqx.filter_jit
def _marginal_blocks(problem, values, requests, ls, frame):
    """``tuple`` of ``(k, d, d)`` marginal blocks, one per ``(type, ids)`` request (jit-safe)."""
    lay = problem.layout
    system = ls.build(problem, linearize(problem, values))
    cols = [lay.columns(t, ids) for t, ids in requests]
    flat = jnp.concatenate([c.reshape(-1) for c in cols]) if cols else jnp.zeros((0,), jnp.int32)
    C = ls.covariance_columns(problem, system, flat)          # (n, len(flat))
    out, off = [], 0
    for (t, ids), c in zip(requests, cols):
        k, d = c.shape
        blk = C[c[:, :, None], off + (d * jnp.arange(k))[:, None, None] + jnp.arange(d)[None, None, :]]
        if frame == "body":
            T = t.body_jacobian(values[t][ids])               # delta_world = T delta_body
            Tinv = jnp.linalg.inv(T)
            blk = Tinv @ blk @ jnp.swapaxes(Tinv, -1, -2)
        out.append(blk)
        off += k * d
    return tuple(out)


def _check_ids(problem, vtype, ids, what):
    ids_np = None if isinstance(ids, jax.core.Tracer) else np.asarray(ids)
    n = problem.layout.count(vtype)
    if ids_np is not None:
        if ids_np.size and not np.issubdtype(ids_np.dtype, np.integer):
            raise ValueError(f"marginal covariances: {what} ids must be integers, got {ids_np.dtype}")
        bad = ids_np[(ids_np < 0) | (ids_np >= n)] if ids_np.size else ids_np
        if bad.size:
            raise ValueError(f"marginal covariances: {what} id {int(bad[0])} out of range "
                             f"(the problem has {n} {vtype.name}s, ids 0..{n - 1})")
    return jnp.asarray(ids, dtype=jnp.int32).reshape(-1)


def _unconstrained(problem, values, limit=3000):
    """Names of variables in the null space of ``H`` (dense check for ``n <= limit``)."""
    lay = problem.layout
    system = dense_normal_equations(problem, linearize(problem, values)) if problem.num_variables <= limit else None
    if system is None:
        return []
    H = np.asarray(system.H)
    w, V = np.linalg.eigh(0.5 * (H + H.T))
    null = V[:, w <= 1e-10 * max(float(np.abs(w).max()), 1.0)]
    cols = np.flatnonzero(np.any(np.abs(null) > 1e-3, axis=1))
    names = []
    for c in cols:
        nm = lay.describe(int(c))
        if nm not in names:
            names.append(nm)
    return names


def _marginals_checked(problem, values, requests, linear_solver, frame):
    if frame not in ("world", "body"):
        raise ValueError(f"marginal covariances: frame must be 'world' or 'body', got {frame!r}")
    ls = DenseCholesky() if linear_solver is None else linear_solver
    out = _marginal_blocks(problem, values, tuple(requests), ls, frame)
    concrete = not any(isinstance(b, jax.core.Tracer) for b in out)
    if concrete and not all(bool(np.all(np.isfinite(np.asarray(b)))) for b in out):
        names = _unconstrained(problem, values)
        detail = (f"unconstrained: {', '.join(names[:10])}{' ...' if len(names) > 10 else ''}"
                  if names else "the information matrix is singular or indefinite")
        raise ValueError(f"marginal covariances: the system is singular ({detail}); add priors or "
                         "fix variables (make_problem(gauge='auto') fixes one pose per component)")
    return out


def marginal_covariances(problem: Problem, values: Values, poses=(), points=(), linear_solver=None, *,
                         frame: str = "world"):
    """Marginal covariances at ``values`` (normally the optimum): ``H^-1`` blocks.

    Args:
        poses: pose ids; returns ``(len(poses), 3, 3)`` blocks ``[x, y, psi]``.
        points: point ids; returns ``(len(points), 2, 2)`` blocks.
        linear_solver: default ``DenseCholesky()``; any linear solver of the problem.
        frame: ``"world"`` (default): the solver's tangent, pose perturbations in the world
            frame; ``"body"``: GTSAM's ``Marginals`` convention, pose position perturbations
            in the pose's own frame (``Sigma_body = T^-1 Sigma_world T^-T`` with
            ``T = blockdiag(R(psi), 1)``). Points are the same in both.

    Returns:
        ``(pose_covs, point_covs)``. Fixed variables have zero covariance.

    Raises:
        ValueError: an id out of range (negative ids are not wrapped), an unknown frame, or
            a singular system (naming the unconstrained variables).
    """
    req = ((Pose2, _check_ids(problem, Pose2, poses, "pose")),
           (Point2, _check_ids(problem, Point2, points, "point")))
    return _marginals_checked(problem, values, req, linear_solver, frame)


def marginal_covariance(problem: Problem, values: Values, vtype, ids, linear_solver=None, *,
                        frame: str = "world"):
    """Marginal covariances ``(len(ids), dim, dim)`` of variables ``ids`` of type ``vtype``
    (any variable type; see :func:`marginal_covariances` for ``frame`` and the errors)."""
    t = problem.layout.types[problem.layout.position(vtype)]
    return _marginals_checked(problem, values, ((t, _check_ids(problem, t, ids, t.name)),),
                              linear_solver, frame)[0]


def solve_optimistix(problem: Problem, values: Values, solver=None, max_steps: int = 200):
    """The same problem through ``optimistix.least_squares`` (dense QR steps): a cross-check.

    Returns ``(values, cost)``. Fixed variables are held by solving only for the free ones.
    """
    import optimistix as optx

    solver = optx.LevenbergMarquardt(rtol=1e-12, atol=1e-12) if solver is None else solver
    values = check_values(problem, values)
    lay = problem.layout
    free = problem.free_mask()
    x0 = lay.flatten(values)

    def unflat(x):
        return lay.unflatten(jnp.where(free > 0, x, x0))

    def fn(x, _):
        return residuals(problem, unflat(x))

    sol = optx.least_squares(fn, solver, x0, max_steps=max_steps, throw=False)
    v = lay.retract(lay.unflatten(x0), free * (sol.value - x0))
    return v, cost(problem, v)

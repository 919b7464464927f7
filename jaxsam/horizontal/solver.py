"""Gauss-Newton and Levenberg-Marquardt over the stacked whitened residuals (paper eq. 1-3).

One call, :func:`solve`, runs the whole nonlinear least-squares problem of every vehicle as a
single jit-compiled ``lax.while_loop``. Each iteration linearises every factor group (one
vmapped ``jacfwd`` per kind), builds the normal equations with the solver's
``linear_solver`` (see :mod:`jaxsam.horizontal.linear`), solves for the step, and updates the
variables additively with headings wrapped to ``(-pi, pi]``.

Why not ``optimistix.least_squares`` directly: its Gauss-Newton and LM solve each step with
a lineax solver over the Jacobian as a linear operator, which (QR, the default) materialises
the dense ``m x n`` Jacobian; our step is the block-structured normal equation. The loop
is otherwise optimistix's design (solver objects, a ``Solution`` with a status code), and
:func:`solve_optimistix` runs the same problem through optimistix for cross-checks.

``lax.while_loop`` is not reverse-differentiable; derivatives of a solution go through the
implicit function theorem at the optimum (:mod:`jaxsam.tuning`).
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from ..geometry import wrap_angle
from .linear import DenseCholesky, linearize, variable_columns
from .factors import POINT, POSE
from .problem import Problem, Values, check_values, cost, problem_batch_axes, residuals

__all__ = ["GaussNewton", "LevenbergMarquardt", "Solution", "solve", "solve_batch",
           "marginal_covariances", "solve_optimistix", "CONVERGED", "MAX_ITERS", "FAILED"]

CONVERGED, MAX_ITERS, FAILED = 0, 1, 2


class GaussNewton(eqx.Module):
    """Undamped Gauss-Newton; stops when the relative cost decrease is below ``rtol``."""

    max_iters: int = eqx.field(static=True, default=50)
    rtol: float = eqx.field(static=True, default=1e-10)
    atol: float = eqx.field(static=True, default=1e-12)
    linear_solver: eqx.Module = DenseCholesky()


class LevenbergMarquardt(eqx.Module):
    """Levenberg-Marquardt with Marquardt's diagonal scaling ``H + lambda diag(H)``.

    A step that lowers the cost is taken and ``lambda /= lambda_down``; otherwise it is
    rejected and ``lambda *= lambda_up`` (up to ``max_lambda``).
    """

    max_iters: int = eqx.field(static=True, default=100)
    rtol: float = eqx.field(static=True, default=1e-10)
    atol: float = eqx.field(static=True, default=1e-12)
    initial_lambda: float = eqx.field(static=True, default=1e-5)
    lambda_up: float = eqx.field(static=True, default=10.0)
    lambda_down: float = eqx.field(static=True, default=10.0)
    max_lambda: float = eqx.field(static=True, default=1e12)
    linear_solver: eqx.Module = DenseCholesky()


class Solution(NamedTuple):
    """Result of :func:`solve`.

    Attributes:
        values: optimised :class:`Values`.
        cost: final chi2 (sum of squared whitened residuals).
        initial_cost: chi2 at the initial values.
        iterations: iterations run (linear solves).
        status: ``CONVERGED`` (0), ``MAX_ITERS`` (1) or ``FAILED`` (2, non-finite or LM
            damping exhausted without meeting the tolerance).
    """

    values: Values
    cost: jax.Array
    initial_cost: jax.Array
    iterations: jax.Array
    status: jax.Array

    @property
    def converged(self):
        return self.status == CONVERGED


def _retract(problem: Problem, values: Values, delta) -> Values:
    n3 = 3 * problem.num_poses
    dp = delta[:n3].reshape(problem.num_poses, 3)
    dl = delta[n3:].reshape(problem.num_points, 2)
    poses = values.poses + dp
    poses = poses.at[:, 2].set(wrap_angle(poses[:, 2]))
    return Values(poses, values.points + dl)


def _solve(problem: Problem, values: Values, solver) -> Solution:
    ls = solver.linear_solver
    damped = isinstance(solver, LevenbergMarquardt)
    c0 = cost(problem, values)

    def build(v):
        return ls.build(problem, linearize(problem, v))

    # carry: values, cost, system, lambda, iteration, done, status
    lam0 = jnp.asarray(solver.initial_lambda if damped else 0.0)
    init = (values, c0, build(values), lam0, jnp.asarray(0), jnp.asarray(False), jnp.asarray(MAX_ITERS))

    def cond(c):
        return (c[4] < solver.max_iters) & (~c[5])

    def body(c):
        v, f, system, lam, it, _, _ = c
        delta = ls.solve(problem, system, lam)
        v_new = _retract(problem, v, delta)
        f_new = cost(problem, v_new)
        finite = jnp.isfinite(f_new) & jnp.all(jnp.isfinite(delta))
        accept = finite & ((f_new <= f) | (not damped))
        decrease = f - f_new
        small = (jnp.abs(decrease) <= solver.rtol * f + solver.atol) | \
                (jnp.max(jnp.abs(delta)) <= 1e-12)
        conv = accept & small
        v_next = jax.tree.map(lambda a, b: jnp.where(accept, a, b), v_new, v)
        f_next = jnp.where(accept, f_new, f)
        system_next = jax.lax.cond(accept & ~conv, build, lambda _: system, v_next)
        if damped:
            lam_next = jnp.where(accept, jnp.maximum(lam / solver.lambda_down, 1e-12), lam * solver.lambda_up)
            exhausted = lam_next > solver.max_lambda
            # a rejected step with tiny damping-free change is convergence at the optimum
            conv = conv | (~accept & finite & (jnp.abs(decrease) <= solver.rtol * f + solver.atol))
        else:
            lam_next = lam
            exhausted = ~finite
        done = conv | exhausted
        status = jnp.where(conv, CONVERGED, jnp.where(exhausted, FAILED, MAX_ITERS))
        return (v_next, f_next, system_next, lam_next, it + 1, done, status)

    v, f, _, _, it, _, status = jax.lax.while_loop(cond, body, init)
    status = jnp.where(jnp.isfinite(f), status, FAILED)
    return Solution(v, f, c0, it, status)


_solve_jit = eqx.filter_jit(_solve)


def solve(problem: Problem, values: Values, solver=None) -> Solution:
    """Solve ``problem`` from initial ``values`` with ``solver`` (default LM, dense Cholesky).

    One jit-compiled call; problems of the same structure reuse the compiled code. Inside a
    ``jax.jit`` or ``vmap`` call, use ``_solve`` semantics directly (validation is skipped
    for traced inputs).
    """
    solver = LevenbergMarquardt() if solver is None else solver
    values = check_values(problem, values)
    return _solve_jit(problem, values, solver)


@eqx.filter_jit
def _solve_batch(problem, values, solver, batch_size=None):
    axes = problem_batch_axes(problem)
    if batch_size is None:
        return jax.vmap(lambda p, v: _solve(p, v, solver), in_axes=(axes, 0))(problem, values)
    # lax.map over the batch: split the stacked data from the shared structure
    isl = lambda x: x is None  # noqa: E731
    data = jax.tree.map(lambda a, x: x if a == 0 else None, axes, problem, is_leaf=isl)
    shared = jax.tree.map(lambda a, x: None if a == 0 else x, axes, problem, is_leaf=isl)

    def one(args):
        d, v = args
        p = jax.tree.map(lambda a, x, y: x if a == 0 else y, axes, d, shared, is_leaf=isl)
        return _solve(p, v, solver)

    return jax.lax.map(one, (data, values), batch_size=None if batch_size == 1 else batch_size)


def solve_batch(problems: Problem, values: Values, solver=None, *, batch_size="auto") -> Solution:
    """Solve a stack of same-structure problems (:func:`stack_problems`) in one compiled call.

    ``values`` has a leading batch axis on ``poses`` and ``points``.

    Args:
        batch_size: problems advanced together by ``vmap`` inside a ``lax.map`` over the
            batch. ``None``: one ``vmap`` over the whole batch (every problem then runs to the
            slowest one's iteration count, with a large working set: right for accelerators);
            ``1``: one after another in one compiled loop. ``"auto"`` (default): 1 on CPU,
            where it is measured fastest (benchmarks/README.md), else ``None``.
    """
    solver = LevenbergMarquardt() if solver is None else solver
    if batch_size == "auto":
        batch_size = 1 if jax.default_backend() == "cpu" else None
    if batch_size is not None and (not isinstance(batch_size, int) or batch_size < 1):
        raise ValueError(f"solve_batch: batch_size must be None, 'auto' or an int >= 1, got {batch_size!r}")
    return _solve_batch(problems, Values(jnp.asarray(values.poses), jnp.asarray(values.points)), solver,
                        batch_size)


def marginal_covariances(problem: Problem, values: Values, poses=(), points=(), linear_solver=None):
    """Marginal covariances at ``values`` (normally the optimum): ``H^-1`` blocks.

    Args:
        poses: pose ids; returns ``(len(poses), 3, 3)`` blocks ``[x, y, psi]``.
        points: point ids; returns ``(len(points), 2, 2)`` blocks.

    Returns:
        ``(pose_covs, point_covs)``. Fixed variables have zero covariance.
    """
    ls = DenseCholesky() if linear_solver is None else linear_solver
    return _marginals(problem, values, jnp.asarray(poses, dtype=jnp.int32).reshape(-1),
                      jnp.asarray(points, dtype=jnp.int32).reshape(-1), ls)


@eqx.filter_jit
def _marginals(problem, values, pose_ids, point_ids, ls):
    system = ls.build(problem, linearize(problem, values))
    pc = variable_columns(problem, POSE, pose_ids)
    lc = variable_columns(problem, POINT, point_ids)
    cols = jnp.concatenate([pc.reshape(-1), lc.reshape(-1)])
    C = ls.covariance_columns(problem, system, cols)  # (n, len(cols))
    kp, kl = pose_ids.shape[0], point_ids.shape[0]
    # block i of the selection: rows cols_i, columns (position of cols_i in `cols`)
    pose_covs = C[pc[:, :, None], (3 * jnp.arange(kp))[:, None, None] + jnp.arange(3)[None, None, :]]
    off = 3 * kp
    point_covs = C[lc[:, :, None], off + (2 * jnp.arange(kl))[:, None, None] + jnp.arange(2)[None, None, :]]
    return pose_covs, point_covs


def solve_optimistix(problem: Problem, values: Values, solver=None, max_steps: int = 200):
    """The same problem through ``optimistix.least_squares`` (dense QR steps): a cross-check.

    Returns ``(values, cost)``. Fixed variables are held by solving only for the free ones.
    """
    import optimistix as optx

    solver = optx.LevenbergMarquardt(rtol=1e-12, atol=1e-12) if solver is None else solver
    values = check_values(problem, values)
    free = problem.free_mask()
    x0 = jnp.concatenate([values.poses.reshape(-1), values.points.reshape(-1)])

    def unflat(x):
        x = jnp.where(free > 0, x, x0)
        n3 = 3 * problem.num_poses
        return Values(x[:n3].reshape(-1, 3), x[n3:].reshape(-1, 2))

    def fn(x, _):
        return residuals(problem, unflat(x))

    sol = optx.least_squares(fn, solver, x0, max_steps=max_steps, throw=False)
    v = unflat(sol.value)
    v = Values(v.poses.at[:, 2].set(wrap_angle(v.poses[:, 2])), v.points)
    return v, cost(problem, v)

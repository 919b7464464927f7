"""Reverse-mode derivatives of a SAM solution by implicit differentiation at the optimum.

The solver (:func:`jaxsam.horizontal.solver.solve`) is a ``lax.while_loop``, which JAX cannot
reverse-differentiate. At the optimum ``theta*`` of ``f(theta, p) = 0.5 ||r(theta, p)||^2``
(paper eq. 1; ``p`` are the problem's float leaves: measurements, square-root informations,
weights, all functions of the noise parameters) the optimality condition holds for the free
variables::

    g(theta*, p) = J^T r = grad_theta f = 0

and the implicit function theorem gives ``d theta* / dp = -H^-1 d g / dp`` with ``H`` the
**exact** Hessian ``d g / d theta = J^T J + sum_i r_i nabla^2 r_i``. The Gauss-Newton matrix
``J^T J`` drops the residual-curvature terms; at a non-zero-residual optimum the two differ
(by about 1e-3 relative on the two-vehicle problems), which is far above the 1e-5 agreement
with finite differences we want. So the backward pass solves ``H lambda = theta_bar`` with
preconditioned conjugate gradients: ``H v`` matrix-free as a ``jvp`` of ``grad f``, the
preconditioner the Gauss-Newton solve ``(J^T J)^-1`` of the user's linear solver
(``linear_solver.solve_rhs``, so dense and structured solvers both work). Since ``J^T J`` is
close to ``H``, PCG converges in a few iterations. The cotangent of ``p`` is then
``-(d g / dp)^T lambda`` (one ``vjp`` of ``grad f``).

Fixed variables (gauge, anchors) are held at their initial values: the solution's fixed part
is the initial value itself, and its free part moves with them through ``H_{free,fixed}``;
both are in the cotangent of the initial values. The free part of the initial values gets no
cotangent (the optimum does not depend on where the solver started).

The same fixed point is the limit of differentiating through the Gauss-Newton iterations
(:func:`unrolled_gauss_newton`, a ``lax.scan`` of dense steps), which the tests use as a
second reference beside finite differences.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from ..geometry import wrap_angle
from ..horizontal.linear import DenseCholesky, linearize
from ..horizontal.problem import Problem, Values, check_values, cost
from ..horizontal.solver import GaussNewton, LevenbergMarquardt, _solve

__all__ = ["ImplicitSolution", "implicit_solve", "unrolled_gauss_newton", "flatten_values",
           "unflatten_values", "hessian_vector_product", "pcg"]


class ImplicitSolution(NamedTuple):
    """Result of :func:`implicit_solve`.

    Attributes:
        values: the optimum (differentiable w.r.t. the problem's float leaves).
        cost: chi2 at the optimum (differentiable).
        iterations: nonlinear iterations run (no gradient).
        status: the solver's status code (``CONVERGED`` = 0; no gradient).
    """

    values: Values
    cost: jax.Array
    iterations: jax.Array
    status: jax.Array


def flatten_values(values: Values) -> jax.Array:
    """The flat variable vector: 3 per pose, then 2 per point, ``(n,)``."""
    return jnp.concatenate([values.poses.reshape(-1), values.points.reshape(-1)])


def unflatten_values(problem: Problem, x) -> Values:
    n3 = 3 * problem.num_poses
    return Values(x[:n3].reshape(problem.num_poses, 3), x[n3:].reshape(problem.num_points, 2))


def _gradient(problem: Problem, x):
    """``grad_theta 0.5 chi2`` at the flat vector ``x`` (all variables, fixed included)."""
    return jax.grad(lambda y: 0.5 * cost(problem, unflatten_values(problem, y)))(x)


def hessian_vector_product(problem: Problem, values: Values, v):
    """Exact Hessian of ``0.5 chi2`` times ``v`` ``(n,)``: ``jvp`` of the gradient (matrix-free)."""
    x = flatten_values(values)
    return jax.jvp(lambda y: _gradient(problem, y), (x,), (v,))[1]


def pcg(matvec, b, precond, *, rtol=1e-13, max_iters=50):
    """Preconditioned conjugate gradients for SPD ``matvec``: ``(x, iterations)``.

    Stops when ``||b - A x|| <= rtol ||b||`` or after ``max_iters``; ``b = 0`` gives ``x = 0``.
    A ``lax.while_loop`` (the backward pass is not differentiated again).
    """
    x0 = precond(b)
    r0 = b - matvec(x0)
    z0 = precond(r0)
    bnorm = jnp.linalg.norm(b)

    def cond(c):
        _, r, _, _, _, k = c
        return (k < max_iters) & (jnp.linalg.norm(r) > rtol * bnorm)

    def body(c):
        x, r, z, p, rz, k = c
        Ap = matvec(p)
        pAp = jnp.dot(p, Ap)
        alpha = jnp.where(pAp > 0, rz / jnp.where(pAp > 0, pAp, 1.0), 0.0)
        x = x + alpha * p
        r = r - alpha * Ap
        z = precond(r)
        rz_new = jnp.dot(r, z)
        beta = jnp.where(rz > 0, rz_new / jnp.where(rz > 0, rz, 1.0), 0.0)
        return x, r, z, z + beta * p, rz_new, k + 1

    x, _, _, _, _, k = jax.lax.while_loop(cond, body, (x0, r0, z0, z0, jnp.dot(r0, z0), jnp.asarray(0)))
    return x, k


def _exact_hessian_ops(problem, values, ls, system=None):
    """``(matvec, precond)`` of the exact Hessian on the free variables (identity on fixed)."""
    free = problem.free_mask()
    x = flatten_values(values)
    system = ls.build(problem, linearize(problem, values)) if system is None else system

    def hvp(v):
        return jax.jvp(lambda y: _gradient(problem, y), (x,), (v,))[1]

    def matvec(v):
        return free * hvp(free * v) + (1.0 - free) * v

    def precond(v):
        return ls.solve_rhs(problem, system, v) + (1.0 - free) * v

    return matvec, precond, hvp


def _newton_steps(problem, values, ls, num_steps, rtol=1e-13, max_cg=50):
    """Newton steps with the exact Hessian (PCG, Gauss-Newton preconditioner): quadratic
    convergence, where Gauss-Newton's is only linear at a non-zero-residual optimum."""

    def step(v, _):
        matvec, precond, _ = _exact_hessian_ops(problem, v, ls)
        free = problem.free_mask()
        g = free * _gradient(problem, flatten_values(v))
        d, _ = pcg(matvec, -g, precond, rtol=rtol, max_iters=max_cg)
        return _retract(problem, v, free * d), None

    return jax.lax.scan(step, values, None, length=int(num_steps))[0]


def _forward(problem, values0, solver, polish):
    sol = _solve(problem, values0, solver)
    v = _newton_steps(problem, sol.values, solver.linear_solver, polish) if polish else sol.values
    return v, sol.iterations, sol.status


@eqx.filter_custom_vjp
def _implicit(vjp_arg, solver, polish, rtol, max_cg):
    return _forward(*vjp_arg, solver, polish)


@_implicit.def_fwd
def _implicit_fwd(perturbed, vjp_arg, solver, polish, rtol, max_cg):
    out = _forward(*vjp_arg, solver, polish)
    return out, out[0]


@_implicit.def_bwd
def _implicit_bwd(values, grad_obj, perturbed, vjp_arg, solver, polish, rtol, max_cg):
    problem, _ = vjp_arg
    ls = solver.linear_solver
    vbar = grad_obj[0]
    zeros = jax.tree.map(jnp.zeros_like, values)
    vbar = Values(*(z if g is None else g for g, z in zip(vbar, zeros)))
    b = flatten_values(vbar)
    free = problem.free_mask()
    x = flatten_values(values)
    matvec, precond, hvp = _exact_hessian_ops(problem, values, ls)
    lam, _ = pcg(matvec, free * b, precond, rtol=rtol, max_iters=max_cg)
    lam = free * lam
    _, vjp_fn = eqx.filter_vjp(lambda p: _gradient(p, x), problem)
    (g_problem,) = vjp_fn(-lam)
    # fixed variables: theta*_fixed = theta0_fixed, and theta*_free moves with them
    g_x0 = (1.0 - free) * (b - hvp(lam))
    g_values0 = unflatten_values(problem, g_x0)
    p_problem, p_values0 = perturbed
    g_problem = jax.tree.map(lambda p, g: g if p else None, p_problem, g_problem)
    g_values0 = jax.tree.map(lambda p, g: g if p else None, p_values0, g_values0)
    return g_problem, g_values0


def implicit_solve(problem: Problem, values: Values, solver=None, *, polish_steps: int = 2,
                   cg_rtol: float = 1e-13, cg_max_iters: int = 50) -> ImplicitSolution:
    """Solve ``problem`` from ``values``; reverse-differentiable by the implicit function theorem.

    The forward pass is the usual solve (default: Levenberg-Marquardt with tight tolerances,
    dense Cholesky); the backward pass costs one build of the normal equations at the
    optimum and a few PCG iterations on the exact Hessian, preconditioned by the solver's
    ``linear_solver.solve_rhs`` (see the module docstring). Works under ``jit`` and ``vmap``.

    The gradient is that of the exact optimum: differentiate only converged solutions
    (check ``status == 0``); at an unconverged point it is the gradient of where the optimum
    would be under the local quadratic model.

    Args:
        problem: a :class:`Problem` whose float leaves (``measurement``, ``sqrt_info``,
            ``weight``) may depend on the parameters being tuned.
        values: initial values.
        solver: :class:`GaussNewton` or :class:`LevenbergMarquardt` (any linear solver).
        polish_steps: exact-Hessian Newton steps (PCG as in the backward pass) after the
            solver stops. The implicit gradient assumes ``grad f = 0``; Gauss-Newton and LM
            converge only linearly at a non-zero-residual optimum (rate ~0.06 at the true
            sigmas of the two-vehicle problems, far slower at sigmas 2-3x off, where 60+ LM
            iterations end ~1e-8 away), which shows in finite differences at 1e-5. Newton
            converges quadratically: two steps reach machine precision.
        cg_rtol, cg_max_iters: PCG tolerance (relative residual) and iteration cap of the
            backward pass.
    """
    solver = LevenbergMarquardt(rtol=1e-14, atol=1e-14) if solver is None else solver
    if not isinstance(solver, (GaussNewton, LevenbergMarquardt)):
        raise ValueError(f"implicit_solve: solver must be GaussNewton or LevenbergMarquardt, "
                         f"got {type(solver).__name__}")
    values = check_values(problem, values)
    v, it, status = _implicit((problem, values), solver, int(polish_steps), cg_rtol, cg_max_iters)
    return ImplicitSolution(v, cost(problem, v), jax.lax.stop_gradient(it), jax.lax.stop_gradient(status))


def _retract(problem: Problem, values: Values, delta) -> Values:
    d = unflatten_values(problem, delta)
    poses = values.poses + d.poses
    return Values(poses.at[:, 2].set(wrap_angle(poses[:, 2])), values.points + d.points)


def _gauss_newton_steps(problem, values, ls, num_iters):
    def step(v, _):
        system = ls.build(problem, linearize(problem, v))
        return _retract(problem, v, ls.solve(problem, system, 0.0)), None

    return jax.lax.scan(step, values, None, length=int(num_iters))[0]


def unrolled_gauss_newton(problem: Problem, values: Values, num_iters: int) -> Values:
    """``num_iters`` undamped dense Gauss-Newton steps as a ``lax.scan`` (reverse-differentiable).

    A reference for :func:`implicit_solve`: differentiating through the iterations converges
    (linearly, at the rate ``||I - (J^T J)^-1 H||``) to the implicit derivative with the exact
    Hessian ``H``.
    """
    return _gauss_newton_steps(problem, values, DenseCholesky(), num_iters)

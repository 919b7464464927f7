"""Reverse-mode derivatives of a solve by implicit differentiation at the optimum.

The solver's loop (:func:`jaxsam.horizontal.solver.damped_loop`) is a ``lax.while_loop``,
which JAX cannot reverse-differentiate. At the optimum ``theta*`` of
``f(theta, p) = 0.5 ||r(theta, p)||^2`` (paper eq. 1; ``p`` are the problem's float leaves:
measurements, square-root informations, weights, all functions of the noise parameters)
the optimality condition holds for the free variables::

    g(theta*, p) = J^T r = grad_theta f = 0

and the implicit function theorem gives ``d theta* / dp = -H^-1 d g / dp`` with ``H`` the
**exact** Hessian ``d g / d theta = J^T J + sum_i r_i nabla^2 r_i``. The Gauss-Newton matrix
``J^T J`` drops the residual-curvature terms; at a non-zero-residual optimum the two differ
(by about 1e-3 relative on the two-vehicle problems), far above the 1e-6 agreement with
finite differences we want. So the backward pass solves ``H lambda = theta_bar`` with the
exact Hessian, in one of two ways (:class:`ImplicitAdjoint` ``hessian``):

- ``"dense"``: ``H`` assembled from each factor's small Hessian (:func:`exact_hessian`), one
  Cholesky, one solve;
- ``"pcg"``: ``H v`` matrix-free as a ``jvp`` of ``grad f``, preconditioned with the
  Gauss-Newton solve ``(J^T J)^-1`` of the solver's linear solver (``solve_rhs``); since
  ``J^T J`` is close to ``H``, a few iterations.

The cotangent of ``p`` is then ``-(d g / dp)^T lambda`` (one ``vjp`` of ``grad f``).

The formula needs ``grad f = 0``. Gauss-Newton / LM converge only linearly at a
non-zero-residual optimum, so under differentiation the forward pass continues with Newton
steps on the exact Hessian (quadratic convergence): the same damped loop with
``hessian="exact"`` (dense), or a few Newton-PCG steps (``"pcg"``). Without them the gradient
of a not-quite-converged solve differs from finite differences (measured 1.4e-3 relative
with sigmas 3x off after 100 tight LM iterations).

Derivatives are taken in each variable type's tangent, which for the built-in types
(:mod:`~jaxsam.horizontal.variables`) is the coordinate differential (``retract(x, d) =
x + d`` to first order); a user type whose retraction is not first-order additive gets the
cotangent in its tangent coordinates.

Fixed variables (gauge, anchors) are held at their initial values: the solution's fixed part
is the initial value itself, and its free part moves with them through ``H_{free,fixed}``;
both are in the cotangent of the initial values. The free part of the initial values gets no
cotangent (the optimum does not depend on where the solver started).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .linear import DenseCholesky, DenseSystem, dense_normal_equations, linearize
from .problem import Problem, Values, cost

__all__ = ["ImplicitAdjoint", "exact_hessian", "gradient", "hessian_vector_product", "pcg",
           "newton_solver"]


def gradient(problem: Problem, values: Values, d=None):
    """``grad_d 0.5 chi2(retract(values, d))`` at ``d`` (default 0): ``(n,)``, fixed included."""
    lay = problem.layout
    d = jnp.zeros((problem.num_variables,)) if d is None else d
    return jax.grad(lambda y: 0.5 * cost(problem, lay.retract(values, y)))(d)


def hessian_vector_product(problem: Problem, values: Values, v):
    """Exact Hessian of ``0.5 chi2`` (in the tangent at ``values``) times ``v`` ``(n,)``."""
    z = jnp.zeros((problem.num_variables,), v.dtype)
    return jax.jvp(lambda y: gradient(problem, values, y), (z,), (v,))[1]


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


def exact_hessian(problem: Problem, values: Values):
    """Exact Hessian and gradient of ``0.5 chi2`` over all variables: ``(H (n, n), g (n,))``.

    ``H = J^T J + sum_i r_i nabla^2 r_i``, assembled from each factor's small dense Hessian
    (``jax.hessian`` of its ``0.5 ||r_i||^2`` in its slots' tangents, vmapped over the group)
    with the layout's columns. Fixed variables are *not* masked here.
    """
    lay = problem.layout
    n = problem.num_variables
    H = jnp.zeros((n, n))
    grad = jnp.zeros((n,))
    for g in problem.groups:
        x = jnp.concatenate([values[t][idx] for t, idx in zip(g.variable_types, g.indices)], -1)  # (k, D)
        cols = lay.group_columns(g)
        phi = g.objective()
        d0 = jnp.zeros_like(x)
        gb = jax.vmap(jax.grad(phi))(d0, x, g.measurement, g.sqrt_info, g.weight)
        Hb = jax.vmap(jax.hessian(phi))(d0, x, g.measurement, g.sqrt_info, g.weight)
        grad = grad.at[cols].add(gb)
        H = H.at[cols[:, :, None], cols[:, None, :]].add(Hb)
    return H, grad


def _masked(problem, H, grad):
    free = problem.free_mask()
    return H * free[:, None] * free[None, :] + jnp.diag(1.0 - free), grad * free


def newton_solver(max_steps: int = 100, step_tol: float = 1e-7):
    """The exact-Hessian polish: the damped loop with ``hessian="exact"``, undamped first
    (``lambda = 0``: Newton), damped only after a rejected step (``H`` may be indefinite away
    from the optimum), stopping after an accepted step below ``step_tol`` (m, rad) in every
    variable, ~``step_tol^2`` from the optimum by quadratic convergence."""
    from .solver import LevenbergMarquardt
    return LevenbergMarquardt(max_iters=int(max_steps), rtol=0.0, atol=0.0, initial_lambda=0.0,
                              min_lambda=1e-9, lambda_floor=1e-6, step_tol=float(step_tol),
                              accept_rtol=1e-13, hessian="exact", damping_update="multiplicative",
                              linear_solver=DenseCholesky())


def _exact_ops(problem, values, ls):
    free = problem.free_mask()
    system = ls.build(problem, linearize(problem, values))

    def hvp(v):
        return hessian_vector_product(problem, values, v)

    def matvec(v):
        return free * hvp(free * v) + (1.0 - free) * v

    def precond(v):
        return ls.solve_rhs(problem, system, v) + (1.0 - free) * v

    return matvec, precond, hvp


class ImplicitAdjoint(eqx.Module):
    """Implicit differentiation of :func:`~jaxsam.horizontal.solver.solve` at the optimum.

    Attributes:
        hessian: ``"auto"`` (dense up to ``dense_max`` variables, else PCG), ``"dense"`` or
            ``"pcg"`` (module docstring).
        dense_max: ``"auto"``'s size limit.
        newton_max_steps, newton_step_tol: the dense exact-Newton polish (:func:`newton_solver`).
        polish_steps: Newton-PCG steps of the ``"pcg"`` polish.
        cg_rtol, cg_max_iters: the PCG solves of the ``"pcg"`` mode.
        polish_primal: also polish when not differentiating (so values and status are those
            of the polished optimum whether or not a gradient is taken).
    """

    hessian: str = eqx.field(static=True, default="auto")
    dense_max: int = eqx.field(static=True, default=3000)
    newton_max_steps: int = eqx.field(static=True, default=100)
    newton_step_tol: float = eqx.field(static=True, default=1e-7)
    polish_steps: int = eqx.field(static=True, default=2)
    cg_rtol: float = eqx.field(static=True, default=1e-13)
    cg_max_iters: int = eqx.field(static=True, default=50)
    polish_primal: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        if self.hessian not in ("auto", "dense", "pcg"):
            raise ValueError(f"ImplicitAdjoint: hessian must be 'auto', 'dense' or 'pcg', got {self.hessian!r}")

    def dense(self, problem) -> bool:
        if self.hessian == "auto":
            return problem.num_variables <= self.dense_max
        return self.hessian == "dense"

    def solve(self, problem, values, solver):
        from .solver import Solution
        v, it, status, lam = _implicit((problem, values), solver, self)
        return Solution(v, cost(problem, v), cost(problem, values), jax.lax.stop_gradient(it),
                        jax.lax.stop_gradient(status), jax.lax.stop_gradient(lam))


def _polish(problem, sol, solver, adj):
    """The forward's Newton stage: ``(values, status, H)``, ``H`` the last exact Hessian
    the dense stage built (masked: fixed rows and columns identity; ``None`` for PCG)."""
    from .solver import CONVERGED, FAILED, MAX_ITERS, damped_loop
    if adj.dense(problem):
        pol, system = damped_loop(problem, sol.values, newton_solver(adj.newton_max_steps, adj.newton_step_tol))
        # the Newton stage decides convergence (the first stage only has to reach its basin)
        ok = pol.status == CONVERGED
        status = jnp.where(ok, CONVERGED, jnp.where(sol.status == FAILED, FAILED, MAX_ITERS))
        return pol.values, status, system.H
    ls = solver.linear_solver
    free = problem.free_mask()

    def step(v, _):
        matvec, precond, _ = _exact_ops(problem, v, ls)
        g = free * gradient(problem, v)
        d, _ = pcg(matvec, -g, precond, rtol=adj.cg_rtol, max_iters=adj.cg_max_iters)
        return problem.layout.retract(v, free * d), None

    v = jax.lax.scan(step, sol.values, None, length=int(adj.polish_steps))[0]
    return v, sol.status, None


def _forward(problem, values0, solver, adj, polish):
    """``((values, iterations, status, damping), (H, gn))``: the solution, and for the dense
    backward the polish's last exact Hessian ``H`` and the first stage's last Gauss-Newton
    matrix ``gn`` (``None`` where not built)."""
    from .solver import damped_loop
    sol, system = damped_loop(problem, values0, solver)
    gn = system.H if isinstance(system, DenseSystem) else None
    if not polish:
        return (sol.values, sol.iterations, sol.status, sol.damping), (None, gn)
    v, status, H = _polish(problem, sol, solver, adj)
    return (v, sol.iterations, status, sol.damping), (H, gn)


@eqx.filter_custom_vjp
def _implicit(vjp_arg, solver, adj):
    return _forward(*vjp_arg, solver, adj, adj.polish_primal)[0]


@_implicit.def_fwd
def _implicit_fwd(perturbed, vjp_arg, solver, adj):
    out, (H, gn) = _forward(*vjp_arg, solver, adj, True)
    return out, (out[0], H, gn)


@_implicit.def_bwd
def _implicit_bwd(residuals, grad_obj, perturbed, vjp_arg, solver, adj):
    values, H, gn = residuals
    problem, _ = vjp_arg
    lay = problem.layout
    vbar = grad_obj[0]
    vbar = jax.tree.map(lambda g, z: jnp.zeros_like(z) if g is None else g, vbar, values,
                        is_leaf=lambda x: x is None)
    b = lay.flatten(vbar)
    free = problem.free_mask()
    if adj.dense(problem):
        # the polish's last exact Hessian, built at most one converged Newton step (below
        # ``newton_step_tol``) before ``values``: no second copy of the Hessian's code
        L = jax.scipy.linalg.cho_factor(H, lower=True)[0]
        # not converged (H may be indefinite there): the Gauss-Newton matrix (the first
        # stage's last one when dense), positive definite, gives a finite approximate
        # gradient instead of NaN (status flags it)
        if gn is None:
            gn = dense_normal_equations(problem, linearize(problem, values)).H
        L = jnp.where(jnp.all(jnp.isfinite(L)), L, jnp.linalg.cholesky(gn))
        lam = jax.scipy.linalg.cho_solve((L, True), free * b) * free
    else:
        matvec, precond, _ = _exact_ops(problem, values, solver.linear_solver)
        lam, _ = pcg(matvec, free * b, precond, rtol=adj.cg_rtol, max_iters=adj.cg_max_iters)
        lam = free * lam
    _, vjp_fn = eqx.filter_vjp(lambda p: gradient(p, values), problem)
    (g_problem,) = vjp_fn(-lam)
    p_problem, p_values0 = perturbed
    if any(jax.tree.leaves(p_values0)):
        # fixed variables: theta*_fixed = theta0_fixed, and theta*_free moves with them
        H_lam = hessian_vector_product(problem, values, lam)
        g_values0 = lay.unflatten((1.0 - free) * (b - H_lam))
        g_values0 = jax.tree.map(lambda p, g: g if p else None, p_values0, g_values0)
    else:       # initial values not differentiated (a loss's dead-reckoning start): not traced
        g_values0 = jax.tree.map(lambda _: None, p_values0)
    g_problem = jax.tree.map(lambda p, g: g if p else None, p_problem, g_problem)
    return g_problem, g_values0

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
the exact Hessian, in one of two ways:

- dense (the default with :class:`DenseCholesky`): ``H`` assembled from each factor's small
  Hessian (:func:`exact_hessian`), one Cholesky, one solve;
- PCG (structured linear solvers): ``H v`` matrix-free as a ``jvp`` of ``grad f``,
  preconditioned with the Gauss-Newton solve ``(J^T J)^-1`` of the user's linear solver
  (``linear_solver.solve_rhs``); since ``J^T J`` is close to ``H``, a few iterations.

The cotangent of ``p`` is then ``-(d g / dp)^T lambda`` (one ``vjp`` of ``grad f``).

The formula needs ``grad f = 0``. Gauss-Newton / LM converge only linearly at a
non-zero-residual optimum, and slowly with sigmas far from the truth, so the forward pass
ends with Newton steps on the exact Hessian (quadratic convergence). Without them the
gradient of a not-quite-converged solve differs from finite differences of the loss
(measured 1.4e-3 relative with sigmas 3x off after 100 tight LM iterations and 2 polish
steps; 1e-7 with the Newton stage run to convergence).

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
from ..horizontal.factors import KINDS, POSE
from ..horizontal.linear import DenseCholesky, linearize, variable_columns
from ..horizontal.problem import Problem, Values, check_values, cost
from ..horizontal.solver import CONVERGED, FAILED, MAX_ITERS, GaussNewton, LevenbergMarquardt, _solve

__all__ = ["ImplicitSolution", "implicit_solve", "first_stage_solver", "unrolled_gauss_newton", "flatten_values",
           "unflatten_values", "hessian_vector_product", "exact_hessian", "pcg"]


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


# --- the exact Hessian, assembled densely from per-factor Hessians -----------------------

def _slot_dim(slot):
    return 3 if slot == POSE else 2


def _factor_objective(g):
    """``phi(x_slots (D,), z, W, w) = 0.5 ||r||^2`` of one factor of group ``g`` (as ``cost``)."""
    fn = KINDS[g.kind][0]
    sizes = [_slot_dim(s) for s in g.slots]
    offs = [sum(sizes[:i]) for i in range(len(sizes))]
    robust = g.robust

    def phi(x, z, W, w):
        e = fn(*(x[o:o + s] for o, s in zip(offs, sizes)), z)
        r = W @ e
        if robust is not None:
            r = robust.scale(jnp.sum(r * r)) * r
        r = w * r
        return 0.5 * jnp.sum(r * r)

    return phi


def exact_hessian(problem: Problem, values: Values):
    """Exact Hessian and gradient of ``0.5 chi2`` over all variables: ``(H (n, n), g (n,))``.

    ``H = J^T J + sum_i r_i nabla^2 r_i``, assembled from each factor's small dense Hessian
    (``jax.hessian`` of its ``0.5 ||r_i||^2`` in its own slot variables, vmapped over the
    group) with the same scatter-add as :class:`~jaxsam.horizontal.linear.DenseCholesky`.
    Fixed variables are *not* masked here (see :func:`_masked`).
    """
    n = problem.num_variables
    H = jnp.zeros((n, n))
    grad = jnp.zeros((n,))
    for g in problem.groups:
        args = [(values.poses if s == POSE else values.points)[idx] for s, idx in zip(g.slots, g.indices)]
        x = jnp.concatenate(args, -1)  # (k, D)
        cols = jnp.concatenate([variable_columns(problem, s, idx) for s, idx in zip(g.slots, g.indices)], -1)
        phi = _factor_objective(g)
        gb = jax.vmap(jax.grad(phi))(x, g.measurement, g.sqrt_info, g.weight)
        Hb = jax.vmap(jax.hessian(phi))(x, g.measurement, g.sqrt_info, g.weight)
        grad = grad.at[cols].add(gb)
        H = H.at[cols[:, :, None], cols[:, None, :]].add(Hb)
    return H, grad


def _masked(problem, H, grad):
    """Free block of ``H`` with identity rows/columns for the fixed variables; ``grad`` masked."""
    free = problem.free_mask()
    return H * free[:, None] * free[None, :] + jnp.diag(1.0 - free), grad * free


def _newton(problem, values, max_steps, step_tol):
    """Damped Newton on the exact Hessian (dense Cholesky of ``H + mu diag(H)``).

    ``mu`` starts at 0 (pure Newton: quadratic convergence, where Gauss-Newton is only
    linear at a non-zero-residual optimum); a step that raises the cost, or a failed
    Cholesky (``H`` not positive definite away from the optimum), is rejected and ``mu``
    raised. Stops after an accepted step below ``step_tol`` in every variable (m, rad): by
    quadratic convergence the iterate is then ~``step_tol^2`` from the optimum.

    Returns ``(values, steps, converged, factor, undamped)``: ``factor`` is the Cholesky
    factor of the last accepted step's matrix, ``undamped`` whether that step had ``mu = 0``
    (the factor is then of the exact Hessian one tiny step before the returned values, and
    the backward pass reuses it).
    """
    free = problem.free_mask()
    f0 = cost(problem, values)
    n = problem.num_variables

    def cond(c):
        return (c[3] < max_steps) & ~c[4]

    def body(c):
        v, f, mu, k, _, fac, und = c
        H, g = _masked(problem, *exact_hessian(problem, v))
        A = H + mu * jnp.diag(jnp.clip(jnp.diag(H), 1e-9, 1e32))
        L, _ = jax.scipy.linalg.cho_factor(A, lower=True)
        delta = -jax.scipy.linalg.cho_solve((L, True), g) * free
        vn = _retract(problem, v, delta)
        fn = cost(problem, vn)
        finite = jnp.all(jnp.isfinite(delta)) & jnp.isfinite(fn)
        # at the optimum the cost change is rounding noise: allow a few ulps of chi2
        accept = finite & (fn <= f + 1e-13 * jnp.abs(f))
        small = jnp.max(jnp.abs(delta)) <= step_tol
        v = jax.tree.map(lambda a, b: jnp.where(accept, a, b), vn, v)
        f = jnp.where(accept, fn, f)
        fac = jnp.where(accept, L, fac)
        und = jnp.where(accept, mu == 0.0, und)
        mu = jnp.where(accept, jnp.where(mu > 1e-9, mu / 10.0, 0.0), jnp.maximum(10.0 * mu, 1e-6))
        return v, f, mu, k + 1, accept & small, fac, und

    init = (values, f0, jnp.asarray(0.0), jnp.asarray(0), jnp.asarray(False), jnp.eye(n),
            jnp.asarray(False))
    v, _, _, k, conv, fac, und = jax.lax.while_loop(cond, body, init)
    return v, k, conv, fac, und


def _use_dense(solver, hessian):
    if hessian == "auto":
        return isinstance(solver.linear_solver, DenseCholesky)
    return hessian == "dense"


def _forward(problem, values0, solver, opts):
    """``((values, iterations, status), (factor, undamped))`` (see :func:`_newton`)."""
    hessian, polish, newton_steps, step_tol = opts[:4]
    sol = _solve(problem, values0, solver)
    status = sol.status
    fac, und = None, None
    if _use_dense(solver, hessian):
        v, _, conv, fac, und = _newton(problem, sol.values, newton_steps, step_tol)
        # the Newton stage decides convergence (the first stage only has to reach its basin)
        status = jnp.where(conv, CONVERGED, jnp.where(status == FAILED, FAILED, MAX_ITERS))
    elif polish:
        v = _newton_steps(problem, sol.values, solver.linear_solver, polish)
    else:
        v = sol.values
    return (v, sol.iterations, status), (fac, und)


@eqx.filter_custom_vjp
def _implicit(vjp_arg, solver, opts):
    return _forward(*vjp_arg, solver, opts)[0]


@_implicit.def_fwd
def _implicit_fwd(perturbed, vjp_arg, solver, opts):
    out, (fac, und) = _forward(*vjp_arg, solver, opts)
    return out, (out[0], fac, und)


@_implicit.def_bwd
def _implicit_bwd(residuals, grad_obj, perturbed, vjp_arg, solver, opts):
    values, fac, und = residuals
    problem, _ = vjp_arg
    hessian, _, _, _, rtol, max_cg = opts
    vbar = grad_obj[0]
    zeros = jax.tree.map(jnp.zeros_like, values)
    vbar = Values(*(z if g is None else g for g, z in zip(vbar, zeros)))
    b = flatten_values(vbar)
    free = problem.free_mask()
    x = flatten_values(values)
    if _use_dense(solver, hessian):
        # the exact Hessian's Cholesky factor of the forward's last (undamped, tiny) Newton
        # step: no new factorisation; a fresh one if that step was damped
        def fresh(_):
            H, _ = _masked(problem, *exact_hessian(problem, values))
            return jax.scipy.linalg.cho_factor(H, lower=True)[0]

        L = jax.lax.cond(und, lambda _: fac, fresh, None)
        # not converged (status != 0; H may be indefinite there): the last accepted damped
        # factor, positive definite, gives a finite approximate gradient instead of NaN
        L = jnp.where(jnp.all(jnp.isfinite(L)), L, fac)
        lam = jax.scipy.linalg.cho_solve((L, True), free * b) * free
        H_lam = hessian_vector_product(problem, values, lam)
    else:
        matvec, precond, hvp = _exact_hessian_ops(problem, values, solver.linear_solver)
        lam, _ = pcg(matvec, free * b, precond, rtol=rtol, max_iters=max_cg)
        lam = free * lam
        H_lam = hvp(lam)
    _, vjp_fn = eqx.filter_vjp(lambda p: _gradient(p, x), problem)
    (g_problem,) = vjp_fn(-lam)
    # fixed variables: theta*_fixed = theta0_fixed, and theta*_free moves with them
    g_x0 = (1.0 - free) * (b - H_lam)
    g_values0 = unflatten_values(problem, g_x0)
    p_problem, p_values0 = perturbed
    g_problem = jax.tree.map(lambda p, g: g if p else None, p_problem, g_problem)
    g_values0 = jax.tree.map(lambda p, g: g if p else None, p_values0, g_values0)
    return g_problem, g_values0


def first_stage_solver():
    """The default first stage of :func:`implicit_solve`: at most 10 Levenberg-Marquardt
    iterations (default tolerances, dense Cholesky). It only has to bring the variables into
    the basin of the exact-Hessian Newton stage: Newton from the dead-reckoning start can end
    in another local minimum, and LM's linear convergence is slow at the end (100 iterations
    at sigmas 3x off still leave ``|grad f| ~ 0.4``; Newton then needs 2 steps at the true
    sigmas, 3-4 at 2x off, 11-17 at 3x off on the two-vehicle problems)."""
    return LevenbergMarquardt(max_iters=10)


def implicit_solve(problem: Problem, values: Values, solver=None, *, hessian: str = "auto",
                   newton_max_steps: int = 100, newton_step_tol: float = 1e-7,
                   polish_steps: int = 2, cg_rtol: float = 1e-13,
                   cg_max_iters: int = 50) -> ImplicitSolution:
    """Solve ``problem`` from ``values``; reverse-differentiable by the implicit function theorem.

    Forward: the usual solve with ``solver`` (default :func:`first_stage_solver`, 10 LM
    iterations at most), then Newton steps on the exact Hessian until ``grad f = 0`` to
    rounding. The implicit gradient assumes
    ``grad f = 0``; Gauss-Newton and LM converge only linearly at a non-zero-residual
    optimum (rate ~0.06 at the true sigmas of the two-vehicle problems, far slower with
    sigmas 3x off, where 100 LM iterations still end with ``|grad| ~ 0.4``), which shows in
    finite differences; Newton converges quadratically.

    Backward (``hessian``):

    - ``"dense"`` (``"auto"`` with :class:`DenseCholesky`): the exact Hessian assembled
      from per-factor Hessians (:func:`exact_hessian`), one Cholesky, one solve. The
      forward's Newton stage is a damped Newton with the same dense factorisation
      (``newton_max_steps``; it stops after an accepted step below ``newton_step_tol`` in
      m / rad, ~``newton_step_tol^2`` from the optimum), and the backward reuses the
      factor of its last step.
    - ``"pcg"`` (``"auto"`` with other linear solvers, e.g. the structured
      :class:`~jaxsam.horizontal.structured.ChainSchur`): matrix-free exact Hessian by PCG
      preconditioned with the solver's Gauss-Newton ``solve_rhs`` (``cg_rtol``,
      ``cg_max_iters``); the forward is polished by ``polish_steps`` such Newton steps.

    Works under ``jit`` and ``vmap``. The gradient is that of the exact optimum: check
    ``status == 0`` (for ``"dense"``: the Newton stage converged).

    Args:
        problem: a :class:`Problem` whose float leaves (``measurement``, ``sqrt_info``,
            ``weight``) may depend on the parameters being tuned.
        values: initial values.
        solver: :class:`GaussNewton` or :class:`LevenbergMarquardt` (any linear solver).
    """
    solver = first_stage_solver() if solver is None else solver
    if not isinstance(solver, (GaussNewton, LevenbergMarquardt)):
        raise ValueError(f"implicit_solve: solver must be GaussNewton or LevenbergMarquardt, "
                         f"got {type(solver).__name__}")
    if hessian not in ("auto", "dense", "pcg"):
        raise ValueError(f"implicit_solve: hessian must be 'auto', 'dense' or 'pcg', got {hessian!r}")
    values = check_values(problem, values)
    opts = (hessian, int(polish_steps), int(newton_max_steps), float(newton_step_tol), float(cg_rtol),
            int(cg_max_iters))
    v, it, status = _implicit((problem, values), solver, opts)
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

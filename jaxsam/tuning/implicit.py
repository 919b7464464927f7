"""Reverse-mode derivatives of a SAM solution, for tuning: :func:`implicit_solve`.

The mechanism is the solver's own adjoint (:mod:`jaxsam.horizontal.adjoint`:
``solve(..., adjoint=ImplicitAdjoint(...))``, implicit differentiation at the optimum with
the exact Hessian); this module keeps the tuning entry points: a first stage of at most 10
LM iterations, then the exact-Newton polish on every call (so values and status are those
of the polished optimum whether or not a gradient is taken), and the unrolled Gauss-Newton
reference (:func:`unrolled_gauss_newton`) the tests compare against.
"""

from __future__ import annotations

from typing import NamedTuple

import jax

from ..horizontal.adjoint import ImplicitAdjoint, exact_hessian, hessian_vector_product, pcg
from ..horizontal.linear import DenseCholesky, linearize
from ..horizontal.problem import Problem, Values
from ..horizontal.solver import GaussNewton, LevenbergMarquardt, solve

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
    """The flat variable vector of a poses-and-points problem: 3 per pose, then 2 per point."""
    import jax.numpy as jnp
    return jnp.concatenate([values.poses.reshape(-1), values.points.reshape(-1)])


def unflatten_values(problem: Problem, x) -> Values:
    """:class:`Values` from the flat vector (the problem's layout)."""
    return problem.layout.unflatten(x)


def first_stage_solver():
    """The default first stage of :func:`implicit_solve`: at most 10 Levenberg-Marquardt
    iterations (default tolerances, dense Cholesky). It only has to bring the variables into
    the basin of the exact-Hessian Newton stage: Newton from the dead-reckoning start can end
    in another local minimum, and LM's linear convergence is slow at the end (100 iterations
    at sigmas 3x off still leave ``|grad f| ~ 0.4``; Newton then needs 2 steps at the true
    sigmas, 3-4 at 2x off, 11-17 at 3x off on the two-vehicle problems)."""
    return LevenbergMarquardt(max_iters=10, linear_solver=DenseCholesky())


def implicit_solve(problem: Problem, values: Values, solver=None, *, hessian: str = "auto",
                   newton_max_steps: int = 100, newton_step_tol: float = 1e-7,
                   polish_steps: int = 2, cg_rtol: float = 1e-13,
                   cg_max_iters: int = 50) -> ImplicitSolution:
    """Solve ``problem`` from ``values``, polished to ``grad f = 0``; reverse-differentiable.

    ``solve(problem, values, solver, adjoint=ImplicitAdjoint(..., polish_primal=True))``:
    the first stage ``solver`` (default :func:`first_stage_solver`), then Newton steps on the
    exact Hessian. ``hessian``: ``"dense"`` (``"auto"`` with :class:`DenseCholesky`): dense
    exact-Newton polish and backward; ``"pcg"`` (``"auto"`` with other linear solvers):
    ``polish_steps`` Newton-PCG steps preconditioned by the solver's Gauss-Newton
    ``solve_rhs``, and a PCG backward (``cg_rtol``, ``cg_max_iters``). Works under ``jit``
    and ``vmap``; check ``status == 0`` (for ``"dense"``: the Newton stage converged).
    """
    solver = first_stage_solver() if solver is None else solver
    if not isinstance(solver, (GaussNewton, LevenbergMarquardt)):
        raise ValueError(f"implicit_solve: solver must be GaussNewton or LevenbergMarquardt, "
                         f"got {type(solver).__name__}")
    if hessian not in ("auto", "dense", "pcg"):
        raise ValueError(f"implicit_solve: hessian must be 'auto', 'dense' or 'pcg', got {hessian!r}")
    if hessian == "auto":
        hessian = "dense" if isinstance(solver.linear_solver, (DenseCholesky, type(None))) else "pcg"
    adj = ImplicitAdjoint(hessian=hessian, newton_max_steps=int(newton_max_steps),
                          newton_step_tol=float(newton_step_tol), polish_steps=int(polish_steps),
                          cg_rtol=float(cg_rtol), cg_max_iters=int(cg_max_iters), polish_primal=True)
    sol = solve(problem, values, solver, adjoint=adj)
    return ImplicitSolution(sol.values, sol.cost, sol.iterations, sol.status)


def _gauss_newton_steps(problem, values, ls, num_iters):
    def step(v, _):
        system = ls.build(problem, linearize(problem, v))
        return problem.layout.retract(v, ls.solve(problem, system, 0.0)), None

    return jax.lax.scan(step, values, None, length=int(num_iters))[0]


def unrolled_gauss_newton(problem: Problem, values: Values, num_iters: int) -> Values:
    """``num_iters`` undamped dense Gauss-Newton steps as a ``lax.scan`` (reverse-differentiable).

    A reference for :func:`implicit_solve`: differentiating through the iterations converges
    (linearly, at the rate ``||I - (J^T J)^-1 H||``) to the implicit derivative with the exact
    Hessian ``H``.
    """
    return _gauss_newton_steps(problem, values, DenseCholesky(), num_iters)

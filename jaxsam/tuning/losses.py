"""Losses of the noise parameters, through the SAM solve (implicit gradient).

Parameters are optimised unconstrained as ``log sigma``: a :class:`NoiseParams` whose fields
hold ``log sigma_v, log sigma_vlat, log sigma_omega, log sigma_r, log sigma_beta``
(:func:`log_noise`, :func:`noise_from_log`).

- (a) :func:`trajectory_error`: supervised, mean squared position error (m^2) of the
  optimum against the ground truth of a simulated run. The MAP estimate depends only on
  the *ratios* of the sigmas (scaling all of them scales chi2), so this loss cannot fix
  their common scale: it is flat along ``log sigma + c``.
- (b) :func:`laplace_nll`: unsupervised Laplace approximation of the negative log marginal
  likelihood of the measurements, ``-log p(z | sigma)``::

      0.5 chi2(theta*) - sum_i log|det W_i| + 0.5 log det H(theta*)
      + 0.5 (m - n) log(2 pi)

  with ``W_i`` the square-root informations (the Gaussian normalisation of each factor,
  which depends on the sigmas), ``H = J^T J`` the Gauss-Newton matrix of the free
  variables at the optimum, ``m`` scalar residuals and ``n`` free variables.
- (c) the EKF innovation likelihood lives in :mod:`jaxsam.tuning.ekf`.

The two-vehicle factories (:func:`csam_laplace_loss`, :func:`csam_supervised_loss`) return
``loss(log_noise, data) -> scalar`` per run, normalised per scalar measurement, for
:func:`jaxsam.tuning.tune`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..geometry import compose
from ..horizontal.csam import NoiseParams, joint_problem
from ..horizontal.linear import DenseCholesky, DenseSystem, linearize, logdet_spd
from ..horizontal.problem import Problem, Values, cost
from .implicit import first_stage_solver, implicit_solve

__all__ = ["log_noise", "noise_from_log", "log_normaliser", "linear_logdet", "laplace_nll", "laplace_terms",
           "trajectory_error", "num_active_residuals", "csam_laplace_loss", "csam_supervised_loss", "default_solver"]


def default_solver():
    """The first stage of :func:`implicit_solve` (:func:`~jaxsam.tuning.implicit.first_stage_solver`:
    at most 10 LM iterations); Newton steps on the exact Hessian then bring ``grad f`` to zero."""
    return first_stage_solver()


def log_noise(noise: NoiseParams) -> NoiseParams:
    """``log`` of every sigma (the unconstrained parameters)."""
    return NoiseParams(*(jnp.log(jnp.asarray(x, dtype=jnp.float64)) for x in noise))


def noise_from_log(log_params: NoiseParams) -> NoiseParams:
    """Sigmas from their logs (``exp`` of every field)."""
    return NoiseParams(*(jnp.exp(x) for x in log_params))


def log_normaliser(problem: Problem) -> jax.Array:
    """``sum_i log|det W_i|`` over active factors (``weight > 0``; ``weight`` scales ``W``)."""
    total = jnp.zeros(())
    for g in problem.groups:
        diag = jnp.diagonal(g.sqrt_info, axis1=-2, axis2=-1)
        active = g.weight > 0
        w = jnp.where(active, g.weight, 1.0)
        ld = jnp.sum(jnp.log(jnp.abs(diag)), -1) + g.dim * jnp.log(w)
        total = total + jnp.sum(jnp.where(active, ld, 0.0))
    return total




def linear_logdet(problem: Problem, system, linear_solver=None) -> jax.Array:
    """``log det H`` of the normal equations ``system`` over the free variables.

    Uses ``linear_solver.logdet(problem, system)`` when the solver has one; otherwise the
    dense system's Cholesky factor (fixed rows/columns are identity and add 0).

    Raises:
        TypeError: the system is not dense and the solver has no ``logdet``.
    """
    fn = getattr(linear_solver, "logdet", None)
    if callable(fn):
        return fn(problem, system)
    if isinstance(system, DenseSystem):
        return logdet_spd(system.H)
    raise TypeError(f"linear_logdet: {type(linear_solver).__name__} builds a "
                    f"{type(system).__name__} and has no logdet(problem, system) method; "
                    "the Laplace loss needs log det H")


def num_active_residuals(problem: Problem):
    """Scalar residuals of the active factors (``weight > 0``)."""
    return sum(jnp.sum(g.weight > 0) * g.dim for g in problem.groups)


def laplace_terms(problem: Problem, optimum: Values, linear_solver=None) -> jax.Array:
    """The Laplace ``-log p(z | sigma)`` (loss b, see module doc) given the ``optimum``.

    Differentiable through ``optimum`` (e.g. :func:`implicit_solve`'s values) and the
    problem's float leaves. ``linear_solver`` builds ``J^T J`` (default dense Cholesky).
    """
    ls = DenseCholesky() if linear_solver is None else linear_solver
    logdet = linear_logdet(problem, ls.build(problem, linearize(problem, optimum)), ls)
    m = num_active_residuals(problem)
    n = jnp.sum(problem.free_mask())
    return (0.5 * cost(problem, optimum) - log_normaliser(problem)
            + 0.5 * logdet + 0.5 * (m - n) * jnp.log(2.0 * jnp.pi))


def laplace_nll(problem: Problem, values: Values, solver=None, **solve_kw) -> jax.Array:
    """Laplace-approximated ``-log p(z | sigma)`` of one problem (loss b, see module doc).

    Solves from ``values`` with :func:`implicit_solve` (reverse-differentiable w.r.t. the
    problem's float leaves, hence w.r.t. the sigmas the problem was built from).
    """
    solver = default_solver() if solver is None else solver
    sol = implicit_solve(problem, values, solver, **solve_kw)
    return laplace_terms(problem, sol.values, solver.linear_solver)


def trajectory_error(csam, values: Values, truth_world) -> jax.Array:
    """Mean squared position error (m^2) of a joint C-SAM estimate against the truth.

    ``csam`` is the :class:`~jaxsam.horizontal.csam.CsamProblem` (pose slices, anchors);
    each vehicle's poses are put in the common frame through its anchor and compared with
    ``truth_world`` ``(2, T, 3)``.
    """
    errs = []
    for v, sl in enumerate(csam.pose_slices):
        poses = values.poses[sl]
        if csam.anchors:
            poses = compose(values.poses[csam.anchors[v]][None], poses)
        errs.append(jnp.sum((poses[:, :2] - truth_world[v][:, :2]) ** 2, -1))
    return jnp.mean(jnp.concatenate(errs))


def csam_laplace_loss(scenario, layout, solver=None, **solve_kw):
    """Loss (b) for two-vehicle runs: ``loss(log_noise, data)`` per scalar measurement."""

    def loss(log_params, data):
        cp = joint_problem(scenario, layout, data, noise_from_log(log_params))
        m = num_active_residuals(cp.problem)
        return laplace_nll(cp.problem, cp.init, solver, **solve_kw) / m

    return loss


def csam_supervised_loss(scenario, layout, solver=None, **solve_kw):
    """Loss (a) for simulated two-vehicle runs: ``loss(log_noise, data)`` (m^2)."""

    def loss(log_params, data):
        cp = joint_problem(scenario, layout, data, noise_from_log(log_params))
        sol = implicit_solve(cp.problem, cp.init, default_solver() if solver is None else solver, **solve_kw)
        return trajectory_error(cp, sol.values, data.truth_world)

    return loss

"""Noise-parameter tuning by gradient, through the SAM solve and through the EKF.

- :func:`implicit_solve`: the SAM solve, reverse-differentiable by implicit differentiation
  at the optimum (exact Hessian by PCG, preconditioned with the solver's Gauss-Newton
  ``solve_rhs``); :func:`unrolled_gauss_newton` is the unrolled reference.
- Losses of ``log sigma``: (a) :func:`trajectory_error` / :func:`csam_supervised_loss`,
  (b) :func:`laplace_nll` / :func:`csam_laplace_loss`, (c) :func:`vertical_nll_loss` (the
  vertical EKF's innovation NLL).
- :func:`tune`: fit on a batch of runs with an optimistix minimiser.
- :mod:`jaxsam.tuning.fit`: the fits of ``jaxsam tune`` (:func:`csam_setup`, :func:`fit_csam`,
  :func:`check_csam_gradients`, :func:`ekf_setup`, :func:`fit_ekf`) and their helpers
  (:func:`fd_check`, :func:`time_call`, :func:`standard_errors`).
"""

from .ekf import VERTICAL_TRUE_FIELDS, vertical_nll_loss, vertical_params
from .implicit import (ImplicitSolution, exact_hessian, flatten_values, hessian_vector_product, implicit_solve,
                       pcg, unflatten_values, unrolled_gauss_newton)
from .losses import (csam_laplace_loss, csam_supervised_loss, default_solver, laplace_nll, laplace_terms,
                     num_active_residuals,
                     linear_logdet, log_noise, log_normaliser, noise_from_log, trajectory_error)
from .tune import TuneResult, batch_loss, tune
from .fit import (CsamSetup, check_csam_gradients, csam_setup, ekf_setup, fd_check, fit_csam, fit_ekf,
                  standard_errors, time_call)

__all__ = ["laplace_terms", "num_active_residuals", "implicit_solve", "ImplicitSolution", "unrolled_gauss_newton", "flatten_values",
           "unflatten_values", "hessian_vector_product", "exact_hessian", "pcg", "laplace_nll", "linear_logdet",
           "log_normaliser", "log_noise", "noise_from_log", "trajectory_error", "csam_laplace_loss",
           "csam_supervised_loss", "default_solver", "vertical_nll_loss", "vertical_params",
           "VERTICAL_TRUE_FIELDS", "tune", "TuneResult", "batch_loss", "CsamSetup", "csam_setup",
           "check_csam_gradients", "fit_csam", "ekf_setup", "fit_ekf", "fd_check", "time_call", "standard_errors"]

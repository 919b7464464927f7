"""The horizontal C-SAM smoother (paper section III) on an open estimator core.

- variables (:mod:`.variables`): ``Pose2``, ``Point2``, ``Vector`` and your own types;
- factors (:mod:`.factors`): ``@factor`` declares a kind from its residual; the built-in
  kinds (motion eq. 4-7, Cartesian observation eq. 8-14, rendezvous, between, priors);
- problems (:mod:`.problem`): ``make_problem`` computes the one column layout and reads the
  gauge from the graph;
- linear solvers (``AbstractLinearSolver``): ``DenseCholesky``, ``ChainSchur``,
  ``BlockJacobiPCG``, ``SparseCholesky``, ``CholmodCholesky`` (an XLA custom call, CPU), and
  the automatic choice (``choose_linear_solver``); shape bucketing (:mod:`.bucket`);
- ``solve`` (one damped loop, implicit-differentiation adjoint), ``solve_batch``,
  ``marginal_covariances``.
"""

from .variables import Point2, Pose2, Values, VariableType, Vector, vector_type
from .factors import (FactorGroup, FactorKind, anchored_range_bearing_factors, between_factors, factor,
                      motion_factors, point_factors, point_prior_factors, prior_factors,
                      range_bearing_factors, rendezvous_factors)
from .linear import AbstractLinearSolver, DenseCholesky
from .structured import ChainSchur
from .iterative import BlockJacobiPCG
from .sparse import SparseCholesky
from .cholmod import CholmodCholesky
from .motion import body_increment, motion_covariance, motion_edge, predict
from .observation import cartesian_observation, observation_covariance
from .problem import Layout, Problem, cost, dof, make_problem, residuals, stack_problems
from .adjoint import ImplicitAdjoint
from .auto import choose_linear_solver
from .solver import (CONVERGED, FAILED, MAX_ITERS, GaussNewton, LevenbergMarquardt, Solution,
                     default_linear_solver, marginal_covariance, marginal_covariances, solve, solve_batch,
                     solve_optimistix)

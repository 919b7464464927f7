"""The horizontal C-SAM smoother (paper section III): models, factors, problems, solvers."""

from .factors import (FactorGroup, anchored_range_bearing_factors, between_factors,
                      motion_factors, point_factors, point_prior_factors, prior_factors,
                      range_bearing_factors, rendezvous_factors)
from .linear import DenseCholesky
from .structured import ChainSchur
from .iterative import BlockJacobiPCG
from .motion import body_increment, motion_covariance, motion_edge, predict
from .observation import cartesian_observation, observation_covariance
from .problem import Problem, Values, cost, dof, make_problem, residuals, stack_problems
from .solver import (CONVERGED, FAILED, MAX_ITERS, GaussNewton, LevenbergMarquardt, Solution,
                     marginal_covariances, solve, solve_batch, solve_optimistix)

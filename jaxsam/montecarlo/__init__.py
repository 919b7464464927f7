"""Monte Carlo consistency studies: EKF SLAM, FEJ-EKF and SAM under ``vmap`` (NEES, ANEES).

- :mod:`.scenarios`: Bailey's simulator, Huang et al.'s circle and one C-SAM vehicle in one
  epoch form (:class:`SlamLayout`, :class:`SlamTrial`, :func:`make_scenario`).
- :mod:`.ekf`: EKF SLAM and the FEJ-EKF as one ``lax.scan`` (:func:`ekf_slam`).
- :mod:`.sam`: SAM with the data up to epoch ``k`` by masked factor weights (:func:`sam_at_epochs`).
- :mod:`.estimators`: per-trial ``key -> metrics`` functions (:func:`make_trial_fn`).
- :mod:`.runner`: :func:`monte_carlo`, batched, sharded over devices, split over processes.
- :mod:`.metrics`, :mod:`.chi2`: NEES, ANEES, chi-square bounds (no SciPy), ATE, RPE.
"""

from .chi2 import anees_bounds, chi2_quantile
from .ekf import ekf_slam, kalman_predict, kalman_update
from .estimators import filter_trial, make_trial_fn, sam_trial
from .metrics import consistency_summary, point_nees, pose_nees
from .runner import monte_carlo, run_keys, seed_share
from .sam import default_linear_solver, mask_to_epoch, sam_at_epochs, sam_problem
from .scenarios import SlamLayout, SlamTrial, SlamScenario, make_scenario

"""Generic Kalman-filter steps shared by the estimators (the vertical EKF, EKF SLAM).

:func:`condition` is the one measurement update: ``jaxsam.vertical`` and
``jaxsam.montecarlo.ekf`` both call it.
"""

from .kalman import (
    Conditioned as Conditioned,
    condition as condition,
    kalman_predict as kalman_predict,
    kalman_update as kalman_update,
)

"""Test problems shared by several test files (imported as ``_graphs``; not a test module)."""

import jax.numpy as jnp
import numpy as np

from jaxsam.geometry import between, wrap_angle
from jaxsam.horizontal import factors as F
from jaxsam.horizontal.problem import Values, make_problem


def pose_graph(truth, i, j, rng):
    """A points-free pose graph over ``truth`` ``(N, 3)``: edges ``i -> j`` measured with noise
    (0.02 m, 0.02 m, 0.01 rad), a prior on pose 0, and a noisy start (0.2 m, 0.05 rad).
    Returns ``(problem, initial values)``."""
    N = truth.shape[0]
    z = np.asarray(between(jnp.asarray(truth[i]), jnp.asarray(truth[j]))) + \
        rng.normal(0, [0.02, 0.02, 0.01], (i.size, 3))
    groups = [F.between_factors(i, j, z, covariance=np.diag([0.02, 0.02, 0.01]) ** 2),
              F.prior_factors([0], truth[:1], covariance=np.diag([0.1, 0.1, 0.05]) ** 2)]
    p = make_problem(N, 0, groups)
    init = truth + rng.normal(0, [0.2, 0.2, 0.05], truth.shape)
    init[:, 2] = np.asarray(wrap_angle(jnp.asarray(init[:, 2])))
    return p, Values(jnp.asarray(init), jnp.zeros((0, 2)))


def body_point(pose, m):
    """The point ``m`` ``(2,)`` in the body frame of ``pose`` ``[x, y, psi]``, written out in
    NumPy (an independent reference for g2o's ``EDGE_SE2_XY``)."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    d = np.asarray(m) - pose[:2]
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])


def xy_observations(truth, marks, every: int, rng, sigma: float = 0.1):
    """``(i, k, z)`` for pose ``i`` and landmark ``k`` whenever ``(i + k) % every == 0``: the
    landmark in the pose's body frame (:func:`body_point`) plus noise of ``sigma`` m."""
    for i in range(truth.shape[0]):
        for k, m in enumerate(marks):
            if (i + k) % every == 0:
                yield i, k, body_point(truth[i], m) + rng.normal(0, sigma, 2)

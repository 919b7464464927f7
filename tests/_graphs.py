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


def csam_trials(num_steps=24, trials=3):
    """``(scenario, layout, [joint C-SAM problems])``: ``trials`` simulated two-vehicle runs of
    one structure (the fixtures of the structured, sparse and CHOLMOD solver tests)."""
    import jax

    from jaxsam.horizontal.csam import joint_problem
    from jaxsam.simulation.two_vehicles import Scenario, make_layout, simulate

    sc = Scenario(num_steps=num_steps)
    layout = make_layout(sc)
    sim = jax.jit(lambda key: simulate(key, sc, layout))
    return sc, layout, [joint_problem(sc, layout, sim(jax.random.PRNGKey(k))) for k in range(trials)]


def vmap_steps(ls, cps, damping=1e-3):
    """Steps of ``ls`` on the stacked problems of ``cps`` in one ``vmap``, and the same steps
    by dense Cholesky one problem at a time: ``(batched, [dense])``."""
    import equinox as eqx
    import jax

    from jaxsam.horizontal.linear import DenseCholesky, linearize
    from jaxsam.horizontal.problem import problem_batch_axes, stack_problems

    stacked = stack_problems([c.problem for c in cps])
    poses = jnp.stack([c.init.poses for c in cps])
    points = jnp.stack([c.init.points for c in cps])

    def one(solver, p, q, l):
        return solver.solve(p, solver.build(p, linearize(p, Values(q, l))), damping)

    steps = jax.jit(jax.vmap(lambda p, q, l: one(ls, p, q, l), in_axes=(problem_batch_axes(stacked), 0, 0)))(
        stacked, poses, points)
    dense = eqx.filter_jit(lambda p, q, l: one(DenseCholesky(), p, q, l))   # one compile for all
    return steps, [dense(c.problem, c.init.poses, c.init.points) for c in cps]

"""SAM over one trial: the estimate at epoch ``t`` is the solution with the data up to ``t``.

The full problem is built once per trial (all ``K`` poses, all ``M`` landmarks, pose 0
fixed at ``layout.x0``, the known start, as in the filters); the data up to ``t`` is
selected only through the factor weights, so every ``t`` shares one structure and a
``vmap`` over ``t`` runs them in one compiled call:

- motion factor ``k -> k+1`` (between factor on the measured increment ``z_k`` with covariance
  ``R3(z_psi)^T Sigma_k R3(z_psi)``): weight ``k + 1 <= t``;
- observation at epoch ``e`` (Cartesian, eq. 11 covariance): weight ``e <= t``;
- *masking priors* holding the variables not yet reached at their initial values: a unit
  prior on pose ``j`` with weight ``j > t`` and on landmark ``i`` with weight
  ``first_seen_i > t``.

The masked part of the normal equations is then decoupled from the active part (its rows
are the identity), starts at its optimum and stays there, so the active part's solution is
exactly that of the truncated problem (tested). Initial values: dead reckoning of the
increments from ``x0``, and each landmark from its first sighting.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import compose, rotation, transform_point
from ..horizontal import factors as F
from ..horizontal.linear import DenseCholesky
from ..horizontal.problem import Problem, Values, make_problem
from ..horizontal.solver import LevenbergMarquardt, marginal_covariances, solve

__all__ = ["sam_problem", "mask_to_epoch", "dead_reckoning_init", "sam_at_epochs", "SamEstimate",
           "default_linear_solver", "epoch_grid"]


def _between_cov(z, Sig):
    R3 = jnp.eye(3).at[:2, :2].set(rotation(z[2]))
    C = R3.T @ Sig @ R3
    return 0.5 * (C + C.T)


def epoch_grid(num_epochs: int, every: int) -> np.ndarray:
    """Every ``every``-th epoch ``every, 2 every, ...`` and always the last one ``K-1``."""
    if every < 1 or num_epochs < 2:
        raise ValueError(f"epoch_grid: need every >= 1 and num_epochs >= 2, got {every}, {num_epochs}")
    return np.unique(np.append(np.arange(every, num_epochs, every), num_epochs - 1))


def dead_reckoning_init(layout, trial) -> Values:
    """Dead-reckoned poses from ``x0`` and each landmark at its first sighting."""
    def step(x, z):
        xn = compose(x, z)
        return xn, xn
    x0 = jnp.asarray(layout.x0, dtype=jnp.float64)
    _, xs = jax.lax.scan(step, x0, trial.increments)
    poses = jnp.concatenate([x0[None], xs], 0)
    first = np.zeros(layout.num_landmarks, np.int64)
    ids, rows = np.unique(np.asarray(layout.obs_landmark), return_index=True)  # first row per landmark
    first[ids] = rows
    pts = transform_point(poses[layout.obs_pose[first]], trial.obs_z[first])
    return Values(poses, pts)


def sam_problem(layout, trial, init: Values | None = None) -> tuple[Problem, Values]:
    """The full masked problem (all data active) and its initial values.

    Groups, in order: motion (between), observations (point), pose masking priors,
    landmark masking priors. Use :func:`mask_to_epoch` for the data up to ``t``.
    """
    K, M = layout.num_epochs, layout.num_landmarks
    init = dead_reckoning_init(layout, trial) if init is None else init
    cov = jax.vmap(_between_cov)(trial.increments, trial.increment_cov)
    groups = [
        F.between_factors(np.arange(K - 1), np.arange(1, K), trial.increments, covariance=cov),
        F.point_factors(layout.obs_pose, layout.obs_landmark, trial.obs_z, covariance=trial.obs_cov),
        F.prior_factors(np.arange(K), init.poses),
        F.point_prior_factors(np.arange(M), init.points),
    ]
    problem = make_problem(K, M, groups, fixed_poses=[0])
    return problem, init


def mask_to_epoch(problem: Problem, layout, t) -> Problem:
    """The problem with only the data up to epoch ``t`` active (``t`` may be traced)."""
    K = layout.num_epochs
    w_motion = (jnp.arange(1, K) <= t).astype(jnp.float64)
    w_obs = (jnp.asarray(layout.obs_pose) <= t).astype(jnp.float64)
    w_pose = (jnp.arange(K) > t).astype(jnp.float64)
    w_pt = (jnp.asarray(layout.first_seen) > t).astype(jnp.float64)
    ws = (w_motion, w_obs, w_pose, w_pt)
    groups = tuple(eqx.tree_at(lambda g: g.weight, g, w) for g, w in zip(problem.groups, ws))
    return eqx.tree_at(lambda p: p.groups, problem, groups)


class SamEstimate(NamedTuple):
    """SAM at epochs ``t`` (leading axis ``S``): pose ``t`` and every landmark, with marginals.

    Attributes:
        pose: ``(S, 3)``; pose_cov: ``(S, 3, 3)``; landmarks: ``(S, M, 2)``;
        landmark_cov: ``(S, M, 2, 2)``; cost: ``(S,)``; iterations, status: ``(S,)``;
        poses: ``(S, K, 3)`` the whole smoothed trajectory at ``t`` (poses after ``t`` at
        their initial values), only if asked for.
    """

    pose: jax.Array
    pose_cov: jax.Array
    landmarks: jax.Array
    landmark_cov: jax.Array
    cost: jax.Array
    iterations: jax.Array
    status: jax.Array
    poses: jax.Array | None = None


def _structure_trial(layout):
    from .scenarios import SlamTrial
    K, n = layout.num_epochs, layout.obs_pose.size
    return SlamTrial(np.zeros((K, 3)), np.tile([1.0, 0.0, 0.0], (K - 1, 1)),
                     np.broadcast_to(np.eye(3), (K - 1, 3, 3)), np.ones((n, 2)),
                     np.broadcast_to(np.eye(2), (n, 2, 2)))


def default_linear_solver(layout, kind: str = "auto"):
    """The linear solver for the SAM problems of ``layout`` (call outside ``jit``).

    ``kind``: ``"chain"``: :class:`jaxsam.horizontal.structured.ChainSchur` (block-tridiagonal
    pose chain + landmark Schur complement, linear in the trajectory length); ``"dense"``:
    :class:`DenseCholesky`; ``"auto"``: chain when that module is available.
    """
    if kind not in ("auto", "chain", "dense"):
        raise ValueError(f"default_linear_solver: kind must be auto, chain or dense, got {kind!r}")
    if kind == "dense":
        return DenseCholesky()
    try:
        from ..horizontal.structured import ChainSchur
    except ImportError:  # pragma: no cover - the structured solver is optional
        if kind == "chain":
            raise
        return DenseCholesky()
    problem, _ = sam_problem(layout, _structure_trial(layout))
    return ChainSchur(problem)


def sam_at_epochs(layout, trial, epochs, solver=None, keep_poses: bool = False,
                  linear_solver=None, epoch_batch: int | None = None) -> SamEstimate:
    """Solve the masked problem for each epoch in ``epochs`` (``(S,)`` ints): one ``vmap``
    over the epochs (``epoch_batch=None``) or ``lax.map`` over them, ``epoch_batch`` at a
    time (each solve then stops at its own iteration count; faster on CPU).

    ``solver`` defaults to Levenberg-Marquardt (40 iterations, rtol 1e-9) with
    ``linear_solver`` (default dense Cholesky; pass ``default_linear_solver(layout)``, built
    outside ``jit``, for the structured chain solver); marginals use the same linear
    solver. Call inside ``jit``.
    """
    problem, init = sam_problem(layout, trial)
    ls = DenseCholesky() if linear_solver is None else linear_solver
    solver = LevenbergMarquardt(max_iters=40, rtol=1e-9, linear_solver=ls) if solver is None else solver
    M = layout.num_landmarks

    def one(t):
        p = mask_to_epoch(problem, layout, t)
        sol = solve(p, init, solver, adjoint=None)
        pc, lc = marginal_covariances(p, sol.values, jnp.reshape(t, (1,)), jnp.arange(M), solver.linear_solver)
        return SamEstimate(sol.values.poses[t], pc[0], sol.values.points, lc, sol.cost,
                           sol.iterations, sol.status, sol.values.poses if keep_poses else None)

    ep = jnp.asarray(epochs)
    if epoch_batch is None:
        return jax.vmap(one)(ep)
    return jax.lax.map(one, ep, batch_size=int(epoch_batch))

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

from ..geometry import compose, rotation, transform_point, wrap_angle
from ..horizontal import factors as F
from ..horizontal.linear import DenseCholesky
from ..horizontal.problem import Problem, Values, make_problem
from ..horizontal.solver import LevenbergMarquardt, marginal_covariances, solve

__all__ = ["sam_problem", "mask_to_epoch", "dead_reckoning_init", "sam_at_epochs", "SamEstimate",
           "default_linear_solver", "epoch_grid", "sam_every_epoch", "sam_every_epoch_trial", "SamFilterEstimate",
           "make_sam_every_epoch_fn"]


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


# --- SAM at every epoch: incremental, warm-started, periodic relinearisation ---------------
#
# The filtering marginal of pose t given the data up to t, for every epoch t = 1..K-1, in one
# ``lax.scan`` over the epochs (vmap-able across runs). Variables are kept as corrections
# ``delta`` about a linearisation point ``theta_lin``; the carry holds the Gaussian of
# ``(delta_t, delta_L)`` (pose t and all landmarks) after eliminating poses 0..t-1 in time
# order, as information ``Lam`` and gradient ``eta`` (cost ``eta^T d + d^T Lam d / 2``).
#
# Every epoch t (exact for the linearisation point):
#   1. pose t enters at ``theta_hat_{t-1} (+) z_{t-1}`` (the previous optimum composed with
#      the increment), each landmark first seen at t at its first sighting;
#   2. the motion factor t-1 -> t and the observations of epoch t are linearised at
#      ``theta_lin`` and added to the Gaussian of ``(delta_{t-1}, delta_t, delta_L)``;
#   3. ``delta_{t-1}`` is eliminated (Schur complement, ``O(M^2)``), and the Gaussian's mean
#      and inverse give pose t, the landmarks and their marginal covariances.
# Every ``relinearize_every``-th epoch (and the last), SAM is relinearised: ``gn_steps``
# Gauss-Newton steps on the whole masked problem of the data up to t, warm-started from the
# current estimate, each one structured solve (``ChainSchur``: block-tridiagonal pose chain +
# landmark Schur complement, ``O(K M^2)``); the last step's factorisation gives the step and
# the marginal covariance of ``(pose t, L)`` together, which restarts the Gaussian at the new
# linearisation point. ``relinearize_every=1`` is full SAM at every epoch (each epoch a few
# warm-started GN steps); larger values are iSAM's periodic batch relinearisation (Kaess et
# al. 2008) with exact incremental updates in between.


def _take(group, idx):
    """The factors ``idx`` of ``group`` (``idx`` may be traced)."""
    sel = lambda a: jnp.asarray(a)[idx]  # noqa: E731
    return eqx.tree_at(lambda g: (g.indices, g.measurement, g.sqrt_info, g.weight), group,
                       (tuple(sel(i) for i in group.indices), sel(group.measurement), sel(group.sqrt_info),
                        sel(group.weight)))


def _add_delta(poses, d):
    p = poses + d
    return p.at[..., 2].set(wrap_angle(p[..., 2]))


def _chain_step_and_cov(ls, problem, values, cols):
    """One structured factorisation at ``values``: GN step ``-H^-1 g`` and ``H^-1[:, cols]``.

    The only place that reaches into the structured solver's internals (one factorisation
    with the gradient and the covariance columns as right-hand sides)."""
    from ..horizontal.linear import linearize
    system = ls.build(problem, linearize(problem, values))
    free = problem.free_mask()
    n, k = free.shape[0], cols.shape[0]
    E = jnp.zeros((n, k)).at[cols, jnp.arange(k)].set(1.0) * free[:, None]
    X = ls.solve_matrix(system, jnp.concatenate([(system.g * free)[:, None], E], 1))
    return -X[:, 0] * free, X[:, 1:] * free[:, None] * free[cols][None, :]


class SamFilterEstimate(NamedTuple):
    """SAM at every epoch ``t = 1..K-1`` (leading axis ``K-1``).

    Attributes:
        pose: ``(K-1, 3)`` pose t given the data up to t; pose_cov: ``(K-1, 3, 3)``;
        landmarks: ``(K-1, M, 2)``; landmark_cov: ``(K-1, M, 2, 2)`` (unit for landmarks not
        yet seen); relinearized: ``(K-1,)`` bool; poses: ``(K, 3)`` the smoothed trajectory
        after the last epoch.
    """

    pose: jax.Array
    pose_cov: jax.Array
    landmarks: jax.Array
    landmark_cov: jax.Array
    relinearized: jax.Array
    poses: jax.Array


def sam_every_epoch(layout, trial, linear_solver, *, relinearize_every: int = 1,
                    gn_steps: int = 2) -> SamFilterEstimate:
    """SAM with the data up to ``t`` at every epoch ``t`` (see the comment block above).

    ``linear_solver``: :class:`jaxsam.horizontal.structured.ChainSchur` of the masked problem
    (:func:`default_linear_solver` ``(layout, "chain")``, built outside ``jit``). Jit- and
    vmap-able over ``trial``; static shapes, one ``lax.scan`` over the epochs.
    """
    if relinearize_every < 1 or gn_steps < 1:
        raise ValueError(f"sam_every_epoch: relinearize_every and gn_steps must be >= 1, "
                         f"got {relinearize_every}, {gn_steps}")
    problem, init = sam_problem(layout, trial)
    ls = linear_solver
    K, M = layout.num_epochs, layout.num_landmarks
    nb = 3 + 2 * M
    g_motion, g_obs = problem.groups[0], problem.groups[1]
    first_row = np.zeros(M, np.int64)
    ids, rows = np.unique(np.asarray(layout.obs_landmark), return_index=True)
    first_row[ids] = rows
    first_row = jnp.asarray(first_row)
    first_seen = jnp.asarray(layout.first_seen)
    slot_obs = jnp.asarray(layout.slot_obs)
    slot_mask = jnp.asarray(layout.slot_mask, dtype=jnp.float64)
    obs_lm = jnp.asarray(layout.obs_landmark)
    lm_cols = 3 * K + jnp.arange(2 * M)

    slot_first = jnp.asarray(layout.slot_first, dtype=jnp.float64)
    eye2 = jnp.eye(2)

    def cheap(t, lin, P, mu):
        """Steps 1-3 for epoch t in covariance form (exact at the linearisation point):
        ``(delta_{t-1}, delta_L) ~ N(mu, P)`` becomes ``(delta_t, delta_L)``."""
        poses, pts = lin
        # 1-2a. motion t-1 -> t: r + Ja d_{t-1} + Jb d_t = n  =>  d_t = A d_{t-1} + c + noise
        xt = compose(_add_delta(poses[t - 1], mu[:3]), trial.increments[t - 1])
        poses = poses.at[t].set(xt)
        r, (Ja, Jb) = _take(g_motion, jnp.reshape(t - 1, (1,))).linearize(poses, pts)
        Jbi = jnp.linalg.inv(Jb[0])
        A = -Jbi @ Ja[0]
        Pt = A @ P[:3, :]
        P = P.at[:3, :].set(Pt).at[:, :3].set(Pt.T).at[:3, :3].set(A @ P[:3, :3] @ A.T + Jbi @ Jbi.T)
        mu = mu.at[:3].set(A @ mu[:3] - Jbi @ r[0])
        # 2b. landmarks first seen at t: d_l = G d_t + c_l + noise from their first sighting
        idx = slot_obs[t]
        pts = jnp.where((first_seen == t)[:, None], transform_point(xt[None], trial.obs_z[first_row]), pts)
        ro, (Jx, Jl) = _take(g_obs, idx).linearize(poses, pts)
        f = slot_first[t] * slot_mask[t]                       # (V,) initialising slots
        Jli = jnp.linalg.inv(Jl + (1.0 - f)[:, None, None] * eye2[None])
        G = -Jli @ Jx * f[:, None, None]                        # (V, 2, 3)
        c = 3 + 2 * obs_lm[idx][:, None] + jnp.arange(2)[None, :]   # (V, 2) rows in P
        nmask = jnp.zeros(nb).at[c.reshape(-1)].max(jnp.repeat(f, 2))
        S = jnp.zeros((nb, 3)).at[c.reshape(-1)].add(G.reshape(-1, 3))
        keep = 1.0 - nmask
        X = keep[:, None] * P + S @ P[:3, :]
        N = jnp.zeros((nb, nb)).at[c[:, :, None], c[:, None, :]].add(
            f[:, None, None] * jnp.einsum("vij,vkj->vik", Jli, Jli))
        P = X * keep[None, :] + X[:, :3] @ S.T + N
        mu = keep * mu + S @ mu[:3] + jnp.zeros(nb).at[c.reshape(-1)].add(
            (-jnp.einsum("vij,vj->vi", Jli, ro) * f[:, None]).reshape(-1))
        # 3. Kalman update with the other observations of epoch t (y = -r = J d + n)
        u = slot_mask[t] * (1.0 - slot_first[t])
        Jx, Jl, ro = Jx * u[:, None, None], Jl * u[:, None, None], ro * u[:, None]
        HP = jnp.einsum("vdi,in->vdn", Jx, P[:3, :]) + jnp.einsum("vdj,vjn->vdn", Jl, P[c, :])  # (V, 2, nb)
        V2 = 2 * idx.shape[0]
        HP = HP.reshape(V2, nb)
        cf = c.reshape(-1)
        Jxf = Jx.reshape(V2, 3)
        # S = H P H^T + I: H has a pose block (columns 0:3) and a landmark block per slot
        HPH = HP[:, :3] @ Jxf.T + jnp.einsum("avj,vbj->avb", HP[:, cf].reshape(V2, -1, 2), Jl).reshape(V2, V2)
        Sm = HPH + jnp.eye(V2)
        Sm = 0.5 * (Sm + Sm.T)
        innov = -ro.reshape(-1) - (jnp.einsum("vdi,i->vd", Jx, mu[:3]) + jnp.einsum("vdj,vj->vd", Jl, mu[c])).reshape(-1)
        cs = jax.scipy.linalg.cho_factor(Sm, lower=True)
        Kt = jax.scipy.linalg.cho_solve(cs, HP)                 # (V2, nb) = S^-1 H P
        mu = mu + Kt.T @ innov
        P = P - HP.T @ Kt
        P = 0.5 * (P + P.T)
        return (poses, pts), P, mu

    def relin(t, lin, mu):
        """Gauss-Newton on the masked problem of the data up to t, from the current estimate."""
        poses, pts = lin
        v = Values(poses.at[t].set(_add_delta(poses[t], mu[:3])), pts + mu[3:].reshape(M, 2))
        p = mask_to_epoch(problem, layout, t)
        cols = jnp.concatenate([3 * t + jnp.arange(3), lm_cols])

        def gn(_, v):
            step, _ = _chain_step_and_cov(ls, p, v, cols[:0])
            return Values(_add_delta(v.poses, step[:3 * K].reshape(K, 3)), v.points + step[3 * K:].reshape(M, 2))

        v = jax.lax.fori_loop(0, gn_steps - 1, gn, v)
        step, C = _chain_step_and_cov(ls, p, v, cols)
        P = C[cols]
        return (v.poses, v.points), 0.5 * (P + P.T), step[cols], step

    def body(carry, t):
        lin, P, mu, _ = carry
        lin, P, mu = cheap(t, lin, P, mu)
        do = (t % relinearize_every == 0) | (t == K - 1)
        lin, P, mu, step = jax.lax.cond(do, lambda _: relin(t, lin, mu),
                                        lambda _: (lin, P, mu, jnp.zeros(3 * K + 2 * M)), None)
        pose = _add_delta(lin[0][t], mu[:3])
        pts = lin[1] + mu[3:].reshape(M, 2)
        lc = P[3:, 3:].reshape(M, 2, M, 2)[jnp.arange(M), :, jnp.arange(M), :]
        return (lin, P, mu, step), (pose, P[:3, :3], pts, lc, do)

    P0 = jnp.zeros((nb, nb)).at[3:, 3:].set(jnp.eye(2 * M))   # pose 0 known; unseen landmarks: unit
    carry0 = ((init.poses, init.points), P0, jnp.zeros(nb), jnp.zeros(3 * K + 2 * M))
    (lin, _, _, step), (pose, pc, pts, lc, do) = jax.lax.scan(body, carry0, jnp.arange(1, K))
    smoothed = _add_delta(lin[0], step[:3 * K].reshape(K, 3))
    return SamFilterEstimate(pose, pc, pts, lc, do, smoothed)


def sam_every_epoch_trial(layout, trial, linear_solver, *, relinearize_every: int = 1,
                          gn_steps: int = 2) -> dict:
    """Per-epoch metrics of :func:`sam_every_epoch` (the entries of the filters' trial
    functions, at every epoch ``1..K-1``), plus ``ate_smoothed`` and RPE of the final
    smoothed trajectory."""
    from .metrics import ate, point_nees, pose_error, pose_nees, rpe
    r = sam_every_epoch(layout, trial, linear_solver, relinearize_every=relinearize_every, gn_steps=gn_steps)
    K = layout.num_epochs
    ep = jnp.arange(1, K)
    xt = trial.truth[1:]
    valid = jnp.asarray(layout.first_seen)[None, :] <= ep[:, None]
    e = pose_error(xt, r.pose)
    tr, rr = rpe(trial.truth, r.poses)
    return dict(nees_pose=pose_nees(xt, r.pose, r.pose_cov),
                nees_landmarks=point_nees(jnp.broadcast_to(layout.landmarks, r.landmarks.shape), r.landmarks,
                                          r.landmark_cov, valid),
                pos_err2=jnp.sum(e[:, :2] ** 2, -1), heading_err=e[:, 2],
                sigma_heading=jnp.sqrt(r.pose_cov[:, 2, 2]),
                ate=jnp.sqrt(jnp.mean(jnp.sum(e[:, :2] ** 2, -1))),
                ate_smoothed=ate(trial.truth[1:], r.poses[1:]), rpe_trans=tr, rpe_rot=rr,
                iterations=jnp.full((), gn_steps), status=jnp.zeros((), jnp.int32),
                relinearized=r.relinearized)


def make_sam_every_epoch_fn(scenario, linear_solver=None, *, relinearize_every: int = 1, gn_steps: int = 2):
    """``key -> metrics`` of :func:`sam_every_epoch_trial` on ``scenario`` (a
    :class:`jaxsam.montecarlo.scenarios.SlamScenario`); the chain solver is built here when
    not given (outside ``jit``)."""
    layout = scenario.layout
    ls = default_linear_solver(layout, "chain") if linear_solver is None else linear_solver
    return lambda key: sam_every_epoch_trial(layout, scenario.simulate(key), ls,
                                             relinearize_every=relinearize_every, gn_steps=gn_steps)

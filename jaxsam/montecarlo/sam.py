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
from ..horizontal.linear import DenseCholesky, linearize
from ..horizontal.problem import Layout, Problem, Values, make_problem
from ..horizontal.variables import Point2, Pose2
from ..horizontal.solver import LevenbergMarquardt, marginal_covariances, solve

__all__ = ["sam_problem", "mask_to_epoch", "dead_reckoning_init", "sam_at_epochs", "SamEstimate",
           "default_linear_solver", "epoch_grid", "sam_every_epoch", "sam_every_epoch_trial", "SamFilterEstimate",
           "make_sam_every_epoch_fn"]


def _between_cov(z, Sig):
    R3 = jnp.eye(3).at[:2, :2].set(rotation(z[2]))
    C = R3.T @ Sig @ R3
    return 0.5 * (C + C.T)


def _sqrt_info_small(cov):
    """Upper-triangular ``W`` with ``W^T W = cov^-1`` for ``(k, 2, 2)`` or ``(k, 3, 3)``
    covariances, elementwise (as :func:`jaxsam.horizontal.noise.sqrt_information_from_covariance`,
    without its batched LAPACK calls: see :func:`_cholesky`)."""
    d = cov.shape[-1]
    info = _inv3(cov) if d == 3 else _inv2(cov)
    info = 0.5 * (info + _tr(info))
    if d == 3:
        return _tr(_chol3(info))
    l00 = jnp.sqrt(info[..., 0, 0])
    l10 = info[..., 1, 0] / l00
    l11 = jnp.sqrt(info[..., 1, 1] - l10 * l10)
    z = jnp.zeros_like(l00)
    return jnp.stack([jnp.stack([l00, l10], -1), jnp.stack([z, l11], -1)], -2)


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
        F.between_factors(np.arange(K - 1), np.arange(1, K), trial.increments, sqrt_info=_sqrt_info_small(cov)),
        F.point_factors(layout.obs_pose, layout.obs_landmark, trial.obs_z, sqrt_info=_sqrt_info_small(trial.obs_cov)),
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
# ``delta`` about a linearisation point ``theta_lin``; the carry holds the Gaussian
# ``N(mu, P)`` of ``(delta_t, delta_L)`` (pose t and all landmarks, ordered by the small
# :class:`Layout` ``(Pose2: 1, Point2: M)``) after eliminating poses 0..t-1 in time order.
#
# Every epoch t (exact for the linearisation point, covariance form, no factorisation larger
# than the epoch's observations):
#   1. pose t enters at ``theta_hat_{t-1} (+) z_{t-1}`` (the previous estimate composed with
#      the increment), each landmark first seen at t at its first sighting;
#   2. the motion factor t-1 -> t and the first sightings are added by propagation
#      (``delta_t = A delta_{t-1} + c + noise``, ``delta_l = G delta_t + c_l + noise``: pose
#      t-1 is eliminated exactly, since nothing else at t touches it);
#   3. the other observations of epoch t are one Kalman update of ``(delta_t, delta_L)``.
# Every ``relinearize_every``-th epoch (and the last), SAM is relinearised: ``gn_steps``
# Gauss-Newton steps on the whole problem of the data up to t, warm-started from the current
# estimates (every pose at its latest estimate), each one structured elimination specialised
# to this problem (:func:`_chain_landmark_step`: block-tridiagonal pose chain in time order,
# the landmarks as a border whose own block is block diagonal; all blocks gathered per epoch
# and per landmark, no scatter, no ``n x n`` array). The last step's elimination also gives
# the Gaussian of ``(pose t, L)`` at its linearisation point in closed form (the chain ends at
# t: ``Cov = [[C_t^-T C_t^-1 + Q S^-1 Q^T, -Q S^-1], [., S^-1]]``, ``Q = C_t^-T W_t``, ``S`` the
# landmarks' Schur complement), which restarts the incremental steps. ``relinearize_every=1``
# is full SAM at every epoch (a few warm-started GN steps each); larger values are iSAM's
# periodic batch relinearisation (Kaess et al. 2008) with exact incremental steps between.
#
# Flat vectors of the problem use its :class:`~jaxsam.horizontal.problem.Layout`
# (``flatten``, ``retract``, ``columns``); the per-epoch and per-landmark block gathers come
# from the scenario's static slot arrays (the factor graph), computed once with NumPy.


def _take(group, idx):
    """The factors ``idx`` of ``group`` (``idx`` may be traced)."""
    sel = lambda a: jnp.asarray(a)[idx]  # noqa: E731
    return eqx.tree_at(lambda g: (g.indices, g.measurement, g.sqrt_info, g.weight), group,
                       (tuple(sel(i) for i in group.indices), sel(group.measurement), sel(group.sqrt_info),
                        sel(group.weight)))


# small dense kernels as elementwise expressions over leading batch axes (XLA fuses them
# inside the scans; batched LAPACK calls on 3 x 3 blocks would dominate on CPU)

def _mm(A, B):
    """``A @ B`` for small trailing matrices, as a sum of broadcast products."""
    return sum(A[..., :, k:k + 1] * B[..., k:k + 1, :] for k in range(A.shape[-1]))


def _tr(A):
    return jnp.swapaxes(A, -1, -2)


def _chol3(A):
    a00, a10, a11 = A[..., 0, 0], A[..., 1, 0], A[..., 1, 1]
    a20, a21, a22 = A[..., 2, 0], A[..., 2, 1], A[..., 2, 2]
    l00 = jnp.sqrt(a00)
    l10, l20 = a10 / l00, a20 / l00
    l11 = jnp.sqrt(a11 - l10 * l10)
    l21 = (a21 - l20 * l10) / l11
    l22 = jnp.sqrt(a22 - l20 * l20 - l21 * l21)
    z = jnp.zeros_like(l00)
    return jnp.stack([jnp.stack([l00, z, z], -1), jnp.stack([l10, l11, z], -1), jnp.stack([l20, l21, l22], -1)], -2)


def _lsolve3(C, B):
    """``C^-1 B``, ``C`` lower triangular ``(..., 3, 3)``, ``B`` ``(..., 3, m)``."""
    x0 = B[..., 0, :] / C[..., 0, 0, None]
    x1 = (B[..., 1, :] - C[..., 1, 0, None] * x0) / C[..., 1, 1, None]
    x2 = (B[..., 2, :] - C[..., 2, 0, None] * x0 - C[..., 2, 1, None] * x1) / C[..., 2, 2, None]
    return jnp.stack([x0, x1, x2], -2)


def _usolve3(C, B):
    """``C^-T B``, ``C`` lower triangular."""
    x2 = B[..., 2, :] / C[..., 2, 2, None]
    x1 = (B[..., 1, :] - C[..., 2, 1, None] * x2) / C[..., 1, 1, None]
    x0 = (B[..., 0, :] - C[..., 1, 0, None] * x1 - C[..., 2, 0, None] * x2) / C[..., 0, 0, None]
    return jnp.stack([x0, x1, x2], -2)


def _inv3(A):
    """Inverse of ``(..., 3, 3)`` by the adjugate."""
    a, b, c = A[..., 0, 0], A[..., 0, 1], A[..., 0, 2]
    d, e, f = A[..., 1, 0], A[..., 1, 1], A[..., 1, 2]
    g, h, i = A[..., 2, 0], A[..., 2, 1], A[..., 2, 2]
    co = [[e * i - f * h, c * h - b * i, b * f - c * e],
          [f * g - d * i, a * i - c * g, c * d - a * f],
          [d * h - e * g, b * g - a * h, a * e - b * d]]
    det = a * co[0][0] + b * co[1][0] + c * co[2][0]
    return jnp.stack([jnp.stack(r, -1) for r in co], -2) / det[..., None, None]


def _inv2(A):
    a, b, c, d = A[..., 0, 0], A[..., 0, 1], A[..., 1, 0], A[..., 1, 1]
    det = a * d - b * c
    return jnp.stack([jnp.stack([d, -b], -1), jnp.stack([-c, a], -1)], -2) / det[..., None, None]


# Small dense Cholesky factorisations and triangular solves in plain JAX, not LAPACK: under
# ``vmap`` across runs the LAPACK custom calls become jaxlib's batched kernels, which hand the
# batch to the CPU client's intra-op thread pool (``ParallelBatchMap``); with the
# single-thread flags of :func:`jaxsam.montecarlo.runner.configure_cpu` two Monte Carlo runs
# here hung for minutes in it (every thread waiting, 2026-12-17, jaxlib 0.10.2). The sizes
# (the epoch's observations, 2 M landmark scalars) are small, so n column steps are cheap.

def _cholesky(A):
    """Lower Cholesky factor of a symmetric positive-definite ``(n, n)`` matrix."""
    n = A.shape[-1]
    ar = jnp.arange(n)

    def step(j, LA):
        L, A = LA
        col = jnp.where(ar >= j, A[:, j] / jnp.sqrt(A[j, j]), 0.0)
        return L.at[:, j].set(col), A - col[:, None] * col[None, :]

    return jax.lax.fori_loop(0, n, step, (jnp.zeros_like(A), A), unroll=2)[0]


def _solve_lower(L, B):
    """``L^-1 B`` for lower-triangular ``L`` ``(n, n)``, ``B`` ``(n, m)``."""
    n = L.shape[-1]

    def step(i, X):
        return X.at[i].set((B[i] - L[i] @ X) / L[i, i])

    return jax.lax.fori_loop(0, n, step, jnp.zeros_like(B), unroll=2)


def _solve_upper_t(L, B):
    """``L^-T B`` for lower-triangular ``L``."""
    n = L.shape[-1]

    def step(k, X):
        i = n - 1 - k
        return X.at[i].set((B[i] - L[:, i] @ X) / L[i, i])

    return jax.lax.fori_loop(0, n, step, jnp.zeros_like(B), unroll=2)


class _EpochStructure(NamedTuple):
    """Static gathers of the masked problem (NumPy, from the scenario's layout): the
    observations of each epoch (slots) and of each landmark, and where the first sighting
    of each landmark is."""

    slot_obs: np.ndarray      # (K, V) observation rows of each epoch
    slot_mask: np.ndarray     # (K, V) float
    slot_first: np.ndarray    # (K, V) float: the first sighting of its landmark
    slot_lm: np.ndarray       # (K, V) landmark of each slot
    lm_obs: np.ndarray        # (M, C) observation rows of each landmark
    lm_mask: np.ndarray       # (M, C) float
    first_row: np.ndarray     # (M,) observation row of each landmark's first sighting
    first_seen: np.ndarray    # (M,)
    order: np.ndarray         # (M,) landmarks by first sighting (the Schur complement's order)
    chunks: tuple             # ((first pose, end pose, landmarks seen by then), ...) static


_CHUNK = 32   # poses per block of the landmarks' Schur complement (one GEMM each)


def _epoch_structure(layout) -> _EpochStructure:
    M = layout.num_landmarks
    obs_lm = np.asarray(layout.obs_landmark, np.int64)
    first_row = np.zeros(M, np.int64)
    ids, rows = np.unique(obs_lm, return_index=True)
    first_row[ids] = rows
    counts = np.bincount(obs_lm, minlength=M)
    C = int(counts.max())
    lm_obs = np.zeros((M, C), np.int64)
    lm_mask = np.zeros((M, C))
    order = np.argsort(obs_lm, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)])
    for j in range(M):  # one-off set-up
        lm_obs[j, :counts[j]] = order[starts[j]:starts[j + 1]]
        lm_mask[j, :counts[j]] = 1.0
    slot_obs = np.asarray(layout.slot_obs, np.int64)
    first_seen = np.asarray(layout.first_seen, np.int64)
    order = np.argsort(first_seen, kind="stable")
    K = slot_obs.shape[0]
    chunks = tuple((a, min(a + _CHUNK, K), int(np.sum(first_seen < min(a + _CHUNK, K))))
                   for a in range(0, K, _CHUNK))
    return _EpochStructure(slot_obs, np.asarray(layout.slot_mask, np.float64),
                           np.asarray(layout.slot_first, np.float64), obs_lm[slot_obs], lm_obs, lm_mask,
                           first_row, first_seen, order, chunks)


def _chain_landmark_blocks(problem, lin, st: _EpochStructure):
    """The normal equations ``H = A^T A``, ``g = A^T r`` of a problem of :func:`sam_problem`'s
    structure, in blocks: ``D (K, 3, 3)`` pose diagonal, ``L (K, 3, 3)`` ``H[s, s-1]``, ``E (K,
    3, M, 2)`` pose-landmark (landmarks in first-sighting order ``st.order``), ``Hll (M, 2, 2)`` landmark diagonal (landmarks couple only
    through poses), ``gp (K, 3)``, ``gl (M, 2)``. Fixed variables: Jacobian columns zeroed,
    diagonal 1 (as every linear solver of :mod:`jaxsam.horizontal.linear`)."""
    (rm, ro, rp, rl), (Jm, Jo, Jp, Jl_) = lin.residuals, lin.jacobians
    fp = problem.fixed[0]
    fl = problem.fixed[1]
    free_p = 1.0 - jnp.asarray(fp, jnp.float64)
    free_l = 1.0 - jnp.asarray(fl, jnp.float64)
    K, M = free_p.shape[0], free_l.shape[0]
    # motion k -> k+1 (sam_problem: between_factors(arange(K-1), arange(1, K)))
    Ja, Jb = Jm[0] * free_p[:-1, None, None], Jm[1] * free_p[1:, None, None]
    z1 = jnp.zeros((1, 3, 3))
    D = jnp.concatenate([_tr(Ja) @ Ja, z1]) + jnp.concatenate([z1, _tr(Jb) @ Jb])
    L = jnp.concatenate([z1, _tr(Jb) @ Ja])
    gp = jnp.concatenate([jnp.einsum("kdi,kd->ki", Ja, rm), jnp.zeros((1, 3))]) + \
        jnp.concatenate([jnp.zeros((1, 3)), jnp.einsum("kdi,kd->ki", Jb, rm)])
    # observations, gathered per epoch (slots) and per landmark
    sm = jnp.asarray(st.slot_mask)
    Jx = Jo[0][st.slot_obs] * (sm * free_p[:, None])[..., None, None]          # (K, V, 2, 3)
    Jl = Jo[1][st.slot_obs] * (sm * free_l[st.slot_lm])[..., None, None]      # (K, V, 2, 2)
    r = ro[st.slot_obs] * sm[..., None]
    D = D + jnp.einsum("kvdi,kvdj->kij", Jx, Jx)
    gp = gp + jnp.einsum("kvdi,kvd->ki", Jx, r)
    # E[k, :, j, :] = sum of Jx^T Jl over the slots of epoch k on landmark j: a scatter-add on
    # static indices (under vmap the runs are its window: one pass, no per-run indices)
    kk = np.repeat(np.arange(K), st.slot_lm.shape[1])
    rank = np.argsort(st.order)                 # E's landmark axis in first-sighting order
    E = jnp.zeros((K, 3, M, 2)).at[kk, :, rank[st.slot_lm.reshape(-1)], :].add(
        jnp.einsum("kvdi,kvdj->kvij", Jx, Jl).reshape(-1, 3, 2))
    lmm = jnp.asarray(st.lm_mask) * free_l[:, None]
    Jll = Jo[1][st.lm_obs] * lmm[..., None, None]                               # (M, C, 2, 2)
    Hll = jnp.einsum("mcdi,mcdj->mij", Jll, Jll)
    gl = jnp.einsum("mcdi,mcd->mi", Jll, ro[st.lm_obs])
    # masking priors (sam_problem: prior_factors(arange(K)), point_prior_factors(arange(M)))
    Jp = Jp[0] * free_p[:, None, None]
    Jq = Jl_[0] * free_l[:, None, None]
    D = D + _tr(Jp) @ Jp + jnp.eye(3)[None] * (1.0 - free_p)[:, None, None]
    gp = gp + jnp.einsum("kdi,kd->ki", Jp, rp)
    Hll = Hll + _tr(Jq) @ Jq + jnp.eye(2)[None] * (1.0 - free_l)[:, None, None]
    gl = gl + jnp.einsum("kdi,kd->ki", Jq, rl)
    return D, L, E, Hll, gp, gl


def _chain_landmark_step(D, L, E, Hll, gp, gl, t, st: _EpochStructure):
    """Gauss-Newton step ``-H^-1 g`` from the blocks of :func:`_chain_landmark_blocks` and
    the covariance ``(3 + 2M, 3 + 2M)`` of ``(pose t, landmarks)`` at the same point.

    Block Cholesky along the pose chain in time order (``lax.scan`` of 3 x 3 kernels), then
    ``W = Lc^-1 [E, -g]`` (the landmark columns and the right-hand side), the landmarks'
    Schur complement ``S = Hll - W^T W`` and its Cholesky. ``W`` is a staircase: pose s only
    reaches the landmarks seen by s, and poses after t (no data) give 0. So with the
    landmarks in first-sighting order, ``W`` is computed in blocks of ``_CHUNK`` poses, each
    only as wide as the landmarks seen by its end and skipped (a branch) after t, and each
    adds one GEMM to ``S``. Valid for the pose covariance only when pose t ends its chain
    (``H[t+1, t] = 0``: the data is up to t)."""
    K, M = D.shape[0], Hll.shape[0]
    b = 2 * M
    o = st.order
    El = E.reshape(K, 3, b)                   # already in first-sighting order

    def chain(Cp, x):
        Ds, Ls = x
        Mm = _tr(_lsolve3(Cp, _tr(Ls)))       # L_s C_{s-1}^-T
        C = _chol3(Ds - _mm(Mm, _tr(Mm)))
        return C, (C, Mm)

    _, (C, Mm) = jax.lax.scan(chain, jnp.eye(3), (D, L))
    Ci = _lsolve3(C, jnp.broadcast_to(jnp.eye(3), C.shape))      # C_s^-1
    G = -(Ci @ Mm)                                                # W_s = Ci_s ER_s + G_s W_{s-1}

    def sweep(w, x):
        Cis, Gs, ERs = x
        w = _mm(Cis, ERs) + _mm(Gs, w)
        return w, w

    S = jnp.einsum("mij,mn->minj", Hll[o], jnp.eye(M)).reshape(b, b)
    rhs = -gl[o].reshape(b)
    W_prev = jnp.zeros((3, 1))
    Ws = []
    for a, e, n in st.chunks:                  # static blocks of poses
        w2 = 2 * n
        ER = jnp.concatenate([El[a:e, :, :w2], -gp[a:e, :, None]], 2)
        W0 = jnp.concatenate([W_prev[:, :-1], jnp.zeros((3, w2 + 1 - W_prev.shape[1])), W_prev[:, -1:]], 1)

        def block(W0=W0, a=a, e=e, ER=ER, w2=w2):
            last, Wc = jax.lax.scan(sweep, W0, (Ci[a:e], G[a:e], ER))
            Wf, Yf = Wc[:, :, :w2].reshape(3 * (e - a), w2), Wc[:, :, w2].reshape(3 * (e - a))
            return last, Wc, Wf.T @ Wf, Wf.T @ Yf

        W_prev, Wc, dS, dr = jax.lax.cond(
            a <= t, block, lambda W0=W0, a=a, e=e, w2=w2: (W0, jnp.zeros((e - a, 3, w2 + 1)),
                                                           jnp.zeros((w2, w2)), jnp.zeros(w2)))
        S = S.at[:w2, :w2].add(-dS)
        rhs = rhs.at[:w2].add(-dr)
        Ws.append(jnp.concatenate([Wc[:, :, :w2], jnp.zeros((e - a, 3, b - w2)), Wc[:, :, w2:]], 2))
    W = jnp.concatenate(Ws, 0)
    Wb, Y = W[:, :, :b], W[:, :, b]
    Ls = _cholesky(S)
    Li = _solve_lower(Ls, jnp.concatenate([jnp.eye(b), rhs[:, None]], 1))
    xl = _solve_upper_t(Ls, Li[:, b:])[:, 0]
    Z = (Y - jnp.einsum("kib,b->ki", Wb, xl))[:, :, None]
    Mnext = jnp.concatenate([Mm[1:], jnp.zeros((1, 3, 3))])

    def bwd(xn, x):
        Cs, Mn, Zs = x
        xs = _usolve3(Cs, Zs - _mm(_tr(Mn), xn))
        return xs, xs

    _, xp = jax.lax.scan(bwd, jnp.zeros((3, 1)), (C, Mnext, Z), reverse=True)
    Sinv = Li[:, :b].T @ Li[:, :b]                   # S^-1 = L^-T L^-1
    Ct = jax.lax.dynamic_index_in_dim(C, t, keepdims=False)
    Q = _usolve3(Ct, jax.lax.dynamic_index_in_dim(Wb, t, keepdims=False))     # (A^-1 E)_t
    Cit = jax.lax.dynamic_index_in_dim(Ci, t, keepdims=False)
    QS = Q @ Sinv
    Pxx = _tr(Cit) @ Cit + QS @ Q.T
    # back to the landmarks' own order
    inv = np.argsort(o)
    cols = (2 * inv[:, None] + np.arange(2)[None, :]).reshape(-1)
    Sinv, QS = Sinv[cols][:, cols], QS[:, cols]
    P = jnp.block([[0.5 * (Pxx + Pxx.T), -QS], [-QS.T, Sinv]])
    return xp[:, :, 0], xl.reshape(M, 2)[inv], P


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


def sam_every_epoch(layout, trial, linear_solver=None, *, relinearize_every: int = 1,
                    gn_steps: int = 2) -> SamFilterEstimate:
    """SAM with the data up to ``t`` at every epoch ``t`` (see the comment block above).

    ``linear_solver``: must be ``None``: the elimination is specialised to the problem's
    chain-plus-landmarks structure (the earlier ``ChainSchur`` argument is gone). Jit- and vmap-able over ``trial``; static
    shapes, one ``lax.scan`` over the epochs; a relinearisation is a ``lax.cond`` on the
    (unbatched) epoch, so under ``vmap`` across runs it stays a branch.
    """
    if relinearize_every < 1 or gn_steps < 1:
        raise ValueError(f"sam_every_epoch: relinearize_every and gn_steps must be >= 1, "
                         f"got {relinearize_every}, {gn_steps}")
    if linear_solver is not None:
        raise ValueError("sam_every_epoch: linear_solver must be None (the elimination is built in)")
    K = layout.num_epochs
    incremental, relinearize, output, carry0 = _every_epoch_steps(layout, trial, gn_steps)

    def body(carry, t):
        carry = incremental(t, carry)
        do = (t % relinearize_every == 0) | (t == K - 1)
        carry = jax.lax.cond(do, lambda: relinearize(t, carry), lambda: carry)
        return carry, output(t, carry) + (do,)

    carry, (pose, pc, pts, lc, do) = jax.lax.scan(body, carry0, jnp.arange(1, K))
    return SamFilterEstimate(pose, pc, pts, lc, do, carry[4])


def _every_epoch_steps(layout, trial, gn_steps):
    """The pieces of :func:`sam_every_epoch` for one trial: ``incremental(t, carry)``,
    ``relinearize(t, carry)``, ``output(t, carry)`` and the initial carry ``(poses, points,
    P, mu, smoothed)``."""
    problem, init = sam_problem(layout, trial)
    lay = problem.layout
    K, M = lay.count(Pose2), lay.count(Point2)
    gauss = Layout((Pose2, Point2), (1, M))            # the Gaussian's (pose t, L) ordering
    nb = gauss.num_variables
    # its column ranges (contiguous: static slices, not gathers)
    xcol = slice(gauss.offsets[gauss.position(Pose2)], gauss.offsets[gauss.position(Pose2)] + Pose2.dim)
    lcol = slice(gauss.offsets[gauss.position(Point2)], gauss.offsets[gauss.position(Point2)] + Point2.dim * M)
    st = _epoch_structure(layout)
    g_motion, g_obs = problem.groups[0], problem.groups[1]
    eye2M = jnp.eye(M)

    def split(v):
        d = gauss.unflatten(v)
        return d.poses[0], d.points

    def incremental(t, carry):
        """Steps 1-3 for epoch t: ``(delta_{t-1}, delta_L) ~ N(mu, P)`` becomes ``(delta_t, delta_L)``."""
        poses, pts, P, mu, smoothed = carry
        mx, ml = split(mu)
        # 1-2a. motion t-1 -> t: r + Ja d_{t-1} + Jb d_t = n  =>  d_t = A d_{t-1} + c + Jb^-1 n
        prev = Pose2.retract(poses[t - 1], mx)
        xt = compose(prev, trial.increments[t - 1])
        poses = poses.at[t].set(xt)
        r, (Ja, Jb) = _take(g_motion, jnp.reshape(t - 1, (1,))).linearize(Values(poses, pts))
        Jbi = _inv3(Jb[0])
        A = -Jbi @ Ja[0]
        Pt = A @ P[xcol, :]
        P = P.at[xcol, :].set(Pt).at[:, xcol].set(Pt.T)
        P = P.at[xcol, xcol].set(Pt[:, xcol] @ A.T + Jbi @ Jbi.T)
        mu = mu.at[xcol].set(A @ mx - Jbi @ r[0])
        poses = poses.at[t - 1].set(prev)       # pose t-1 is no longer linearised: keep its estimate
        # 2b. landmarks first seen at t: d_l = G d_t + c_l + Jl^-1 n from their first sighting
        idx = jnp.asarray(st.slot_obs)[t]
        fresh = jnp.asarray(st.first_seen) == t
        pts = jnp.where(fresh[:, None], transform_point(xt[None], trial.obs_z[st.first_row]), pts)
        ro, (Jx, Jl) = _take(g_obs, idx).linearize(Values(poses, pts))
        mask, first = jnp.asarray(st.slot_mask)[t], jnp.asarray(st.slot_first)[t]
        onehot = (jnp.asarray(st.slot_lm)[t][:, None] == jnp.arange(M)[None, :]).astype(jnp.float64) * mask[:, None]
        f = first * mask

        def augment(P, mu):
            Jli = _inv2(Jl + (1.0 - f)[:, None, None] * jnp.eye(2)[None])
            G = -Jli @ Jx
            Of = onehot * f[:, None]                                          # (V, M)
            fl = jnp.sum(Of, 0)
            S = jnp.zeros((nb, 3)).at[lcol].set(jnp.einsum("vm,vab->mab", Of, G).reshape(2 * M, 3))
            keep = jnp.ones(nb).at[lcol].set(jnp.repeat(1.0 - fl, 2))
            N = jnp.einsum("vm,vab->mab", Of, Jli @ _tr(Jli))
            N = jnp.zeros((nb, nb)).at[lcol, lcol].set(
                jnp.einsum("mab,mn->manb", N, eye2M).reshape(2 * M, 2 * M))
            X = keep[:, None] * P + S @ P[xcol, :]
            P = X * keep[None, :] + X[:, xcol] @ S.T + N
            cl = jnp.einsum("vm,va->ma", Of, -jnp.einsum("vij,vj->vi", Jli, ro))
            return P, keep * mu + S @ mu[xcol] + jnp.zeros(nb).at[lcol].set(cl.reshape(-1))

        # most epochs see no new landmark (static per epoch: a branch, also under vmap)
        P, mu = jax.lax.cond(jnp.asarray(st.slot_first.any(1))[t], augment, lambda P, mu: (P, mu), P, mu)
        # 3. Kalman update with the other observations of epoch t (y = -r = H d + n); H's rows
        # touch pose t and one landmark each: H P from gathered rows of P, and the update as
        # P - Y^T Y with Y = chol(S)^-1 H P (one triangular solve, the innovation as a column)
        u = mask * (1.0 - first)
        V2 = 2 * idx.shape[0]
        Jx, Jl, ro = Jx * u[:, None, None], Jl * u[:, None, None], ro * u[:, None]
        rows = gauss.columns(Point2, jnp.asarray(st.slot_lm)[t])               # (V, 2) rows of P
        HP = (jnp.einsum("vai,in->van", Jx, P[xcol, :]) + jnp.einsum("vab,vbn->van", Jl, P[rows, :])).reshape(V2, nb)
        Sm = HP[:, xcol] @ Jx.reshape(V2, 3).T + jnp.einsum("xvb,vab->xva", HP[:, rows], Jl).reshape(V2, V2)
        innov = -ro.reshape(-1) - (Jx @ mu[xcol] + jnp.einsum("vab,vb->va", Jl, mu[rows])).reshape(-1)
        Lc = _cholesky(0.5 * (Sm + Sm.T) + jnp.eye(V2))
        Y = _solve_lower(Lc, jnp.concatenate([HP, innov[:, None]], 1))
        mu = mu + Y[:, :nb].T @ Y[:, nb]
        P = P - Y[:, :nb].T @ Y[:, :nb]
        return poses, pts, 0.5 * (P + P.T), mu, smoothed

    def relinearize(t, carry):
        """``gn_steps`` Gauss-Newton steps on the problem of the data up to t from the current
        estimates; the last one's elimination restarts the Gaussian."""
        poses, pts, _, mu, _ = carry
        mx, ml = split(mu)
        v = Values(poses.at[t].set(Pose2.retract(poses[t], mx)), Point2.retract(pts, ml))
        p = mask_to_epoch(problem, layout, t)

        def step(v):
            dp, dl, P = _chain_landmark_step(*_chain_landmark_blocks(p, linearize(p, v), st), t, st)
            return lay.flatten(Values(dp, dl)), P

        v = jax.lax.fori_loop(0, gn_steps - 1, lambda _, v: lay.retract(v, step(v)[0]), v)
        delta, P = step(v)
        moved = lay.retract(v, delta)
        d = lay.unflatten(delta)
        mu = jnp.zeros(nb).at[xcol].set(d.poses[t]).at[lcol].set(d.points.reshape(-1))
        # the Gaussian is about v (pose t, L); earlier poses keep their newest estimate
        poses = jnp.where((jnp.arange(K) < t)[:, None], moved.poses, v.poses)
        return poses, v.points, P, mu, moved.poses

    def output(t, carry):
        poses, pts, P, mu, _ = carry
        mx, ml = split(mu)
        lc = jnp.einsum("mamb->mab", P[lcol, lcol].reshape(M, 2, M, 2))
        return Pose2.retract(poses[t], mx), P[xcol, xcol], Point2.retract(pts, ml), lc

    P0 = jnp.zeros((nb, nb)).at[lcol, lcol].set(jnp.eye(2 * M))   # pose 0 known; unseen landmarks: unit
    return incremental, relinearize, output, (init.poses, init.points, P0, jnp.zeros(nb), init.poses)


def sam_every_epoch_trial(layout, trial, linear_solver=None, *, relinearize_every: int = 1,
                          gn_steps: int = 2) -> dict:
    """Per-epoch metrics of :func:`sam_every_epoch` (the entries of the filters' trial
    functions, at every epoch ``1..K-1``), plus ``ate_smoothed`` and RPE of the final
    smoothed trajectory."""
    from .metrics import ate, filtering_errors, rpe
    r = sam_every_epoch(layout, trial, linear_solver, relinearize_every=relinearize_every, gn_steps=gn_steps)
    K = layout.num_epochs
    ep = jnp.arange(1, K)
    valid = jnp.asarray(layout.first_seen)[None, :] <= ep[:, None]
    tr, rr = rpe(trial.truth, r.poses)
    return dict(**filtering_errors(trial.truth[1:], r.pose, r.pose_cov, layout.landmarks, r.landmarks,
                                   r.landmark_cov, valid),
                ate_smoothed=ate(trial.truth[1:], r.poses[1:]), rpe_trans=tr, rpe_rot=rr,
                iterations=jnp.full((), gn_steps), status=jnp.zeros((), jnp.int32),
                relinearized=r.relinearized)


def make_sam_every_epoch_fn(scenario, linear_solver=None, *, relinearize_every: int = 1, gn_steps: int = 2):
    """``key -> metrics`` of :func:`sam_every_epoch_trial` on ``scenario`` (a
    :class:`jaxsam.montecarlo.scenarios.SlamScenario`). ``linear_solver`` must be ``None``
    (see :func:`sam_every_epoch`)."""
    if linear_solver is not None:
        raise ValueError("make_sam_every_epoch_fn: linear_solver must be None (the elimination is built in)")
    layout = scenario.layout
    return lambda key: sam_every_epoch_trial(layout, scenario.simulate(key), None,
                                             relinearize_every=relinearize_every, gn_steps=gn_steps)

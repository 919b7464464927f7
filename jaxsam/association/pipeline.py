"""Association pipeline for two vehicles without identities (paper section III, open problem).

1. :func:`build_submap`: each vehicle alone associates its unlabelled detections to its own
   landmarks (JCBB or nearest neighbour, on the joint covariance of the current pose and the
   landmarks), re-solving its SAM problem every ``window`` steps; landmarks seen fewer than
   ``min_sightings`` times are clutter and dropped.
2. :func:`associate_two_vehicles`: rendezvous candidates are validated (mutual check; PCM
   maximum consistent set of the anchors implied by the mutual pairs, pairwise tests on the
   sub-maps' joint pose covariances; then every candidate gated against the aligned estimate);
   if none survive, the sub-maps stay separate and the result says so (``aligned=False``,
   ``message``, and a warning). Otherwise the joint problem (anchors, landmarks kept
   separate) is solved; Q's landmarks are associated to P's on the joint marginal
   covariances (JCBB), associated landmarks are merged and the joint problem is re-solved.

Problems are built on fixed slot sizes (``max_slots`` landmarks per vehicle, all detection
and candidate slots present with weight 0 when unused), so one compiled solve serves every
window, trial and outlier rate of a scenario.
"""

from __future__ import annotations

import logging
import warnings
from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..geometry import transform_point
from ..horizontal import factors as F
from ..horizontal.csam import NoiseParams, dead_reckoning
from ..horizontal.linear import DenseCholesky, linearize
from ..horizontal.observation import cartesian_observation, observation_covariance
from ..horizontal.problem import Values, make_problem
from ..horizontal.variables import Point2, Pose2
from ..horizontal.solver import LevenbergMarquardt, solve
from ..montecarlo.chi2 import chi2_ppf
from . import rendezvous as rdv
from .consistency import maximum_clique
from .jcbb import jcbb, nearest_neighbour
from .robust import Huber

__all__ = ["SubMap", "AssociationResult", "build_submap", "submap_from_assignment",
           "associate_two_vehicles", "oracle_two_vehicles", "evaluate"]

log = logging.getLogger("jaxsam.association")


class SubMap(NamedTuple):
    """One vehicle's map in its own frame.

    Attributes:
        values: solved :class:`Values` (``T`` poses, ``max_slots`` points; unused slots 0).
        assign: ``(K,)`` landmark slot of each detection slot, -1 unassigned (clutter,
            missed).
        in_use: ``(max_slots,)`` bool.
        pose_covs: ``(T, 3, 3)`` pose marginals.
        pose_cov: ``(T, T, 3, 3)`` joint covariance of all poses (for PCM).
    """

    values: Values
    assign: np.ndarray
    in_use: np.ndarray
    pose_covs: np.ndarray
    pose_cov: np.ndarray


class AssociationResult(NamedTuple):
    """Outcome of :func:`associate_two_vehicles`.

    Attributes:
        aligned: False when every rendezvous was rejected: the sub-maps stay separate.
        message: what happened, in words (also logged; a warning when not aligned).
        accepted: ``(Nc,)`` bool, rendezvous candidates used in the joint problem.
        consistent_pairs: ``(n, 2)`` mutual pairs in PCM's maximum consistent set.
        merge: ``(max_slots,)`` for each Q landmark slot the P slot it was merged into, -1.
        values: joint :class:`Values` (poses ``[P, Q, anchor_P, anchor_Q]``, points ``[P
            slots, Q slots]``, common frame) or ``None`` when not aligned.
        submaps: the two :class:`SubMap`.
        anchor: ``(3,)`` Q's anchor estimate (None if not aligned).
    """

    aligned: bool
    message: str
    accepted: np.ndarray
    consistent_pairs: np.ndarray
    merge: np.ndarray
    values: object
    submaps: tuple
    anchor: object


_LM = LevenbergMarquardt(max_iters=60)


@eqx.filter_jit
def _cov_block(problem, values, cols):
    ls = DenseCholesky()
    system = ls.build(problem, linearize(problem, values))
    return ls.covariance_columns(problem, system, cols)[cols]


def _pose_cols(problem, ids):
    return problem.layout.columns(Pose2, np.asarray(ids, int), np).reshape(-1)


def _point_cols(problem, ids):
    return problem.layout.columns(Point2, np.asarray(ids, int), np).reshape(-1)


def _np(x):
    return np.asarray(x)


# --- one vehicle ------------------------------------------------------------------------

class _Vehicle(NamedTuple):
    pose: np.ndarray
    rng: np.ndarray
    bearing: np.ndarray
    valid: np.ndarray
    z: np.ndarray
    R: np.ndarray


def _vehicle_data(data, v, noise):
    pose = _np(data.det_pose[v]).astype(int)
    r, b = _np(data.det_range[v]), _np(data.det_bearing[v])
    z = _np(cartesian_observation(jnp.asarray(r), jnp.asarray(b)))
    R = _np(observation_covariance(jnp.asarray(r), jnp.asarray(b), noise.sigma_r, noise.sigma_beta))
    return _Vehicle(pose, r, b, _np(data.det_valid[v]).astype(bool), z, R)


def _submap_problem(cfg, data, v, vd, noise, assign, in_use, robust):
    T = cfg.base.num_steps
    motion = F.motion_factors(np.arange(T - 1), np.arange(1, T), data.base.controls[v], cfg.base.dt,
                              noise.motion)
    w = (assign >= 0).astype(np.float64)
    g = F.range_bearing_factors(vd.pose, np.maximum(assign, 0), vd.rng, vd.bearing, noise.sigma_r,
                                noise.sigma_beta, weight=w, robust=robust)
    return make_problem(T, in_use.size, [motion, g], fixed_poses=[0], fixed_points=~in_use)


def _solve_submap(cfg, data, v, vd, noise, assign, in_use, values, robust):
    p = _submap_problem(cfg, data, v, vd, noise, assign, in_use, robust)
    s = solve(p, values, _LM)
    return p, s.values


def submap_from_assignment(cfg, data, v, assign, max_slots=48, robust=Huber(2.0), noise=None) -> SubMap:
    """Solve vehicle ``v``'s sub-map for a given detection-to-slot assignment (e.g. the truth)."""
    noise = NoiseParams.from_scenario(cfg.base) if noise is None else noise
    vd = _vehicle_data(data, v, noise)
    assign = np.asarray(assign, int)
    in_use = np.zeros(max_slots, bool)
    in_use[assign[assign >= 0]] = True
    poses0 = dead_reckoning(data.base.controls[v], cfg.base.dt)
    pts = np.zeros((max_slots, 2))
    for k in np.nonzero(assign >= 0)[0][::-1]:  # first sighting initialises
        pts[assign[k]] = _np(transform_point(poses0[vd.pose[k]], jnp.asarray(vd.z[k])))
    p, vals = _solve_submap(cfg, data, v, vd, noise, assign, in_use, Values(poses0, jnp.asarray(pts)), robust)
    T = cfg.base.num_steps
    return _finish(p, vals, assign, in_use, T)


def _finish(p, vals, assign, in_use, T):
    C = _np(_cov_block(p, vals, jnp.asarray(_pose_cols(p, np.arange(T)))))
    full = C.reshape(T, 3, T, 3).transpose(0, 2, 1, 3)
    covs = full[np.arange(T), np.arange(T)]
    return SubMap(vals, assign, in_use, covs, full)


def _point_jac(x, z):
    c, s = np.cos(x[2]), np.sin(x[2])
    Rz = np.array([[c, -s], [s, c]])
    dpsi = np.array([-s * z[0] - c * z[1], c * z[0] - s * z[1]])
    Jp = np.zeros((2, 3))
    Jp[:, :2] = np.eye(2)
    Jp[:, 2] = dpsi
    return Rz @ z + x[:2], Jp, Rz


def build_submap(cfg, data, v: int, *, method: str = "jcbb", window: int = 5, prob: float = 0.999,
                 min_sightings: int = 3, max_slots: int = 48, robust=Huber(2.0), noise=None,
                 merge_duplicates: bool = True) -> SubMap:
    """Vehicle ``v``'s sub-map from unlabelled detections (sequential association).

    Every ``window`` steps the SAM problem of the data so far is solved; the joint covariance
    of the window's poses and of the landmarks (``H^-1`` columns) gives, for the detections
    of one pose, the joint Gaussian of their map positions and the landmarks, on which
    ``method`` ("jcbb" or "nn") pairs them; unpaired detections start new landmarks. At the
    end, near-duplicate landmarks (a revisit that failed the gate) are merged on the solved
    sub-map's marginals (:func:`duplicate_pairs`) and the sub-map re-solved.

    Raises:
        ValueError: unknown method. RuntimeError: more than ``max_slots`` landmarks needed.
    """
    if method not in ("jcbb", "nn"):
        raise ValueError(f"build_submap: method must be 'jcbb' or 'nn', got {method!r}")
    noise = NoiseParams.from_scenario(cfg.base) if noise is None else noise
    T = cfg.base.num_steps
    vd = _vehicle_data(data, v, noise)
    K = vd.pose.size
    assign = -np.ones(K, int)
    in_use = np.zeros(max_slots, bool)
    count = np.zeros(max_slots, int)
    last = np.zeros(max_slots, int)
    at = [np.nonzero(vd.valid & (vd.pose == t))[0] for t in range(T)]
    values = Values(dead_reckoning(data.base.controls[v], cfg.base.dt), jnp.zeros((max_slots, 2)))
    assoc = jcbb if method == "jcbb" else nearest_neighbour
    for t0 in range(0, T, window):
        p, values = _solve_submap(cfg, data, v, vd, noise, assign, in_use, values, robust)
        win = np.minimum(np.arange(t0, t0 + window), T - 1)
        cols = np.concatenate([_pose_cols(p, win), _point_cols(p, np.arange(max_slots))])
        C = _np(_cov_block(p, values, jnp.asarray(cols))).copy()
        poses = _np(values.poses)
        pts = _np(values.points).copy()
        for wi, t in enumerate(range(t0, min(t0 + window, T))):
            dets = at[t]
            if dets.size == 0:
                continue
            x = poses[t]
            tc = np.arange(3 * wi, 3 * wi + 3)
            Stt = C[np.ix_(tc, tc)]
            xs, Jps, Pzs = [], [], []
            for k in dets:
                xi, Jp, Rz = _point_jac(x, vd.z[k])
                xs.append(xi)
                Jps.append(Jp)
                Pzs.append(Rz @ vd.R[k] @ Rz.T)
            xs = np.array(xs)
            Jp = np.concatenate(Jps)  # (2n, 3)
            n = dets.size
            act = np.nonzero(in_use)[0]
            pairing = -np.ones(n, int)
            if act.size:
                Pxx = Jp @ Stt @ Jp.T
                for i in range(n):
                    Pxx[2 * i:2 * i + 2, 2 * i:2 * i + 2] += Pzs[i]
                lc = (3 * window + 2 * act[:, None] + np.arange(2)[None]).reshape(-1)
                Pxy = Jp @ C[np.ix_(tc, lc)]
                Pj = np.block([[Pxx, Pxy], [Pxy.T, C[np.ix_(lc, lc)]]])
                a = assoc(xs, pts[act], Pj, prob)
                pairing = np.where(a.pairing >= 0, act[np.maximum(a.pairing, 0)], -1)
            for i, k in enumerate(dets):
                s = pairing[i]
                if s < 0:
                    free = np.nonzero(~in_use)[0]
                    if free.size == 0:  # recycle stale single-sighting landmarks
                        stale = np.nonzero(in_use & (count <= 1) & (last < t - 2 * window))[0]
                        for q in stale:
                            assign[assign == q] = -1
                            in_use[q] = False
                            count[q] = 0
                        free = np.nonzero(~in_use)[0]
                        if free.size == 0:
                            raise RuntimeError(f"build_submap: vehicle {v} needs more than {max_slots} "
                                               "landmark slots; raise max_slots")
                    s = free[0]
                    in_use[s] = True
                    pts[s] = xs[i]
                    # EKF-style augmentation of the covariance with the new landmark
                    sc_ = 3 * window + 2 * s + np.arange(2)
                    row = Jps[i] @ C[tc, :]
                    C[sc_, :] = row
                    C[:, sc_] = row.T
                    C[np.ix_(sc_, sc_)] = Jps[i] @ Stt @ Jps[i].T + Pzs[i]
                assign[k] = s
                count[s] += 1
                last[s] = t
        values = Values(values.poses, jnp.asarray(pts))
    # clutter: landmarks seen too few times
    for s in np.nonzero(in_use & (count < min_sightings))[0]:
        assign[assign == s] = -1
        in_use[s] = False
    p, values = _solve_submap(cfg, data, v, vd, noise, assign, in_use, values, robust)
    if merge_duplicates:
        for _ in range(3):
            pc = _point_cols(p, np.arange(max_slots))
            Cl = _np(_cov_block(p, values, jnp.asarray(pc)))
            pairs = duplicate_pairs(_np(values.points), Cl, in_use, _coseen(assign, vd.pose, vd.valid, max_slots),
                                    prob)
            if not pairs:
                break
            for i, j in pairs:
                assign[assign == j] = i
                in_use[j] = False
            p, values = _solve_submap(cfg, data, v, vd, noise, assign, in_use, values, robust)
    return _finish(p, values, assign, in_use, T)


def _coseen(assign, pose, valid, n):
    """``(n, n)`` bool: slots observed from one same pose (so they are distinct landmarks)."""
    M = np.zeros((n, int(pose.max()) + 1 if pose.size else 1), bool)
    ok = (assign >= 0) & valid
    M[assign[ok], pose[ok]] = True
    return (M.astype(int) @ M.T.astype(int)) > 0


def duplicate_pairs(points, cov, in_use, coseen, prob: float = 0.999):
    """Near-duplicate landmarks of one map, greedily by Mahalanobis distance (host-side).

    ``points`` ``(n, 2)``, ``cov`` ``(2n, 2n)`` their joint covariance; two landmarks are a
    duplicate pair when ``l_i - l_j`` is within the ``chi2_2(prob)`` gate of its covariance
    ``S_ii + S_jj - S_ij - S_ji`` and they were never seen in one scan (``coseen``); each
    landmark takes part in at most one pair per call. Returns ``[(keep, drop), ...]``.
    """
    ids = np.nonzero(in_use)[0]
    gate = chi2_ppf(prob, 2)
    cand = []
    for a_, i in enumerate(ids):
        for j in ids[a_ + 1:]:
            if coseen[i, j]:
                continue
            d = points[i] - points[j]
            bi, bj = slice(2 * i, 2 * i + 2), slice(2 * j, 2 * j + 2)
            S = cov[bi, bi] + cov[bj, bj] - cov[bi, bj] - cov[bj, bi]
            try:
                d2 = float(d @ np.linalg.solve(S, d))
            except np.linalg.LinAlgError:
                continue
            if d2 <= gate:
                cand.append((d2, int(i), int(j)))
    used, out = set(), []
    for _, i, j in sorted(cand):
        if i not in used and j not in used:
            out.append((i, j))
            used |= {i, j}
    return out


# --- two vehicles ------------------------------------------------------------------------

def _joint_problem(cfg, data, subs, merge, accepted, noise, robust_points, robust_rdv, nc_max):
    T = cfg.base.num_steps
    Ms = subs[0].in_use.size
    aP, aQ = 2 * T, 2 * T + 1
    vP, vQ = _vehicle_data(data, 0, noise), _vehicle_data(data, 1, noise)
    aPs, aQs = subs[0].assign, subs[1].assign
    qpt = np.where(aQs >= 0, np.where(merge[np.maximum(aQs, 0)] >= 0, merge[np.maximum(aQs, 0)],
                                      Ms + np.maximum(aQs, 0)), 0)
    ctrl = jnp.concatenate([data.base.controls[0], data.base.controls[1]])
    groups = [
        F.motion_factors(np.concatenate([np.arange(T - 1), T + np.arange(T - 1)]),
                         np.concatenate([np.arange(1, T), T + np.arange(1, T)]), ctrl, cfg.base.dt, noise.motion),
        F.range_bearing_factors(vP.pose, np.maximum(aPs, 0), vP.rng, vP.bearing, noise.sigma_r, noise.sigma_beta,
                                weight=(aPs >= 0).astype(float), robust=robust_points),
        F.anchored_range_bearing_factors(T + vQ.pose, np.full(vQ.pose.size, aQ), qpt, vQ.rng, vQ.bearing,
                                         noise.sigma_r, noise.sigma_beta, weight=(aQs >= 0).astype(float),
                                         robust=robust_points),
    ]
    o = _np(data.cand_vehicle).astype(int)
    t = np.clip(_np(data.cand_time).astype(int), 0, T - 1)
    nc = o.size
    if nc > nc_max:
        raise ValueError(f"associate_two_vehicles: {nc} rendezvous candidates exceed nc_max={nc_max}")
    pad = nc_max - nc
    o = np.concatenate([o, np.zeros(pad, int)])
    t = np.concatenate([t, np.zeros(pad, int)])
    r = np.concatenate([_np(data.cand_range), np.ones(pad)])
    b = np.concatenate([_np(data.cand_bearing), np.zeros(pad)])
    w = np.concatenate([np.asarray(accepted, float), np.zeros(pad)])
    groups.append(F.rendezvous_factors(o * T + t, 2 * T + o, (1 - o) * T + t, 2 * T + 1 - o, r, b,
                                       noise.sigma_r, noise.sigma_beta, weight=w, robust=robust_rdv))
    usedP = subs[0].in_use
    usedQ = subs[1].in_use & (merge < 0)
    fixed_pts = ~np.concatenate([usedP, usedQ])
    return make_problem(2 * T + 2, 2 * Ms, groups, fixed_poses=[0, T, aP], fixed_points=fixed_pts)


def _joint_init(subs, anchor):
    poses = jnp.concatenate([subs[0].values.poses, subs[1].values.poses, jnp.zeros((1, 3)), anchor[None]])
    qpts = transform_point(anchor[None], subs[1].values.points)
    return Values(poses, jnp.concatenate([subs[0].values.points, qpts]))


def _candidate_cov_and_gate(cfg, data, problem, values, noise, prob):
    """Gate every candidate against the aligned estimate: (d2 (Nc,), pass (Nc,))."""
    T = cfg.base.num_steps
    o = _np(data.cand_vehicle).astype(int)
    t = np.clip(_np(data.cand_time).astype(int), 0, T - 1)
    ids = np.stack([o * T + t, 2 * T + o, (1 - o) * T + t, 2 * T + 1 - o], 1)  # (Nc, 4)
    # all pose columns: a static shape, one compile
    C = _np(_cov_block(problem, values, jnp.asarray(_pose_cols(problem, np.arange(2 * T + 2)))))
    blk = np.stack([C[np.ix_(_pose_cols(problem, i4), _pose_cols(problem, i4))] for i4 in ids])
    x4 = _np(values.poses)[ids]
    d2 = _np(rdv.rendezvous_innovations(x4, blk, _np(data.cand_range), _np(data.cand_bearing),
                                        noise.sigma_r, noise.sigma_beta))
    return d2, (d2 <= chi2_ppf(prob, 2)) & _np(data.cand_valid).astype(bool)


def _cross_associate(cfg, problem, values, subs, method, prob):
    T = cfg.base.num_steps
    Ms = subs[0].in_use.size
    P_ids = np.nonzero(subs[0].in_use)[0]
    Q_ids = np.nonzero(subs[1].in_use)[0]
    merge = -np.ones(Ms, int)
    if P_ids.size == 0 or Q_ids.size == 0:
        return merge
    allc = _point_cols(problem, np.arange(2 * Ms))
    C = _np(_cov_block(problem, values, jnp.asarray(allc)))
    order = np.concatenate([Ms + Q_ids, P_ids])
    sel = (2 * order[:, None] + np.arange(2)[None]).reshape(-1)
    Pj = C[np.ix_(sel, sel)]
    pts = _np(values.points)
    assoc = jcbb if method == "jcbb" else nearest_neighbour
    a = assoc(pts[Ms + Q_ids], pts[P_ids], Pj, prob)
    for i, j in enumerate(a.pairing):
        if j >= 0:
            merge[Q_ids[i]] = P_ids[j]
    return merge


def associate_two_vehicles(cfg, data, subs=None, *, method: str = "jcbb", prob: float = 0.99,
                           pcm_prob: float = 0.99, gate_prob: float = 0.99, min_consistent: int = 2, nc_max: int = 64,
                           robust_points=Huber(2.0), robust_rdv=Huber(2.0), noise=None,
                           submap_kw=None) -> AssociationResult:
    """Validate rendezvous, align, associate and merge landmarks, re-solve (module docstring).

    Args:
        cfg: :class:`~jaxsam.simulation.association.AssociationScenario`.
        data: :class:`~jaxsam.simulation.association.AssociationData`.
        subs: the two :class:`SubMap` (built with :func:`build_submap` if None).
        prob: JCBB gate probability (landmarks); pcm_prob: PCM pairwise gate; gate_prob: the
            final gate of every candidate against the aligned estimate.
        min_consistent: fewest mutual pairs in the consistent set to trust the alignment.
    """
    noise = NoiseParams.from_scenario(cfg.base) if noise is None else noise
    if subs is None:
        subs = tuple(build_submap(cfg, data, v, method=method, noise=noise, **(submap_kw or {})) for v in range(2))
    Ms = subs[0].in_use.size
    Nc = int(np.size(data.cand_vehicle))
    no_merge = -np.ones(Ms, int)
    pairs = rdv.mutual_pairs(data.cand_vehicle, data.cand_time, data.cand_range, data.cand_valid, noise.sigma_r)
    T = cfg.base.num_steps

    def separate(msg):
        msg = "rendezvous all rejected, sub-maps stay separate: " + msg
        log.warning(msg)
        warnings.warn(f"jaxsam.association: {msg}", stacklevel=3)
        return AssociationResult(False, msg, np.zeros(Nc, bool), pairs[:0], no_merge, None, tuple(subs), None)

    if pairs.shape[0] < min_consistent:
        return separate(f"{pairs.shape[0]} mutual pair(s) passed the mutual check, {min_consistent} needed")
    tp = np.clip(_np(data.cand_time)[pairs[:, 0]].astype(int), 0, T - 1)
    anchors, acovs = rdv.pair_anchors(
        _np(subs[0].values.poses)[tp], subs[0].pose_covs[tp], _np(subs[1].values.poses)[tp], subs[1].pose_covs[tp],
        _np(data.cand_range)[pairs[:, 0]], _np(data.cand_bearing)[pairs[:, 0]],
        _np(data.cand_range)[pairs[:, 1]], _np(data.cand_bearing)[pairs[:, 1]], noise.sigma_r, noise.sigma_beta)
    ip, iq = pairs[:, 0], pairs[:, 1]
    Cpcm, _ = rdv.pairwise_rendezvous_consistency(
        _np(subs[0].values.poses)[tp], subs[0].pose_cov[np.ix_(tp, tp)], _np(subs[1].values.poses)[tp],
        subs[1].pose_cov[np.ix_(tp, tp)], _np(data.cand_range)[ip], _np(data.cand_bearing)[ip],
        _np(data.cand_range)[iq], _np(data.cand_bearing)[iq], noise.sigma_r, noise.sigma_beta, pcm_prob)
    members = maximum_clique(Cpcm)
    if members.size < min_consistent:
        return separate(f"largest pairwise-consistent set has {members.size} of {pairs.shape[0]} mutual pairs, "
                        f"{min_consistent} needed")
    cons = pairs[members]
    # information-weighted mean anchor of the consistent set, as the starting alignment
    A = _np(anchors)[members]
    anchor0 = jnp.asarray(A[0])
    acc = np.zeros(Nc, bool)
    acc[cons.reshape(-1)] = True
    prob1 = _joint_problem(cfg, data, subs, no_merge, acc, noise, robust_points, robust_rdv, nc_max)
    v1 = solve(prob1, _joint_init(subs, anchor0), _LM).values
    _, gate = _candidate_cov_and_gate(cfg, data, prob1, v1, noise, gate_prob)
    # PCM's verdict stands: halves of rejected mutual pairs are not re-admitted by the gate;
    # candidates never paired (the partner sighting missed) may be
    rejected = np.zeros(Nc, bool)
    rejected[np.delete(pairs, members, axis=0).reshape(-1)] = True
    rejected[cons.reshape(-1)] = False
    accepted = gate & ~rejected
    if accepted.sum() < 2:
        return separate("no candidate passed the gate against the aligned estimate")
    prob2 = _joint_problem(cfg, data, subs, no_merge, accepted, noise, robust_points, robust_rdv, nc_max)
    v2 = solve(prob2, v1, _LM).values
    merge = _cross_associate(cfg, prob2, v2, subs, method, prob)
    prob3 = _joint_problem(cfg, data, subs, merge, accepted, noise, robust_points, robust_rdv, nc_max)
    v3 = solve(prob3, v2, _LM).values
    msg = (f"aligned with {int(accepted.sum())} of {int(np.sum(_np(data.cand_valid)))} rendezvous candidates "
           f"({members.size} of {pairs.shape[0]} mutual pairs consistent); merged {int((merge >= 0).sum())} "
           f"landmarks of Q into P's")
    log.info(msg)
    return AssociationResult(True, msg, accepted, cons, merge, v3, tuple(subs), v3.poses[2 * T + 1])


def oracle_two_vehicles(cfg, data, max_slots: int = 48, nc_max: int = 64, robust=Huber(2.0), noise=None):
    """The same pipeline's joint map with the true association (ids, true rendezvous only)."""
    noise = NoiseParams.from_scenario(cfg.base) if noise is None else noise
    T = cfg.base.num_steps
    subs, maps = [], []
    for v in range(2):
        tr = _np(data.det_truth[v])
        ok = _np(data.det_valid[v]).astype(bool) & (tr >= 0)
        ids = np.unique(tr[ok])
        assign = np.where(ok, np.searchsorted(ids, tr), -1)
        subs.append(submap_from_assignment(cfg, data, v, assign, max_slots, robust, noise))
        maps.append(ids)
    merge = -np.ones(max_slots, int)
    for qi, lid in enumerate(maps[1]):
        hit = np.nonzero(maps[0] == lid)[0]
        if hit.size:
            merge[qi] = hit[0]
    acc = _np(data.cand_valid).astype(bool) & _np(data.cand_true).astype(bool)
    pairs = rdv.mutual_pairs(data.cand_vehicle, data.cand_time, data.cand_range, acc, 1e6)
    if len(pairs) == 0:
        raise ValueError("oracle_two_vehicles: the simulated run has no true mutual rendezvous "
                         "(too few steps for the vehicles to meet; jaxsam association --steps)")
    i, j = pairs[0]
    tt = int(_np(data.cand_time)[i])
    from ..horizontal.csam import anchor_from_rendezvous
    a0 = anchor_from_rendezvous(subs[0].values.poses[tt], subs[1].values.poses[tt],
                                cartesian_observation(data.cand_range[i], data.cand_bearing[i]),
                                cartesian_observation(data.cand_range[j], data.cand_bearing[j]))
    p = _joint_problem(cfg, data, subs, merge, acc, noise, robust, robust, nc_max)
    v = solve(p, _joint_init(subs, a0), _LM).values
    return AssociationResult(True, "oracle", acc, pairs, merge, v, tuple(subs), v.poses[2 * T + 1])


# --- evaluation ---------------------------------------------------------------------------

def _labels(res):
    """Final map label of every detection slot of P and Q (-1 none)."""
    Ms = res.submaps[0].in_use.size
    aP, aQ = res.submaps[0].assign, res.submaps[1].assign
    lq = np.where(aQ >= 0, np.where(res.merge[np.maximum(aQ, 0)] >= 0, res.merge[np.maximum(aQ, 0)],
                                    Ms + np.maximum(aQ, 0)), -1)
    return aP, lq


def _pair_counts(est, tru):
    """Pairwise same-cluster counts: (both, est only, true only); -1 labels are singletons."""
    n = est.size
    e = np.where(est >= 0, est, -1 - np.arange(n) - 10 ** 6)
    t = np.where(tru >= 0, tru, -1 - np.arange(n) - 10 ** 6)
    def pairs(lbl):
        _, c = np.unique(lbl, return_counts=True)
        return int(np.sum(c * (c - 1) // 2))
    joint = pairs(e.astype(np.int64) * 10 ** 7 + (t.astype(np.int64) + 5 * 10 ** 6))
    return joint, pairs(e) - joint, pairs(t) - joint


def _f1(tp, fp, fn):
    p = tp / (tp + fp) if tp + fp else 1.0
    r = tp / (tp + fn) if tp + fn else 1.0
    return 2 * p * r / (p + r) if p + r else 0.0


def evaluate(res, data, layout) -> dict:
    """Rendezvous precision/recall, landmark association F1 (pairwise over detections, both
    vehicles), cross-map merge F1 and the joint map RMSE (m) against the true landmarks."""
    ct = _np(data.cand_true).astype(bool) & _np(data.cand_valid).astype(bool)
    vP, vQ = (_np(data.det_valid[v]).astype(bool) for v in range(2))
    tP, tQ = _np(data.det_truth[0]), _np(data.det_truth[1])
    acc = np.asarray(res.accepted, bool)
    tp = int(np.sum(acc & ct))
    prec = tp / acc.sum() if acc.sum() else (1.0 if ct.sum() == 0 else 0.0)
    rec = tp / ct.sum() if ct.sum() else 1.0
    out = dict(rendezvous_precision=float(prec), rendezvous_recall=float(rec), aligned=bool(res.aligned))
    Ms = res.submaps[0].in_use.size
    aP, aQ = res.submaps[0].assign, res.submaps[1].assign
    e_w = np.concatenate([np.where(vP, aP, -1), np.where(vQ & (aQ >= 0), Ms + aQ, -1)])
    t_w = np.concatenate([np.where(vP, tP, -1), np.where(vQ & (tQ >= 0), 100000 + tQ, -1)])
    out["within_vehicle_f1"] = float(_f1(*_pair_counts(e_w, t_w)))
    if not res.aligned:
        out.update(landmark_association_f1=float("nan"), cross_map_f1=float("nan"), joint_map_rmse=float("nan"),
                   num_map_landmarks=0, num_false_landmarks=0)
        return out
    lp, lq = _labels(res)
    est = np.concatenate([np.where(vP, lp, -1), np.where(vQ, lq, -1)])
    tru = np.concatenate([np.where(vP, tP, -1), np.where(vQ, tQ, -1)])
    out["landmark_association_f1"] = float(_f1(*_pair_counts(est, tru)))
    # map landmarks: majority truth of their detections
    pts = _np(res.values.points)
    L = _np(layout.base.landmarks)
    errs, false, maj = [], 0, {}
    for lbl in np.unique(est[est >= 0]):
        tl = tru[est == lbl]
        vals, cnt = np.unique(tl, return_counts=True)
        m = vals[np.argmax(cnt)]
        maj[lbl] = m
        if m < 0:
            false += 1
        else:
            errs.append(np.linalg.norm(pts[lbl] - L[m]))
    out["joint_map_rmse"] = float(np.sqrt(np.mean(np.square(errs)))) if errs else float("nan")
    out["num_map_landmarks"] = int(len(maj))
    out["num_false_landmarks"] = int(false)
    # cross-map merges: Q landmark -> P landmark, against the majority truths
    Ms = res.submaps[0].in_use.size
    def majority(v, lblset):
        a = res.submaps[v].assign
        valid = (vP, vQ)[v]
        t = (tP, tQ)[v]
        mm = {}
        for s in np.nonzero(lblset)[0]:
            tl = t[(a == s) & valid]
            if tl.size:
                vals, cnt = np.unique(tl, return_counts=True)
                mm[s] = vals[np.argmax(cnt)]
        return mm
    mP = majority(0, res.submaps[0].in_use)
    mQ = majority(1, res.submaps[1].in_use)
    true_pairs = {(q, p) for q, tq in mQ.items() for p, tp_ in mP.items() if tq >= 0 and tq == tp_}
    est_pairs = {(q, int(res.merge[q])) for q in range(Ms) if res.merge[q] >= 0}
    ctp = len(true_pairs & est_pairs)
    out["cross_map_f1"] = float(_f1(ctp, len(est_pairs) - ctp, len(true_pairs) - ctp))
    return out

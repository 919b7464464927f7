"""MR.CLAM team pipeline: keyframes, time offsets, noise from ground truth, gated solves, ATE.

The library side of ``jaxsam mrclam`` (:mod:`jaxsam.experiments.mrclam` is the driver and
describes the pipeline step by step), beside the loader :func:`load_mrclam`:

- :func:`odometry_track`, :func:`track_pose`, :func:`groundtruth_at`: the commanded
  ``(v, omega)`` integrated with eq. 4 (:func:`jaxsam.horizontal.motion.body_increment`),
  poses at any time, Vicon ground truth interpolated;
- :func:`prepare`: keyframes on a common clock and time-compensated measurements
  (a guard refuses more than ``max_keyframes``);
- :func:`rendezvous_rows`, :func:`team_measurements`: the rows of
  :class:`jaxsam.horizontal.team.TeamMeasurements`;
- :func:`estimate_noise`: per-robot :class:`NoiseParams` from a training portion's ground truth;
- :func:`solve_gated`: solve, mask chi2 outliers, solve again;
- :func:`ate_aligned`: RMS position error after the least-squares SE(2) alignment (not
  :func:`jaxsam.montecarlo.metrics.ate`, which is unaligned), :func:`landmark_rmse`.

Preprocessing runs outside jit; SE(2) algebra is :mod:`jaxsam.geometry` (evaluated eagerly
on NumPy inputs, results back as NumPy).
"""

from __future__ import annotations

import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import between as _between_j, compose, transform_point as _transform_j, wrap_angle
from ..horizontal.csam import NoiseParams
from ..log import get_logger
from ..horizontal.motion import body_increment
from ..horizontal.problem import check_values
from ..horizontal.solver import solve as _solve
from ..horizontal.team import (TeamMeasurements, equivalent_control as _equivalent_control_j,
                               measurement_chi2, pad_problem, team_problem, umeyama_se2)
from ._mrclam_ekf import ekf_pad, ekf_slam, ekf_slam_montecarlo, mc_ekf_pad  # noqa: F401
from ._mrclam_loader import (MrclamDataset, MrclamError, MrclamRobot,  # noqa: F401
                             default_data_root, load_mrclam, read_table)

__all__ = ["MrclamDataset", "MrclamRobot", "MrclamError", "load_mrclam", "read_table",
           "default_data_root", "odometry_track", "track_pose", "groundtruth_at", "Prepared",
           "prepare", "rendezvous_rows", "team_measurements", "estimate_noise", "scaled_noise",
           "ate_aligned", "landmark_rmse", "lm_solver", "solve_timed", "solve_gated",
           "local_poses", "world_poses", "points_of", "ekf_slam", "ekf_slam_montecarlo",
           "ekf_pad", "mc_ekf_pad", "noise_from_residuals", "linked_robots", "GATE_PROB",
           "MAX_KEYFRAMES", "ESTIMATORS", "Estimates", "run_estimators"]

#: Outlier gate of :func:`solve_gated` and the gated EKF: the chi2(2) quantile at this probability.
GATE_PROB = 0.999
_logger = get_logger("mrclam")
MAX_KEYFRAMES = 200_000  # prepare() refuses more keyframes than this (all robots together)


def log(msg: str) -> None:
    """A progress line of the pipeline on the ``jaxsam`` logger (stderr through the command
    line), stamped with the wall-clock time."""
    _logger.info(f"mrclam {time.strftime('%H:%M:%S')}: {msg}")


_SOLVE_NO_ADJOINT = eqx.filter_jit(lambda p, v, s: _solve(p, v, s, adjoint=None))

_CHUNK = 4096   # rows per compiled call of the SE(2) helpers below (one compile per function)
_JIT: dict = {}


def _np(f, cores, *args):
    """``f`` (a :mod:`jaxsam.geometry` / :mod:`jaxsam.horizontal.motion` function) on NumPy
    arrays, its result as NumPy.

    ``cores``: the number of trailing core dimensions of each argument; the leading ones
    broadcast and are flattened into rows, evaluated in padded chunks of ``_CHUNK`` rows by
    one jit-compiled ``f`` (eager JAX would compile every primitive for every new length).
    """
    args = [np.asarray(a, dtype=np.float64) for a in args]
    lead = np.broadcast_shapes(*[a.shape[:a.ndim - c] for a, c in zip(args, cores)])
    flat = [np.broadcast_to(a, lead + a.shape[a.ndim - c:]).reshape((-1,) + a.shape[a.ndim - c:])
            for a, c in zip(args, cores)]
    n = flat[0].shape[0]
    fn = _JIT.setdefault(f, jax.jit(f))
    out = []
    for s in range(0, max(n, 1), _CHUNK):
        part = [x[s:s + _CHUNK] for x in flat]
        m = part[0].shape[0]
        part = [np.concatenate([x, np.ones((_CHUNK - m,) + x.shape[1:])]) for x in part]
        out.append(np.asarray(fn(*part))[:m])
    res = np.concatenate(out)
    return res.reshape(lead + res.shape[1:])


def _between(a, b):
    return _np(_between_j, (1, 1), a, b)


def _transform(pose, p):
    return _np(_transform_j, (1, 1), pose, p)


def _increment(v, w, dt):
    """Eq. 4 with ``vlat = 0`` (:func:`jaxsam.horizontal.motion.body_increment`)."""
    v = np.asarray(v, float)
    return _np(body_increment, (1, 0), np.stack([v, np.zeros_like(v), np.asarray(w, float)], -1), dt)


def _equivalent_control(U, dt):
    return _np(_equivalent_control_j, (1, 0), U, dt)


def _wrap(a):
    return _np(wrap_angle, (0,), a)


def odometry_track(odo: np.ndarray):
    """Integrate commanded ``[t, v, omega]`` rows (eq. 4, vlat 0): ``(t, u (K,3), X (K,3))``.

    Each command is held until the next row; headings add exactly (``omega dt``), so the
    track is two cumulative sums (unwrapped heading in ``X[:, 2]``).
    """
    t = odo[:, 0]
    u = np.stack([odo[:, 1], np.zeros(len(odo)), odo[:, 2]], 1)
    U = _increment(u[:-1, 0], u[:-1, 2], np.diff(t))
    psi = np.concatenate([[0.0], np.cumsum(U[:, 2])])
    c, s = np.cos(psi[:-1]), np.sin(psi[:-1])
    xy = np.concatenate([np.zeros((1, 2)), np.cumsum(np.stack([c * U[:, 0] - s * U[:, 1],
                                                               s * U[:, 0] + c * U[:, 1]], 1), 0)])
    return t, u, np.concatenate([xy, psi[:, None]], 1)


def track_pose(track, tq):
    """Odometry-track pose at times ``tq`` (holding each command until the next row)."""
    t, u, X = track
    tq = np.asarray(tq, float)
    i = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, len(t) - 1)
    U = _increment(u[i, 0], u[i, 2], tq - t[i])
    xy = _transform(X[i], U)
    return np.concatenate([xy, (X[i, 2] + U[:, 2])[:, None]], 1)


def groundtruth_at(gt: np.ndarray | None, tq):
    """Ground-truth poses at ``tq`` by linear interpolation (heading unwrapped); NaN outside."""
    tq = np.asarray(tq, float)
    if gt is None:
        return np.full(tq.shape + (3,), np.nan)
    th = np.unwrap(gt[:, 3])
    out = np.stack([np.interp(tq, gt[:, 0], gt[:, 1]), np.interp(tq, gt[:, 0], gt[:, 2]),
                    _wrap(np.interp(tq, gt[:, 0], th))], -1)
    out[(tq < gt[0, 0]) | (tq > gt[-1, 0])] = np.nan
    return out


# --------------------------------------------------------------------------- preparation

class Prepared(dict):
    """Keyframe data of a data set (a dict: keys documented in :func:`prepare`)."""


def prepare(ds: MrclamDataset, rate: float, t_max: float | None = None,
            max_keyframes: int = MAX_KEYFRAMES) -> Prepared:
    """Keyframes, odometry tracks and time-compensated measurements of every robot.

    Returns a :class:`Prepared` with ``robots`` (subjects), ``kf_t`` (per robot keyframe
    times, s), ``kf_local`` (keyframes in the robot's own frame from odometry), ``controls``,
    ``dt``, ``tracks``, landmark rows ``lm_*`` (with ``lm_time``), raw rendezvous rows
    ``rdv_*`` (with ``rdv_za`` the observer-compensated point and ``rdv_db`` the observed
    robot's own motion since its keyframe), and counts of dropped rows.

    Raises:
        ValueError: ``rate`` not > 0, a robot with fewer than 2 keyframes in the window, or
            more than ``max_keyframes`` keyframes in all (lower ``--rate`` or set ``--t-max``).
    """
    if not rate > 0:
        raise ValueError(f"mrclam: --rate must be > 0, got {rate}")
    total = 0
    for r in ds.robots:
        end = r.odometry[-1, 0] if t_max is None else min(r.odometry[-1, 0], t_max)
        total += max(0, int(np.floor(end * rate) - np.ceil(r.odometry[0, 0] * rate)) + 1)
    if total > max_keyframes:
        raise ValueError(f"mrclam: {total} keyframes at --rate {rate} Hz (the robots' odometry "
                         f"spans {max(r.odometry[-1, 0] for r in ds.robots):.6g} s), more than "
                         f"{max_keyframes}: lower --rate or set --t-max")
    subj = list(ds.robot_subjects)
    index = {s: i for i, s in enumerate(subj)}
    lm_index = {int(s): i for i, s in enumerate(ds.landmark_subjects)}
    period = 1.0 / rate
    P = Prepared(robots=subj, rate=rate, period=period, tracks=[], kf_t=[], kf_local=[],
                 controls=[], dt=[], dropped_outside=0)
    for r in ds.robots:
        start = r.odometry[0, 0]
        end = r.odometry[-1, 0]
        if len(r.measurements):
            end = min(end, r.measurements[-1, 0] + 0.5 * period)
        if t_max is not None:
            end = min(end, t_max)
        k0 = np.ceil(start / period)
        kt = np.arange(k0, np.floor(end / period) + 1) * period
        if kt.size < 2:
            raise ValueError(f"mrclam: robot {r.subject} has fewer than 2 keyframes in the window")
        tr = odometry_track(r.odometry)
        X = track_pose(tr, kt)
        loc = _between(X[:1], X)
        U = _between(X[:-1], X[1:])
        dt = np.diff(kt)
        P["tracks"].append(tr)
        P["kf_t"].append(kt)
        P["kf_local"].append(loc)
        P["controls"].append(_equivalent_control(U, dt))
        P["dt"].append(dt)

    def attach(ri, t):
        kt = P["kf_t"][ri]
        k = np.clip(np.rint((t - kt[0]) / period).astype(int), 0, len(kt) - 1)
        ok = np.abs(t - kt[k]) <= 0.5 * period + 1e-9
        return k, ok

    def delta(ri, k, t):
        tr = P["tracks"][ri]
        Xk = track_pose(tr, P["kf_t"][ri][k])
        Xt = track_pose(tr, t)
        return _between(Xk, Xt)

    lm = {n: [] for n in ("robot", "pose", "point", "range", "bearing", "time", "raw_range", "raw_bearing")}
    rd = {n: [] for n in ("a", "pose_a", "b", "pose_b", "za", "db", "time", "raw_range", "raw_bearing")}
    for ri, r in enumerate(ds.robots):
        m = r.measurements
        if t_max is not None:
            m = m[m[:, 0] <= t_max]
        if not len(m):
            continue
        k, ok = attach(ri, m[:, 0])
        P["dropped_outside"] += int((~ok).sum())
        m, k = m[ok], k[ok]
        d = delta(ri, k, m[:, 0])
        z = np.stack([m[:, 2] * np.cos(m[:, 3]), m[:, 2] * np.sin(m[:, 3])], 1)
        zc = _transform(d, z)
        is_lm = np.array([int(s) in lm_index for s in m[:, 1]], bool)
        is_rb = np.array([int(s) in index for s in m[:, 1]], bool)
        # landmark rows
        sel = np.flatnonzero(is_lm)
        lm["robot"].append(np.full(sel.size, ri))
        lm["pose"].append(k[sel])
        lm["point"].append(np.array([lm_index[int(s)] for s in m[sel, 1]], int))
        lm["range"].append(np.hypot(zc[sel, 0], zc[sel, 1]))
        lm["bearing"].append(np.arctan2(zc[sel, 1], zc[sel, 0]))
        lm["time"].append(m[sel, 0])
        lm["raw_range"].append(m[sel, 2])
        lm["raw_bearing"].append(m[sel, 3])
        # rendezvous rows
        sel = np.flatnonzero(is_rb)
        if sel.size:
            b = np.array([index[int(s)] for s in m[sel, 1]], int)
            kb = np.zeros(sel.size, int)
            okb = np.zeros(sel.size, bool)
            db = np.zeros((sel.size, 3))
            for bi in np.unique(b):
                w = b == bi
                kk, oo = attach(bi, m[sel[w], 0])
                kb[w], okb[w] = kk, oo
                db[w] = delta(bi, kk, m[sel[w], 0])
            P["dropped_outside"] += int((~okb).sum())
            s2 = okb
            rd["a"].append(np.full(int(s2.sum()), ri))
            rd["pose_a"].append(k[sel][s2])
            rd["b"].append(b[s2])
            rd["pose_b"].append(kb[s2])
            rd["za"].append(zc[sel][s2])
            rd["db"].append(db[s2])
            rd["time"].append(m[sel, 0][s2])
            rd["raw_range"].append(m[sel, 2][s2])
            rd["raw_bearing"].append(m[sel, 3][s2])
    for n, v in lm.items():
        P["lm_" + n] = np.concatenate(v) if v else np.zeros(0)
    for n, v in rd.items():
        P["rdv_" + n] = np.concatenate(v) if v else (np.zeros((0, 2)) if n in ("za",) else
                                                     np.zeros((0, 3)) if n == "db" else np.zeros(0))
    for n in ("lm_robot", "lm_pose", "lm_point", "rdv_a", "rdv_pose_a", "rdv_b", "rdv_pose_b"):
        P[n] = P[n].astype(int)
    P["num_points"] = len(ds.landmark_subjects)
    return P


def rendezvous_rows(P: Prepared, headings=None):
    """Range and bearing of the rendezvous rows after removing the observed robot's motion.

    ``headings``: per robot ``(T_r,)`` keyframe headings in the common frame (default: no
    correction of ``delta_b``'s direction, i.e. equal headings).
    """
    za, db = P["rdv_za"], P["rdv_db"]
    if len(za) == 0:
        return np.zeros(0), np.zeros(0)
    if headings is None:
        rel = np.zeros(len(za))
    else:
        ha = np.array([headings[a][k] for a, k in zip(P["rdv_a"], P["rdv_pose_a"])])
        hb = np.array([headings[b][k] for b, k in zip(P["rdv_b"], P["rdv_pose_b"])])
        rel = hb - ha
    c, s = np.cos(rel), np.sin(rel)
    z = za - np.stack([c * db[:, 0] - s * db[:, 1], s * db[:, 0] + c * db[:, 1]], 1)
    return np.hypot(z[:, 0], z[:, 1]), np.arctan2(z[:, 1], z[:, 0])


def team_measurements(P: Prepared, headings=None) -> TeamMeasurements:
    rr, rb = rendezvous_rows(P, headings)
    return TeamMeasurements(
        num_poses=np.array([len(t) for t in P["kf_t"]]), controls=tuple(P["controls"]),
        dt=tuple(P["dt"]), num_points=P["num_points"],
        lm_robot=P["lm_robot"], lm_pose=P["lm_pose"], lm_point=P["lm_point"],
        lm_range=P["lm_range"], lm_bearing=P["lm_bearing"],
        rdv_robot_a=P["rdv_a"], rdv_pose_a=P["rdv_pose_a"], rdv_robot_b=P["rdv_b"],
        rdv_pose_b=P["rdv_pose_b"], rdv_range=rr, rdv_bearing=rb).validate()


# --------------------------------------------------------------------------- noise

def _robust_rms(d):
    d = np.asarray(d, float)
    d = d[np.isfinite(d)]
    if d.size < 5:
        return np.nan
    mad = 1.4826 * np.median(np.abs(d - np.median(d)))
    keep = np.abs(d - np.median(d)) <= 5 * max(mad, 1e-12)
    return float(np.sqrt(np.mean(d[keep] ** 2)))


_SIGMA_FLOOR = {"v": 1e-3, "vlat": 1e-3, "omega": 1e-3, "r": 1e-3, "beta": 1e-4}


def estimate_noise(ds: MrclamDataset, P: Prepared, train_fraction: float):
    """Per-robot :class:`NoiseParams` from the ground truth of each robot's training portion.

    Returns ``(noise list, report dict)``; a robot without ground truth (or with too few
    training samples) gets the pooled figures, and ``None`` is returned if no robot has any.
    """
    per, pooled = {}, {k: [] for k in ("v", "vlat", "omega", "r", "beta")}
    lm_truth = ds.landmark_truth
    for ri, r in enumerate(ds.robots):
        kt = P["kf_t"][ri]
        ntr = min(len(kt), max(8, int(round(train_fraction * len(kt)))))
        t_train = kt[ntr - 1]
        G = groundtruth_at(r.groundtruth, kt[:ntr])
        d = {}
        if np.isfinite(G[:, 0]).sum() >= 5:
            U = _between(G[:-1], G[1:])
            ug = _equivalent_control(U, P["dt"][ri][:ntr - 1])
            diff = ug - P["controls"][ri][:ntr - 1]
            diff[:, 2] = _wrap(diff[:, 2] * P["dt"][ri][:ntr - 1]) / P["dt"][ri][:ntr - 1]
            d["v"], d["vlat"], d["omega"] = diff[:, 0], diff[:, 1], diff[:, 2]
        sel = (P["lm_robot"] == ri) & (P["lm_time"] <= t_train)
        if sel.any() and r.groundtruth is not None:
            Gm = groundtruth_at(r.groundtruth, P["lm_time"][sel])
            L = lm_truth[P["lm_point"][sel]]
            p = _between(Gm, np.concatenate([L, np.zeros((len(L), 1))], 1))[:, :2]
            d["r"] = P["lm_raw_range"][sel] - np.hypot(p[:, 0], p[:, 1])
            d["beta"] = _wrap(P["lm_raw_bearing"][sel] - np.arctan2(p[:, 1], p[:, 0]))
        per[r.subject] = {k: _robust_rms(v) for k, v in d.items()}
        for k, v in d.items():
            pooled[k].append(v)
    # rendezvous: observed robot's centre from both ground truths at the measurement time
    dr, db = [], []
    for ri, r in enumerate(ds.robots):
        t_train = P["kf_t"][ri][min(len(P["kf_t"][ri]) - 1, max(7, int(round(train_fraction * len(P["kf_t"][ri])))) - 1)]
        sel = np.flatnonzero((P["rdv_a"] == ri) & (P["rdv_time"] <= t_train))
        for bi in np.unique(P["rdv_b"][sel]):
            w = sel[P["rdv_b"][sel] == bi]
            Ga = groundtruth_at(r.groundtruth, P["rdv_time"][w])
            Gb = groundtruth_at(ds.robots[bi].groundtruth, P["rdv_time"][w])
            p = _between(Ga, Gb)
            dr.append(P["rdv_raw_range"][w] - np.hypot(p[:, 0], p[:, 1]))
            db.append(_wrap(P["rdv_raw_bearing"][w] - np.arctan2(p[:, 1], p[:, 0])))
    rdv = (_robust_rms(np.concatenate(dr)) if dr else np.nan, _robust_rms(np.concatenate(db)) if db else np.nan)
    pooled = {k: _robust_rms(np.concatenate(v)) if v else np.nan for k, v in pooled.items()}
    if not all(np.isfinite(list(pooled.values()))):
        return None, {"source": "none: no ground truth in the training portion"}
    noise, rep = [], {}
    for r in ds.robots:
        f = {k: (per[r.subject].get(k) if np.isfinite(per[r.subject].get(k, np.nan)) else pooled[k])
             for k in pooled}
        for k, floor in _SIGMA_FLOOR.items():  # noise-free logs must not give sigma = 0
            f[k] = max(f[k], floor)
        noise.append(NoiseParams(*(jnp.asarray(float(f[k])) for k in ("v", "vlat", "omega", "r", "beta"))))
        rep[str(r.subject)] = {"sigma_v": f["v"], "sigma_vlat": f["vlat"], "sigma_omega": f["omega"],
                               "sigma_r": f["r"], "sigma_beta": f["beta"],
                               "from": "own ground truth" if per[r.subject] else "pooled (no ground truth)"}
    if np.all(np.isfinite(rdv)):
        rep["rendezvous"] = {"sigma_r": max(rdv[0], _SIGMA_FLOOR["r"]), "sigma_beta": max(rdv[1], _SIGMA_FLOOR["beta"])}
    rep["source"] = (f"ground truth of the first {train_fraction:.0%} of each robot's keyframes "
                     "(RMS after 5-robust-sigma clipping)")
    return noise, rep


def noise_from_residuals(meas: TeamMeasurements, solver="auto"):
    """Noise when no robot has ground truth: a first solve at fixed figures (0.05 m/s,
    0.01 m/s, 0.1 rad/s, 0.1 m, 0.05 rad), scaled by the RMS whitened residual of the motion
    and of the observation factors (variance-component scaling). ``(noise list, report)``."""
    N = meas.num_robots
    base = [NoiseParams(*(jnp.asarray(x) for x in (0.05, 0.01, 0.1, 0.1, 0.05)))] * N
    tp0 = team_problem(meas, base, linked_robots(meas))
    s0, _, _ = solve_timed(tp0.problem, tp0.init, lm_solver(solver, tp0.problem))

    def scale(gs):
        c = sum(float(jnp.sum(g.whitened(s0.values) ** 2)) for g in gs)
        return np.sqrt(c / max(sum(g.size * g.dim for g in gs), 1))

    groups = tp0.problem.groups
    noise = scaled_noise(base, scale([g for g in groups if g.kind == "between"]),
                         scale([g for g in groups if g.kind != "between"]))
    return noise, {"source": "residuals of a first solve (variance-component scaling of "
                             "0.05 m/s, 0.01 m/s, 0.1 rad/s, 0.1 m, 0.05 rad)"}


def linked_robots(meas: TeamMeasurements) -> list:
    """The largest set of robots linked through shared landmarks or rendezvous (sorted; ties:
    the one holding the lowest index). Robots outside it cannot be aligned with the team."""
    N = meas.num_robots
    seen = [set(meas.lm_point[meas.lm_robot == r].tolist()) for r in range(N)]
    adj = [set() for _ in range(N)]
    for a in range(N):
        for b in range(a + 1, N):
            if seen[a] & seen[b]:
                adj[a].add(b)
                adj[b].add(a)
    for a, b in zip(np.asarray(meas.rdv_robot_a).tolist(), np.asarray(meas.rdv_robot_b).tolist()):
        adj[a].add(b)
        adj[b].add(a)
    best, done = [], set()
    for r in range(N):
        if r in done:
            continue
        comp, todo = {r}, [r]
        while todo:
            for b in adj[todo.pop()] - comp:
                comp.add(b)
                todo.append(b)
        done |= comp
        if len(comp) > len(best):
            best = sorted(comp)
    return best


def scaled_noise(noise, s_motion, s_obs):
    return [NoiseParams(n.sigma_v * s_motion, n.sigma_vlat * s_motion, n.sigma_omega * s_motion,
                        n.sigma_r * s_obs, n.sigma_beta * s_obs) for n in noise]

# --------------------------------------------------------------------------- metrics

def ate_aligned(est_xy, gt_xy):
    """ATE: RMS position error after the least-squares SE(2) alignment (Umeyama/Horn on
    positions, no scale); ``(rmse, T)``, ``(None, None)`` with fewer than 3 common points."""
    ok = np.isfinite(gt_xy[:, 0]) & np.isfinite(est_xy[:, 0])
    if ok.sum() < 3:
        return None, None
    Tf = np.asarray(umeyama_se2(est_xy[ok], gt_xy[ok]))
    al = _transform(Tf, est_xy[ok])
    return float(np.sqrt(np.mean(np.sum((al - gt_xy[ok]) ** 2, 1)))), Tf


def landmark_rmse(lms, truth, Tf):
    if Tf is None:
        return None
    ok = np.isfinite(lms[:, 0]) & np.isfinite(truth[:, 0])
    if not ok.any():
        return None
    al = _transform(Tf, lms[ok])
    return float(np.sqrt(np.mean(np.sum((al - truth[ok]) ** 2, 1))))


# --------------------------------------------------------------------------- solving

def lm_solver(linear: str, problem=None):
    """Levenberg-Marquardt (60 iterations) with the chosen linear solver.

    ``auto``: the chain + Schur solver (a robot's own SAM: one chain, a border of landmarks)
    unless its border Schur complement is expensive, as with the rendezvous of five robots,
    then CHOLMOD where its custom call can be built, else the cost model's sparse or PCG
    choice (:func:`jaxsam.horizontal.auto.make_solver` without dense Cholesky). The joint
    C-SAM solve of data set 6 (one run, load ~2.5): 1.93 s with CHOLMOD against 3.66 s, the
    same ATE.
    """
    from ..horizontal.auto import LINEAR_SOLVERS, make_solver

    if linear not in LINEAR_SOLVERS:
        raise ValueError(f"mrclam: unknown linear solver {linear!r} ({', '.join(LINEAR_SOLVERS)})")
    return make_solver("lm", 60, linear, problem, dense=False, cholmod=True)


def _padded(tp, pad):
    """Pad ``tp`` to the static structure ``pad = (num_poses, num_points, group sizes)``."""
    if pad is None or len(pad[2]) != len(tp.problem.groups):
        return tp
    prob, init = pad_problem(tp.problem, tp.init, *pad)
    return tp._replace(problem=prob, init=init)


def points_of(tp, sol, M):
    pts = np.full((M, 2), np.nan)
    pts[tp.landmark_ids] = np.asarray(sol.values.points)[:len(tp.landmark_ids)]
    return pts


_COMPILED: dict = {}


def solve_timed(problem, values, solver):
    """:func:`jaxsam.horizontal.solver.solve` with XLA compilation timed apart.

    Compiled solves are cached by problem structure (shapes and static fields), so robots
    and passes of one structure compile once; a new one is warmed up
    (:func:`jaxsam.datasets.g2o.warm_up`, counted in ``compile_s``). Returns
    ``(solution, run_s, compile_s)``.
    """
    from .g2o import compile_warm, traced_damping

    values, solver = check_values(problem, values), traced_damping(solver)
    leaves, tree = jax.tree.flatten((problem, values, solver))
    key = (tree, tuple((np.shape(x), str(getattr(x, "dtype", type(x)))) for x in leaves))
    compile_s = 0.0
    if key not in _COMPILED:
        _COMPILED[key], _, compile_s = compile_warm(_SOLVE_NO_ADJOINT, problem, values, solver)
    t = time.perf_counter()
    sol = _COMPILED[key](problem, values, solver)
    jax.block_until_ready(sol.values)
    return sol, time.perf_counter() - t, compile_s


def solve_gated(meas, noise, robots, solver, *, poses_local=None, anchors0=None, lm_weight=None,
                 rdv_weight=None, gate=None, passes=2, rebuild=None, pad=None, rdv_sigmas=None):
    """Solve, mask chi2 outliers, solve again; returns (tp, solution, lm_w, rdv_w, seconds, meas).

    ``gate``: rows with chi2 above it are masked (default the chi2(2) quantile at
    :data:`GATE_PROB`, :func:`jaxsam.montecarlo.chi2.chi2_ppf`).

    ``pad``: optional static structure (see :func:`pad_problem`) so that problems of several
    robots share one compiled solve.
    """
    from ..montecarlo.chi2 import chi2_ppf

    gate = chi2_ppf(GATE_PROB, 2) if gate is None else gate
    t_total = c_total = 0.0
    tp = _padded(team_problem(meas, noise, robots, lm_weight=lm_weight, rdv_weight=rdv_weight,
                              poses_local=poses_local, anchors0=anchors0, rdv_sigmas=rdv_sigmas), pad)
    lmw = np.ones(len(meas.lm_robot)) if lm_weight is None else np.asarray(lm_weight, float).copy()
    rdw = np.ones(len(meas.rdv_robot_a)) if rdv_weight is None else np.asarray(rdv_weight, float).copy()
    sol = None
    for p in range(passes):
        slv = lm_solver(solver, tp.problem) if isinstance(solver, str) else solver
        sol, run_s, comp_s = solve_timed(tp.problem, tp.init, slv)
        t_total += run_s
        c_total += comp_s
        if p == passes - 1:
            break
        if rebuild is not None:
            meas = rebuild(tp, sol)
        lc, rc = measurement_chi2(tp, sol.values, meas)
        lmw = np.where(np.isfinite(lc) & (lc > gate), 0.0, lmw)
        rdw = np.where(np.isfinite(rc) & (rc > gate), 0.0, rdw)
        poses_l = local_poses(tp, sol)
        anchors = np.asarray(sol.values.poses[np.asarray(tp.anchors)]) if tp.anchors else None
        pts = points_of(tp, sol, meas.num_points)
        full_local = [None] * meas.num_robots
        for r, pl in zip(tp.robots, poses_l):
            full_local[r] = pl
        try:
            tp_new = team_problem(meas, noise, robots, lm_weight=lmw, rdv_weight=rdw,
                                  poses_local=full_local, anchors0=anchors, points0=pts,
                                  rdv_sigmas=rdv_sigmas)
        except ValueError as e:  # gating cut a robot off: keep its rows rather than lose it
            if "cannot be aligned" not in str(e):
                raise
            log("      gating would disconnect a robot: outlier masking skipped for this pass")
            lmw = np.ones_like(lmw) if lm_weight is None else np.asarray(lm_weight, float).copy()
            rdw = np.ones_like(rdw) if rdv_weight is None else np.asarray(rdv_weight, float).copy()
            tp_new = team_problem(meas, noise, robots, lm_weight=lmw, rdv_weight=rdw,
                                  poses_local=full_local, anchors0=anchors, points0=pts,
                                  rdv_sigmas=rdv_sigmas)
        tp = _padded(tp_new, pad)
    return tp, sol, lmw, rdw, t_total, meas, c_total


def local_poses(tp, sol):
    """Per robot of the problem, its keyframes in its own frame."""
    return [np.asarray(sol.values.poses[s]) for s in tp.pose_slices]


def world_poses(tp, sol):
    out = []
    for i, s in enumerate(tp.pose_slices):
        p = sol.values.poses[s]
        if tp.anchors:
            p = compose(sol.values.poses[tp.anchors[i]][None], p)
        out.append(np.asarray(p))
    return out


_log = log   # the old name


from ._mrclam_estimators import ESTIMATORS, Estimates, run_estimators  # noqa: E402  (uses the functions above)

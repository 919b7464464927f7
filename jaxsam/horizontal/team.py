"""C-SAM of a team of N vehicles (paper section III, generalised from two vehicles).

Each robot maps in its own frame (its first keyframe is its origin, held fixed) and is tied
to the common frame by an anchor pose; the first robot's anchor is held at the identity, so
the common frame is the first robot's. Landmarks live in the common frame: the first robot
observes them directly (``point`` factors), the others through their anchors
(``anchored_point``); robot-to-robot range-bearing measurements are ``rendezvous`` factors
between the two robots' keyframes through both anchors. Motion between consecutive
keyframes is one constant-turn factor (eq. 4-7) with an *equivalent control*
(:func:`equivalent_control`), so any odometry rate maps onto any keyframe rate.

Variable layout of :func:`team_problem`: poses ``[robot r_0 keyframes, robot r_1 keyframes,
..., anchor r_0, anchor r_1, ...]`` (no anchors for a single robot); points: the landmarks
seen by the chosen robots, in increasing team index (``TeamProblem.landmark_ids``).

Everything here runs outside jit (index bookkeeping in NumPy); the factor data are JAX
arrays, and noise sigmas may be traced (tuning).
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import compose, inverse, transform_point, wrap_angle
from . import factors as F
from .csam import NoiseParams
from .motion import _sinc_terms, predict
from .observation import cartesian_observation
from .problem import Problem, Values, make_problem

__all__ = ["TeamMeasurements", "TeamProblem", "team_problem", "equivalent_control",
           "integrate_controls", "anchors_from_landmarks", "measurement_chi2", "umeyama_se2",
           "pad_problem"]


class TeamMeasurements(NamedTuple):
    """Keyframe-indexed measurements of an N-robot team (NumPy, robot indices 0..N-1).

    Attributes:
        num_poses: keyframes per robot, ``(N,)`` ints.
        controls: per robot ``(T_r - 1, 3)`` equivalent controls ``[v, vlat, omega]``
            (m/s, m/s, rad/s) between consecutive keyframes.
        dt: per robot ``(T_r - 1,)`` keyframe intervals (s).
        num_points: number of landmarks ``M`` (team-wide ids 0..M-1).
        lm_robot, lm_pose, lm_point: ``(K,)`` observer robot, its keyframe, landmark id.
        lm_range, lm_bearing: ``(K,)`` range (m) and bearing (rad) in the keyframe's body frame.
        rdv_robot_a, rdv_pose_a, rdv_robot_b, rdv_pose_b: ``(R,)`` robot a at its keyframe
            ``pose_a`` measures robot b's centre at b's keyframe ``pose_b``.
        rdv_range, rdv_bearing: ``(R,)`` in a's body frame (m, rad).
    """

    num_poses: np.ndarray
    controls: tuple
    dt: tuple
    num_points: int
    lm_robot: np.ndarray
    lm_pose: np.ndarray
    lm_point: np.ndarray
    lm_range: np.ndarray
    lm_bearing: np.ndarray
    rdv_robot_a: np.ndarray
    rdv_pose_a: np.ndarray
    rdv_robot_b: np.ndarray
    rdv_pose_b: np.ndarray
    rdv_range: np.ndarray
    rdv_bearing: np.ndarray

    @property
    def num_robots(self) -> int:
        return len(self.num_poses)

    def validate(self) -> "TeamMeasurements":
        """Check shapes and ids; raises ``ValueError`` naming the problem."""
        N = self.num_robots
        if len(self.controls) != N or len(self.dt) != N:
            raise ValueError(f"TeamMeasurements: {N} robots but {len(self.controls)} control "
                             f"arrays and {len(self.dt)} dt arrays")
        for r in range(N):
            T = int(self.num_poses[r])
            if T < 1:
                raise ValueError(f"TeamMeasurements: robot {r} has no keyframe")
            if np.shape(self.controls[r]) != (T - 1, 3) or np.shape(self.dt[r]) != (T - 1,):
                raise ValueError(f"TeamMeasurements: robot {r} has {T} keyframes: expected controls "
                                 f"({T - 1}, 3) and dt ({T - 1},), got {np.shape(self.controls[r])} "
                                 f"and {np.shape(self.dt[r])}")
            if T > 1 and np.any(np.asarray(self.dt[r]) <= 0):
                raise ValueError(f"TeamMeasurements: robot {r} has a keyframe interval <= 0")
        K = len(self.lm_robot)
        for name in ("lm_pose", "lm_point", "lm_range", "lm_bearing"):
            if len(getattr(self, name)) != K:
                raise ValueError(f"TeamMeasurements: {name} has {len(getattr(self, name))} rows, "
                                 f"lm_robot has {K}")
        R = len(self.rdv_robot_a)
        for name in ("rdv_pose_a", "rdv_robot_b", "rdv_pose_b", "rdv_range", "rdv_bearing"):
            if len(getattr(self, name)) != R:
                raise ValueError(f"TeamMeasurements: {name} has {len(getattr(self, name))} rows, "
                                 f"rdv_robot_a has {R}")
        T = np.asarray(self.num_poses)
        for rob, pose, what in ((self.lm_robot, self.lm_pose, "landmark observation"),
                                (self.rdv_robot_a, self.rdv_pose_a, "rendezvous (observer)"),
                                (self.rdv_robot_b, self.rdv_pose_b, "rendezvous (observed)")):
            rob, pose = np.asarray(rob, int), np.asarray(pose, int)
            if rob.size and (rob.min() < 0 or rob.max() >= N):
                raise ValueError(f"TeamMeasurements: {what} refers to unknown robot "
                                 f"{int(rob[(rob < 0) | (rob >= N)][0])}")
            if pose.size and (np.any(pose < 0) or np.any(pose >= T[rob])):
                i = int(np.argmax((pose < 0) | (pose >= T[rob])))
                raise ValueError(f"TeamMeasurements: {what} {i} refers to keyframe {pose[i]} of "
                                 f"robot {rob[i]}, which has {T[rob[i]]}")
        lp = np.asarray(self.lm_point, int)
        if lp.size and (lp.min() < 0 or lp.max() >= self.num_points):
            raise ValueError(f"TeamMeasurements: unknown landmark id "
                             f"{int(lp[(lp < 0) | (lp >= self.num_points)][0])}")
        if R and np.any(np.asarray(self.rdv_robot_a) == np.asarray(self.rdv_robot_b)):
            raise ValueError("TeamMeasurements: a rendezvous between a robot and itself")
        for name in ("lm_range", "lm_bearing", "rdv_range", "rdv_bearing"):
            a = np.asarray(getattr(self, name), float)
            if not np.all(np.isfinite(a)):
                raise ValueError(f"TeamMeasurements: non-finite {name}")
        return self


class TeamProblem(NamedTuple):
    """A team problem with its initial values and the maps back to the team's ids.

    Attributes:
        problem, init: the :class:`Problem` and initial :class:`Values`.
        robots: the team's robot indices in the problem, in pose-block order.
        pose_slices: per robot of ``robots``, the ``slice`` of its keyframes in the poses.
        anchors: pose ids of the anchors (empty for one robot).
        landmark_ids: ``(M',)`` team landmark ids of the problem's points.
        lm_rows: per observation group (``point``, then ``anchored_point``), the rows of
            :class:`TeamMeasurements` ``lm_*`` the factors came from, in factor order.
        rdv_rows: rows of ``rdv_*`` of the rendezvous factors.
    """

    problem: Problem
    init: Values
    robots: tuple
    pose_slices: tuple
    anchors: tuple
    landmark_ids: np.ndarray
    lm_rows: tuple
    rdv_rows: np.ndarray


def equivalent_control(U, dt):
    """The control ``[v, vlat, omega]`` that yields body increment ``U`` in ``dt`` (inverse of eq. 4).

    ``omega = U_psi / dt`` and ``(v, vlat)`` solve the 2x2 system of
    :func:`~jaxsam.horizontal.motion.body_increment`; exact for any ``U`` (``vlat``
    absorbs what one arc cannot). Shapes ``(..., 3)`` and ``(...)``.
    """
    U = jnp.asarray(U)
    dt = jnp.asarray(dt)
    f1, f2 = _sinc_terms(U[..., 2])
    den = dt * (f1 * f1 + f2 * f2)
    v = (f1 * U[..., 0] + f2 * U[..., 1]) / den
    vlat = (-f2 * U[..., 0] + f1 * U[..., 1]) / den
    return jnp.stack([v, vlat, U[..., 2] / dt], -1)


def integrate_controls(controls, dt, x0=None):
    """Dead reckoning with per-step durations: ``(T-1, 3)`` controls, ``(T-1,)`` dt -> ``(T, 3)``."""
    x0 = jnp.zeros(3) if x0 is None else jnp.asarray(x0, dtype=jnp.float64)
    controls = jnp.asarray(controls, dtype=jnp.float64).reshape(-1, 3)
    dt = jnp.asarray(dt, dtype=jnp.float64).reshape(-1)

    def step(x, ud):
        xn = predict(x, ud[0], ud[1])
        return xn, xn

    _, xs = jax.lax.scan(step, x0, (controls, dt))
    return jnp.concatenate([x0[None], xs], 0)


def umeyama_se2(src, dst, weights=None):
    """Least-squares SE(2) ``T`` with ``T (+) src ~ dst`` (Umeyama / Horn, no scale).

    ``src``, ``dst``: ``(n, 2)`` NumPy or JAX points; returns ``[x, y, psi]``.
    """
    src = jnp.asarray(src, dtype=jnp.float64)
    dst = jnp.asarray(dst, dtype=jnp.float64)
    w = jnp.ones(src.shape[0]) if weights is None else jnp.asarray(weights, dtype=jnp.float64)
    w = w / jnp.sum(w)
    ms, md = w @ src, w @ dst
    a, b = src - ms[None], dst - md[None]
    c = jnp.sum(w * (a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]))
    s = jnp.sum(w * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))
    psi = jnp.arctan2(s, c)
    cs, sn = jnp.cos(psi), jnp.sin(psi)
    t = md - jnp.array([cs * ms[0] - sn * ms[1], sn * ms[0] + cs * ms[1]])
    return jnp.array([t[0], t[1], psi])


def _first_sightings(meas: TeamMeasurements, robot: int, poses_local, M: int):
    """Per landmark, its position from ``robot``'s first sighting (own frame) or NaN."""
    out = np.full((M, 2), np.nan)
    rows = np.flatnonzero(np.asarray(meas.lm_robot) == robot)
    if rows.size == 0:
        return out
    pts = np.asarray(meas.lm_point)[rows]
    _, first = np.unique(pts, return_index=True)
    rows = rows[first]
    z = cartesian_observation(jnp.asarray(meas.lm_range)[rows], jnp.asarray(meas.lm_bearing)[rows])
    p = transform_point(jnp.asarray(poses_local)[np.asarray(meas.lm_pose)[rows]], z)
    out[np.asarray(meas.lm_point)[rows]] = np.asarray(p)
    return out


def anchors_from_landmarks(meas: TeamMeasurements, poses_local, robots=None, maps_local=None):
    """Initial anchors ``(len(robots), 3)``: each robot's landmark map aligned to the first's.

    ``poses_local``: per team robot, its keyframes in its own frame (e.g. dead reckoning).
    ``maps_local``: optional per robot ``(M, 2)`` landmark estimates (NaN where unseen) in its
    own frame; default its first sightings. A robot sharing fewer than two landmarks with the
    reference keeps the identity anchor (the rendezvous factors then have to pull it in).
    """
    robots = tuple(range(meas.num_robots)) if robots is None else tuple(robots)
    M = meas.num_points
    maps = [(_first_sightings(meas, r, poses_local[r], M) if maps_local is None
             else np.asarray(maps_local[r])) for r in robots]
    ref = maps[0]
    anchors = [np.zeros(3)]
    for m in maps[1:]:
        ok = np.isfinite(ref[:, 0]) & np.isfinite(m[:, 0])
        if ok.sum() >= 2:
            anchors.append(np.asarray(umeyama_se2(m[ok], ref[ok])))
        else:
            anchors.append(np.zeros(3))
    return np.stack(anchors)


def _noise_per_robot(noise, N):
    if isinstance(noise, NoiseParams):
        return [noise] * N
    noise = list(noise)
    if len(noise) != N:
        raise ValueError(f"team_problem: {len(noise)} NoiseParams for {N} robots")
    return noise


def team_problem(meas: TeamMeasurements, noise, robots: Sequence[int] | None = None, *,
                 lm_weight=None, rdv_weight=None, poses_local=None, anchors0=None,
                 points0=None, rdv_sigmas=None) -> TeamProblem:
    """The C-SAM problem of ``robots`` (default all; one robot gives its own SAM).

    Args:
        meas: the team's :class:`TeamMeasurements`.
        noise: a :class:`~jaxsam.horizontal.csam.NoiseParams`, or one per team robot.
        robots: team robot indices; the first is the reference (common frame).
        lm_weight, rdv_weight: optional ``(K,)`` / ``(R,)`` 0/1 weights on the measurement rows
            (masked outliers keep the structure).
        poses_local: optional per team robot ``(T_r, 3)`` initial keyframes in its own frame
            (default: integrated controls).
        anchors0: optional ``(len(robots), 3)`` initial anchors (default
            :func:`anchors_from_landmarks`; the reference's is forced to the identity).
        points0: optional ``(M, 2)`` initial landmarks in the common frame (team ids; NaN
            rows fall back to the first sighting).
        rdv_sigmas: optional ``(sigma_r, sigma_beta)`` of the rendezvous measurements
            (default: the observer's landmark figures).

    Raises:
        ValueError: bad measurements (see :meth:`TeamMeasurements.validate`), unknown or
            repeated robots, or a chosen robot set whose landmarks and rendezvous leave a
            robot unconnected to the reference.
    """
    meas.validate()
    N = meas.num_robots
    robots = tuple(range(N)) if robots is None else tuple(int(r) for r in robots)
    if not robots or len(set(robots)) != len(robots) or min(robots) < 0 or max(robots) >= N:
        raise ValueError(f"team_problem: robots must be distinct ids in 0..{N - 1}, got {robots}")
    noise = _noise_per_robot(noise, N)
    T = np.asarray(meas.num_poses, int)
    offs = {}
    o = 0
    for r in robots:
        offs[r] = o
        o += int(T[r])
    n_kf = o
    multi = len(robots) > 1
    anchor_id = {r: n_kf + i for i, r in enumerate(robots)} if multi else {}
    num_poses = n_kf + (len(robots) if multi else 0)

    if poses_local is None:
        poses_local = [integrate_controls(meas.controls[r], meas.dt[r]) if r in robots else None
                       for r in range(N)]

    lm_robot = np.asarray(meas.lm_robot, int)
    lmw = np.ones(len(lm_robot)) if lm_weight is None else np.asarray(lm_weight, float)
    use_lm = np.isin(lm_robot, robots)
    ids = np.unique(np.asarray(meas.lm_point, int)[use_lm & (lmw > 0)])
    local = np.full(meas.num_points, -1)
    local[ids] = np.arange(ids.size)
    use_lm &= local[np.asarray(meas.lm_point, int)] >= 0

    # --- motion
    mi, mj, mu, mdt, msig = [], [], [], [], []
    for r in robots:
        if T[r] > 1:
            mi.append(offs[r] + np.arange(T[r] - 1))
            mj.append(offs[r] + np.arange(1, T[r]))
            mu.append(jnp.asarray(meas.controls[r], dtype=jnp.float64))
            mdt.append(jnp.asarray(meas.dt[r], dtype=jnp.float64))
            msig.append(jnp.broadcast_to(noise[r].motion, (T[r] - 1, 3)))
    groups = []
    if mi:
        groups.append(F.motion_factors(np.concatenate(mi), np.concatenate(mj), jnp.concatenate(mu),
                                       jnp.concatenate(mdt), jnp.concatenate(msig)))

    sr = jnp.stack([jnp.asarray(noise[r].sigma_r, dtype=jnp.float64) for r in range(N)])
    sb = jnp.stack([jnp.asarray(noise[r].sigma_beta, dtype=jnp.float64) for r in range(N)])
    lm_pose = np.asarray(meas.lm_pose, int)
    lm_point = np.asarray(meas.lm_point, int)
    rng, brg = np.asarray(meas.lm_range, float), np.asarray(meas.lm_bearing, float)
    ref = robots[0]
    rows_ref = np.flatnonzero(use_lm & (lm_robot == ref))
    rows_oth = np.flatnonzero(use_lm & (lm_robot != ref))
    groups.append(F.range_bearing_factors(
        offs[ref] + lm_pose[rows_ref], local[lm_point[rows_ref]], rng[rows_ref], brg[rows_ref],
        sr[lm_robot[rows_ref]], sb[lm_robot[rows_ref]], weight=lmw[rows_ref]))
    if multi:
        po = np.array([offs.get(r, 0) for r in range(N)])
        an = np.array([anchor_id.get(r, 0) for r in range(N)])
        rr = lm_robot[rows_oth]
        groups.append(F.anchored_range_bearing_factors(
            po[rr] + lm_pose[rows_oth], an[rr], local[lm_point[rows_oth]], rng[rows_oth], brg[rows_oth],
            sr[rr], sb[rr], weight=lmw[rows_oth]))
        ra, rb = np.asarray(meas.rdv_robot_a, int), np.asarray(meas.rdv_robot_b, int)
        rdw = np.ones(len(ra)) if rdv_weight is None else np.asarray(rdv_weight, float)
        rdv_rows = np.flatnonzero(np.isin(ra, robots) & np.isin(rb, robots))
        a_, b_ = ra[rdv_rows], rb[rdv_rows]
        groups.append(F.rendezvous_factors(
            po[a_] + np.asarray(meas.rdv_pose_a, int)[rdv_rows], an[a_],
            po[b_] + np.asarray(meas.rdv_pose_b, int)[rdv_rows], an[b_],
            np.asarray(meas.rdv_range, float)[rdv_rows], np.asarray(meas.rdv_bearing, float)[rdv_rows],
            *((sr[a_], sb[a_]) if rdv_sigmas is None else
              (jnp.broadcast_to(jnp.asarray(rdv_sigmas[0], dtype=jnp.float64), a_.shape),
               jnp.broadcast_to(jnp.asarray(rdv_sigmas[1], dtype=jnp.float64), a_.shape))),
            weight=rdw[rdv_rows]))
        lm_rows = (rows_ref, rows_oth)
        _check_connected(robots, lm_robot, lm_point, use_lm & (lmw > 0), ra[rdv_rows][rdw[rdv_rows] > 0],
                         rb[rdv_rows][rdw[rdv_rows] > 0])
    else:
        rdv_rows = np.zeros(0, int)
        lm_rows = (rows_ref,)

    fixed = [offs[r] for r in robots] + ([anchor_id[ref]] if multi else [])
    problem = make_problem(num_poses, ids.size, groups, fixed_poses=fixed)

    # --- initial values
    if multi:
        if anchors0 is None:
            anchors0 = anchors_from_landmarks(meas, poses_local, robots)
        anchors0 = np.asarray(anchors0, float).reshape(len(robots), 3).copy()
        anchors0[0] = 0.0
    else:
        anchors0 = np.zeros((1, 3))
    world = {r: compose(jnp.asarray(anchors0[i])[None], jnp.asarray(poses_local[r]))
             for i, r in enumerate(robots)}
    pts = np.full((meas.num_points, 2), np.nan)
    if points0 is not None:
        pts[:] = np.asarray(points0, float)
    rows = np.flatnonzero(use_lm)
    if rows.size:
        order = rows[np.argsort(lm_robot[rows] != ref, kind="stable")]  # reference's sightings first
        _, first = np.unique(lm_point[order], return_index=True)
        for k in order[first]:
            p = lm_point[k]
            if np.isnan(pts[p, 0]):
                z = cartesian_observation(rng[k], brg[k])
                pts[p] = np.asarray(transform_point(world[lm_robot[k]][lm_pose[k]], z))
    # pose variables are in each robot's own frame (the factors apply the anchors)
    poses0 = jnp.concatenate([jnp.asarray(poses_local[r], dtype=jnp.float64) for r in robots] +
                             ([jnp.asarray(anchors0)] if multi else []), 0)
    poses0 = poses0.at[:, 2].set(wrap_angle(poses0[:, 2]))
    init = Values(poses0, jnp.asarray(pts[ids]).reshape(-1, 2))
    slices = tuple(slice(offs[r], offs[r] + int(T[r])) for r in robots)
    anchors = tuple(anchor_id[r] for r in robots) if multi else ()
    return TeamProblem(problem, init, robots, slices, anchors, ids, lm_rows, rdv_rows)


def _check_connected(robots, lm_robot, lm_point, use, ra, rb):
    """Every robot must be linked to the reference through shared landmarks or rendezvous."""
    adj = {r: set() for r in robots}
    seen = {r: set(lm_point[use & (lm_robot == r)].tolist()) for r in robots}
    for i, a in enumerate(robots):
        for b in robots[i + 1:]:
            if seen[a] & seen[b]:
                adj[a].add(b)
                adj[b].add(a)
    for a, b in zip(ra.tolist(), rb.tolist()):
        adj[a].add(b)
        adj[b].add(a)
    reach, todo = {robots[0]}, [robots[0]]
    while todo:
        for b in adj[todo.pop()]:
            if b not in reach:
                reach.add(b)
                todo.append(b)
    missing = [r for r in robots if r not in reach]
    if missing:
        raise ValueError(f"team_problem: robots {missing} share no landmark and no rendezvous "
                         f"with the reference robot {robots[0]} (directly or through others): "
                         "their frames cannot be aligned; solve them separately")


def measurement_chi2(tp: TeamProblem, values: Values, meas: TeamMeasurements):
    """Unweighted chi2 ``|W e|^2`` of every measurement row at ``values``.

    Returns ``(lm_chi2 (K,), rdv_chi2 (R,))``, NaN for rows not in the problem: use them to
    gate outliers after a first solve (e.g. ``chi2 > 13.8``, the 0.999 quantile of chi2(2)).
    """
    K, R = len(meas.lm_robot), len(meas.rdv_robot_a)
    lm = np.full(K, np.nan)
    rd = np.full(R, np.nan)
    obs_groups = [g for g in tp.problem.groups if g.kind in ("point", "anchored_point")]
    # make_problem drops empty groups: match by kind and size
    rows_by_kind = {"point": tp.lm_rows[0]}
    if len(tp.lm_rows) > 1:
        rows_by_kind["anchored_point"] = tp.lm_rows[1]
    for g in obs_groups:
        e = g.errors(values)
        w = jnp.einsum("kij,kj->ki", g.sqrt_info, e)
        rows = rows_by_kind[g.kind]
        lm[rows] = np.asarray(jnp.sum(w * w, -1))[:rows.size]  # padded groups are longer
    for g in tp.problem.groups:
        if g.kind == "rendezvous":
            e = g.errors(values)
            w = jnp.einsum("kij,kj->ki", g.sqrt_info, e)
            rd[tp.rdv_rows] = np.asarray(jnp.sum(w * w, -1))[:tp.rdv_rows.size]
    return lm, rd


def pad_problem(problem: Problem, values: Values, num_poses: int, num_points: int,
                group_sizes: Sequence[int]):
    """Pad a problem to a larger static structure so that one compiled solve serves several.

    Extra poses and points are held fixed at zero; each group gets zero-weight factors on
    variable 0 up to ``group_sizes`` (one per group, in order). The padded problem has the
    same optimum and cost on the original variables.

    Raises:
        ValueError: a size smaller than the problem's.
    """
    if num_poses < problem.num_poses or num_points < problem.num_points:
        raise ValueError(f"pad_problem: cannot shrink {problem.num_poses} poses / {problem.num_points} "
                         f"points to {num_poses} / {num_points}")
    if len(group_sizes) != len(problem.groups):
        raise ValueError(f"pad_problem: {len(group_sizes)} sizes for {len(problem.groups)} groups")
    groups = []
    for g, k in zip(problem.groups, group_sizes):
        extra = int(k) - g.size
        if extra < 0:
            raise ValueError(f"pad_problem: group {g.kind} has {g.size} factors > {k}")
        groups.append(F.FactorGroup(
            kind=g.spec,
            indices=tuple(jnp.concatenate([i, jnp.zeros(extra, i.dtype)]) for i in g.indices),
            measurement=jnp.concatenate([g.measurement, jnp.broadcast_to(g.measurement[:1], (extra,) + g.measurement.shape[1:])]),
            sqrt_info=jnp.concatenate([g.sqrt_info, jnp.broadcast_to(jnp.eye(g.dim), (extra, g.dim, g.dim))]),
            weight=jnp.concatenate([g.weight, jnp.zeros(extra)]),
            robust=g.robust))
    fp = jnp.concatenate([problem.fixed_poses, jnp.ones(num_poses - problem.num_poses, bool)])
    fl = jnp.concatenate([problem.fixed_points, jnp.ones(num_points - problem.num_points, bool)])
    lay = problem.layout
    padded = Problem(groups=tuple(groups), layout=type(lay)(lay.types, (num_poses, num_points) + lay.counts[2:]),
                     fixed=(fp, fl) + tuple(problem.fixed[2:]), gauge_note=problem.gauge_note)
    vals = Values(jnp.concatenate([values.poses, jnp.zeros((num_poses - problem.num_poses, 3))]),
                  jnp.concatenate([values.points, jnp.zeros((num_points - problem.num_points, 2))]),
                  dict(values.extra))
    return padded, vals

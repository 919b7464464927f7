"""The horizontal half of the traversability drive: two vehicles' wheel odometry, gyro and
pole-detecting horizontal laser along given true trajectories, each vehicle's own SAM and
the joint C-SAM with anchors and rendezvous (paper section III, eq. 1-7), poses at the
scan rate.

A SAM pose every ``sam_every`` scans; scan poses in between are the SAM pose composed with
the scan-rate odometry since it (:func:`interpolate_sam`), so a sub-grid anchored to a SAM
pose moves with it when C-SAM re-solves. The measurements are put in the containers of
:mod:`jaxsam.simulation.two_vehicles` (that module simulates its own waypoint circuit;
this one measures trajectories given by the vertical simulation) and solved with
:func:`jaxsam.horizontal.csam.vehicle_problem` / :func:`~jaxsam.horizontal.csam.joint_problem`.
"""

from __future__ import annotations

import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import between, compose, wrap_angle


class HorizontalSensor(NamedTuple):
    """The horizontal estimator's sensors on the road drive (SI units, rad).

    Odometry/gyro noise ``sigma_v, sigma_vlat, sigma_omega`` is the per-SAM-step noise of
    the C-SAM motion factor (eq. 1, 7); the scan-rate samples carry ``sqrt(sam_every)``
    times more, so their mean over a SAM step has exactly that noise. The landmark sensor
    (range-bearing, ``max_range``, ``fov``) sees point landmarks; the vehicles measure each
    other (rendezvous, all around) when closer than ``rendezvous_range``, at most
    ``max_rendezvous`` times spread over the run.
    """

    sigma_v: float = 0.03
    sigma_vlat: float = 0.01
    sigma_omega: float = 0.02
    sigma_r: float = 0.05
    sigma_beta: float = float(np.deg2rad(2.0))
    max_range: float = 10.0
    fov: float = float(np.deg2rad(240.0))
    rendezvous_range: float = 4.5
    max_rendezvous: int = 5


class CsamRun(NamedTuple):
    """C-SAM on the road drive. Poses are scan-rate ``(T, 3)`` ``[x, y, psi]`` in each
    vehicle's own frame (its first pose is its origin): the SAM poses at ``sam_index``,
    and between them the SAM pose composed with the odometry increment since it.

    Attributes:
        sam_index: ``(Ts,)`` scan steps of the SAM poses (numpy).
        own: per vehicle, scan-rate poses from its own SAM (before the vehicles share).
        joint: per vehicle, scan-rate poses from the joint C-SAM solution (re-solved).
        alignment: ``(3,)`` C-SAM estimate of Q's frame in P's frame (anchor_Q).
        alignment_first_rdv: ``(3,)`` the same from the first rendezvous alone.
        landmarks: ``(M, 2)`` joint landmark estimates in P's frame (``landmark_ids`` order).
        truth_local: per vehicle, true scan-rate poses in its own frame.
        true_alignment: ``(3,)`` Q's true first pose in P's frame.
        info: dict of solver figures and errors.
    """

    sam_index: np.ndarray
    own: tuple
    joint: tuple
    alignment: jax.Array
    alignment_first_rdv: jax.Array
    landmarks: jax.Array
    landmark_ids: np.ndarray
    truth_local: tuple
    true_alignment: jax.Array
    info: dict


#: The road vehicle's horizontal sensors: wheel odometry with a MEMS gyro (0.005 rad/s over a
#: 1 s SAM step, i.e. 0.29 deg/sqrt(s) angle random walk), and a horizontal laser scanner
#: detecting poles (3 cm in range, 0.5 deg in bearing, 12 m).
ROAD_SENSOR = HorizontalSensor(sigma_v=0.02, sigma_vlat=0.01, sigma_omega=0.005, sigma_r=0.03,
                               sigma_beta=float(np.deg2rad(0.5)), max_range=12.0)



def interpolate_sam(sam_poses, odometry, sam_index):
    """Scan-rate poses from SAM poses: pose ``k`` = SAM pose ``j`` (the latest at or before
    ``k``) composed with the odometry increment from step ``sam_index[j]`` to ``k``
    (``odometry``: ``(T, 3)`` dead-reckoned scan-rate poses). At the SAM steps this is the
    SAM pose exactly, so a sub-grid anchored there moves with it."""
    T = odometry.shape[0]
    j = np.searchsorted(np.asarray(sam_index), np.arange(T), side="right") - 1
    inc = between(odometry[np.asarray(sam_index)[j]], odometry)
    return compose(sam_poses[j], inc)


def simulate_csam(key, true_poses, dt: float, sam_every: int, landmarks,
                  sensor: HorizontalSensor = HorizontalSensor()) -> CsamRun:
    """Simulate the horizontal sensors of P and Q on their true drives and solve C-SAM.

    ``true_poses``: per vehicle ``(T, 3)`` true world poses at the scan rate (``dt``, s);
    a SAM pose every ``sam_every`` scans. Builds the vehicles' own SAM problems
    (:func:`jaxsam.horizontal.csam.vehicle_problem`) and the joint C-SAM problem with anchors
    and rendezvous (:func:`jaxsam.horizontal.csam.joint_problem`) from the public
    :mod:`jaxsam.simulation.two_vehicles` containers, and solves them (LM).
    """
    from ..horizontal.csam import anchor_from_rendezvous, dead_reckoning, joint_problem, vehicle_problem
    from ..horizontal.observation import cartesian_observation, range_bearing
    from ..horizontal.problem import dof
    from ..horizontal.solver import solve
    from .two_vehicles import Layout, Scenario, TwoVehicleData

    r = int(sam_every)
    true_poses = [jnp.asarray(p, dtype=float) for p in true_poses]
    T = true_poses[0].shape[0]
    sam_index = np.arange(0, T, r)
    Ts = sam_index.size
    if Ts < 3:
        raise ValueError(f"simulate_csam: {T} scans give only {Ts} SAM poses (need >= 3)")
    landmarks = jnp.asarray(landmarks, dtype=float)
    dt_sam = r * dt
    k_odo, k_lm, k_rdv = jax.random.split(key, 3)
    motion_sigma = jnp.array([sensor.sigma_v, sensor.sigma_vlat, sensor.sigma_omega])

    local, odo, controls, truth_sam = [], [], [], []
    for v, kv in enumerate(jax.random.split(k_odo, 2)):
        loc = between(true_poses[v][:1], true_poses[v])
        u_true = between(loc[:-1], loc[1:]) / dt  # straight drive: exact eq. 4 inverse
        u = u_true + jax.random.normal(kv, u_true.shape) * motion_sigma[None, :] * np.sqrt(r)
        local.append(loc)
        odo.append(dead_reckoning(u, dt))
        controls.append(u[:(Ts - 1) * r].reshape(Ts - 1, r, 3).mean(1))
        truth_sam.append(true_poses[v][sam_index])

    obs_pose, obs_lm, obs_r, obs_b = [], [], [], []
    for v, kv in enumerate(jax.random.split(k_lm, 2)):
        rng, brg = jax.vmap(lambda x: range_bearing(x, landmarks))(truth_sam[v])  # (Ts, L)
        vis = (rng <= sensor.max_range) & (jnp.abs(brg) <= 0.5 * sensor.fov) & (rng > 0.3)
        p_i, l_i = np.nonzero(np.asarray(vis))
        kr, kb = jax.random.split(kv)
        obs_pose.append(p_i.astype(np.int32))
        obs_lm.append(l_i.astype(np.int32))
        obs_r.append(rng[p_i, l_i] + sensor.sigma_r * jax.random.normal(kr, (p_i.size,)))
        obs_b.append(brg[p_i, l_i] + sensor.sigma_beta * jax.random.normal(kb, (p_i.size,)))

    d_pq = jnp.hypot(truth_sam[0][:, 0] - truth_sam[1][:, 0], truth_sam[0][:, 1] - truth_sam[1][:, 1])
    times = np.nonzero(np.asarray(d_pq <= sensor.rendezvous_range))[0]
    times = times[times > 0]
    if times.size == 0:
        raise ValueError("simulate_csam: the vehicles never come within rendezvous range")
    if times.size > sensor.max_rendezvous:
        times = times[np.round(np.linspace(0, times.size - 1, sensor.max_rendezvous)).astype(int)]
    rp, bp = range_bearing(truth_sam[0][times], truth_sam[1][times][:, :2])
    rq, bq = range_bearing(truth_sam[1][times], truth_sam[0][times][:, :2])
    kr, kb = jax.random.split(k_rdv)
    rdv_r = jnp.stack([rp, rq]) + sensor.sigma_r * jax.random.normal(kr, (2, times.size))
    rdv_b = jnp.stack([bp, bq]) + sensor.sigma_beta * jax.random.normal(kb, (2, times.size))

    sc = Scenario(num_steps=Ts, dt=dt_sam, num_landmarks=int(landmarks.shape[0]),
                  sigma_v=sensor.sigma_v, sigma_vlat=sensor.sigma_vlat, sigma_omega=sensor.sigma_omega,
                  sigma_r=sensor.sigma_r, sigma_beta=sensor.sigma_beta, max_range=sensor.max_range,
                  fov=sensor.fov, rendezvous_range=sensor.rendezvous_range,
                  max_rendezvous=sensor.max_rendezvous, slip_vehicle=-1)
    layout = Layout(controls=jnp.stack(controls), nominal=jnp.stack(truth_sam), landmarks=landmarks,
                    obs_pose=tuple(obs_pose), obs_landmark=tuple(obs_lm),
                    rdv_time=times.astype(np.int32), slip_mask=jnp.zeros((2, Ts - 1)))
    true_align = between(true_poses[0][0], true_poses[1][0])
    data = TwoVehicleData(controls=jnp.stack(controls), obs_range=tuple(obs_r), obs_bearing=tuple(obs_b),
                          rdv_range=rdv_r, rdv_bearing=rdv_b,
                          truth_world=jnp.stack(truth_sam), truth_local=jnp.stack([l[sam_index] for l in local]),
                          start_Q=true_align)

    info = {"sam_poses_per_vehicle": int(Ts), "sam_dt_s": float(dt_sam),
            "landmark_observations": [int(o.size) for o in obs_pose],
            "rendezvous_times_s": (times * dt_sam).tolist(), "landmarks": int(landmarks.shape[0])}
    own = []
    for v in range(2):
        cp = vehicle_problem(sc, layout, data, v)
        sol = solve(cp.problem, cp.init)
        own.append(interpolate_sam(sol.values.poses, odo[v], sam_index))
        info[f"own_sam_{'PQ'[v]}"] = {"iterations": int(sol.iterations), "status": int(sol.status),
                                     "chi2": float(sol.cost), "dof": int(dof(cp.problem))}
    cp = joint_problem(sc, layout, data)
    t0 = time.perf_counter()
    sol = jax.block_until_ready(solve(cp.problem, cp.init))
    solve_s = time.perf_counter() - t0
    poses = sol.values.poses
    joint = (interpolate_sam(poses[cp.pose_slices[0]], odo[0], sam_index),
             interpolate_sam(poses[cp.pose_slices[1]], odo[1], sam_index))
    alignment = poses[cp.anchors[1]]
    z_pq = cartesian_observation(rdv_r[0, 0], rdv_b[0, 0])
    z_qp = cartesian_observation(rdv_r[1, 0], rdv_b[1, 0])
    first = anchor_from_rendezvous(own[0][sam_index[times[0]]], own[1][sam_index[times[0]]], z_pq, z_qp)

    def rmse_xy(a, b):
        return float(np.sqrt(np.mean(np.sum((np.asarray(a)[:, :2] - np.asarray(b)[:, :2]) ** 2, -1))))

    def rmse_psi(a, b):
        return float(np.degrees(np.sqrt(np.mean(np.asarray(wrap_angle(a[:, 2] - b[:, 2])) ** 2))))

    align_err = lambda a: np.concatenate([np.asarray(a[:2] - true_align[:2]),
                                          [np.degrees(float(wrap_angle(a[2] - true_align[2])))]]).tolist()
    info.update({
        "joint_iterations": int(sol.iterations), "joint_status": int(sol.status),
        "joint_chi2": float(sol.cost), "joint_dof": int(dof(cp.problem)),
        "joint_initial_chi2": float(sol.initial_cost),
        "joint_solve_s": solve_s,
        "pose_rmse_m": {"P_own": rmse_xy(own[0], local[0]), "Q_own": rmse_xy(own[1], local[1]),
                        "P_joint": rmse_xy(joint[0], local[0]), "Q_joint": rmse_xy(joint[1], local[1]),
                        "P_odometry": rmse_xy(odo[0], local[0]), "Q_odometry": rmse_xy(odo[1], local[1])},
        "heading_rmse_deg": {"P_own": rmse_psi(own[0], local[0]), "Q_own": rmse_psi(own[1], local[1]),
                             "P_joint": rmse_psi(joint[0], local[0]), "Q_joint": rmse_psi(joint[1], local[1])},
        "alignment_error_xy_m_psi_deg": align_err(alignment),
        "alignment_first_rendezvous_error_xy_m_psi_deg": align_err(first),
    })
    return CsamRun(sam_index, tuple(own), joint, alignment, first, sol.values.points,
                   np.asarray(cp.landmark_ids), tuple(local), true_align, info)


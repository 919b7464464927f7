"""Traversability maps from tilted laser scans (paper section IV.A, Fig. 10, 14, 18).

``jaxsam traversability [--scenario curb] --out DIR``

Two vehicles, P and Q, drive along a 2.5D world (default: the curb road of Fig. 18-19, an
asphalt road with gently undulating surface, a 0.12 m sidewalk curb on the left and gravel
on the right). The vertical simulation (:mod:`jaxsam.simulation.vertical`: suspended body,
two tilted lasers, IMU, odometry) gives each vehicle's true motion; each laser's full
181-beam scans are ray-cast on the terrain (:mod:`jaxsam.simulation.scans`), and their
centre beams feed the vertical EKF (:mod:`jaxsam.vertical`).

Full poses ``[x, y, psi, z, pitch]`` for the grids:

- ``x, y, psi`` from SAM (:func:`simulate_csam`): a SAM pose every ``--sam-dt`` s (20
  scans); scan poses in between are the SAM pose composed with the scan-rate odometry since
  it. The horizontal sensors (wheel odometry and gyro, a pole-detecting horizontal laser:
  :data:`ROAD_SENSOR`) see point landmarks (roadside poles beyond the lasers' swath, or the
  posts of the posts world), and the vehicles measure each other at rendezvous. Each vehicle
  first solves its own SAM (:func:`jaxsam.horizontal.csam.vehicle_problem`) and builds its
  sub-grids with those poses, every sub-grid anchored to a SAM pose; then the joint C-SAM
  problem (:func:`jaxsam.horizontal.csam.joint_problem`: anchors, shared landmarks,
  rendezvous) is solved and every sub-grid is drawn at its anchor's re-solved estimate (the
  grids move; their contents are not rebuilt). P's frame is its start pose, placed in the
  terrain frame at P's true start (the map datum).
- ``z, pitch`` from one of: the vertical EKF (``ekf``, the headline numbers), the
  flat-ground assumption (``flat``: level vehicle at the start height), the IMU-only
  baseline (``imu``), or the truth (``truth``: true x, y, psi too, for reference).

Per source: sub-grids (:func:`jaxsam.grids.scans_to_subgrids`), the merged map, and cell
metrics against the ground-truth terrain. Q's sub-grids (EKF z and pitch, own-SAM poses in
Q's own frame) are drawn in P's frame through the C-SAM estimate of Q's anchors and of the
alignment (anchor_Q), and compared with P's own map.

Metrics (``metrics.json``), cells of the merged map (0.1 m) that the lasers saw (a point
from the true poses fell in them):

- ``obstacle_precision``: predicted obstacle cells with a true obstacle within one cell;
- ``obstacle_recall``: true obstacle cells with a predicted obstacle within one cell
  (a true obstacle cell holds a terrain node whose height step to a neighbour node
  exceeds ``step_height`` (:func:`jaxsam.simulation.terrain.obstacle_mask`), or where the
  ground is steeper than ``max_slope`` over a height range of ``step_height``);
- ``traversable_accuracy``: cells where "predicted traversable" equals "truly
  traversable" (neither obstacle nor rough; rough = RMS of the terrain's high-pass
  residual over the cell above 4 mm);
- ``shared_map_cell_agreement``: same class in Q's map (in P's frame) and P's own map,
  over cells both know;
- ``scans_per_s``: split-and-merge throughput on this run's 181-point scans, after compile
  (wall clock; ``split_merge.scans_per_cpu_s`` per second of CPU time, which other jobs
  on a shared machine do not distort).

Extras: the same with the strict (zero-tolerance) cell match, for each pose source
(``*_flat``, ``*_imu``, ``*_truth``); ``csam`` (solver figures, pose and alignment
errors); ``resolve`` (how far the re-solve moved P's sub-grids, the map before / after it
and rebuilt from the joint poses); ``shared_map_cell_agreement_before_resolve`` (Q's own
anchors and the first rendezvous' alignment); timings.
"""

from __future__ import annotations

import os
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import grids as G
from ..geometry import between, compose, wrap_angle
from ..simulation import terrain as tr
from ..simulation.scans import simulate_scans
from ._common import Timer, log, out_dir, save_figure, write_metrics

SCENARIOS = ("curb", "corridor", "posts", "ditch", "rough")
SOURCES = ("ekf", "flat", "imu", "truth")


def add_arguments(p) -> None:
    p.add_argument("--scenario", choices=SCENARIOS, default="curb",
                   help="world: curb road (Fig. 18), corridor (Fig. 14), posts and trees, a ditch "
                        "beside the road, rough ground (default curb)")
    p.add_argument("--out", default="jaxsam-traversability", help="output folder")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float, default=50.0, help="drive duration (s)")
    p.add_argument("--dt", type=float, default=0.05, help="scan / filter period (s)")
    p.add_argument("--speed", type=float, default=0.5, help="cruise speed (m/s)")
    p.add_argument("--beams", type=int, default=181, help="beams per scan over 180 deg")
    p.add_argument("--undulation", type=float, default=0.015,
                   help="std of the road's long-wave height undulation (m)")
    p.add_argument("--sam-dt", type=float, default=1.0,
                   help="time between SAM poses (s); scans in between are placed by odometry")
    p.add_argument("--bench-batch", type=int, default=4096,
                   help="scans per timed split-and-merge call (scans_per_s)")


# --------------------------------------------------------------------------- worlds
EXTENT = (-2.0, 40.0, -8.0, 8.0)
RES = 0.05


def make_terrain(key, scenario: str, undulation: float):
    """The world's terrain and its point landmarks (``(L, 2)`` post centres, or ``None``)."""
    k1, k2 = jax.random.split(key)
    landmarks = None
    base = tr.flat(EXTENT, RES)
    if undulation > 0:
        base = tr.rough(k2, EXTENT, RES, sigma=undulation, correlation_length=1.5)
    if scenario == "curb":
        world = tr.curb_road(k1, EXTENT, RES)
    elif scenario == "corridor":
        world = tr.corridor((EXTENT[0], EXTENT[1], EXTENT[2], EXTENT[3]), RES)
    elif scenario == "posts":
        rng = np.random.default_rng(int(jax.random.randint(k1, (), 0, 2 ** 30)))
        n = 14
        centres = np.stack([rng.uniform(4, 36, n), rng.choice([-1, 1], n) * rng.uniform(1.2, 4.0, n)], 1)
        world = tr.posts_and_trees(centres, rng.uniform(0.05, 0.2, n), rng.uniform(0.5, 2.0, n),
                                   EXTENT, RES)
        landmarks = centres
    elif scenario == "ditch":
        # A ditch along the road's right edge (the vehicle drives beside it, not into it).
        world = tr.ditch((4.0, -2.0), (36.0, -2.0), width=0.8, depth=0.3, extent=EXTENT,
                         resolution=RES)
    elif scenario == "rough":
        world = tr.rough(k1, EXTENT, RES, sigma=0.02, correlation_length=0.3)
    else:
        raise ValueError(f"unknown scenario {scenario!r}; choose from {SCENARIOS}")
    terrain = tr.combine(world, base) if undulation > 0 and scenario != "rough" else world
    return terrain, landmarks


# --------------------------------------------------------------------------- ground truth
def _cells_of_nodes(terrain: tr.Terrain, ms: G.MapSpec, values, reduce="any"):
    xs, ys = (np.asarray(v) for v in tr.node_coordinates(terrain))
    i = np.floor((xs - ms.x0) / ms.cell).astype(int)
    j = np.floor((ys - ms.y0) / ms.cell).astype(int)
    I, J = np.meshgrid(i, j, indexing="ij")
    ok = (I >= 0) & (I < ms.nx) & (J >= 0) & (J < ms.ny)
    out = np.zeros((ms.nx, ms.ny))
    cnt = np.zeros((ms.nx, ms.ny))
    v = np.asarray(values, dtype=float)
    np.add.at(out, (I[ok], J[ok]), v[ok])
    np.add.at(cnt, (I[ok], J[ok]), 1.0)
    return out, cnt


def ground_truth(terrain: tr.Terrain, ms: G.MapSpec, step_height: float, max_slope: float,
                 rough_rms: float = 0.004):
    """True class per map cell (TRAVERSABLE / ROUGH / OBSTACLE), from the terrain nodes.

    Obstacle nodes: a height step to a neighbour node above ``step_height``
    (:func:`jaxsam.simulation.terrain.obstacle_mask`), or ground steeper than ``max_slope``
    (rad) whose height range within 0.35 m reaches ``step_height`` (a ditch wall).
    """
    h = np.asarray(terrain.heights)

    def box(a, k, fn=np.mean):
        pad = np.pad(a, k // 2, mode="edge")
        return fn(np.lib.stride_tricks.sliding_window_view(pad, (k, k)), axis=(-1, -2))

    gx, gy = np.gradient(h, float(terrain.resolution))
    steep = np.hypot(gx, gy) >= np.tan(max_slope)
    tall = box(h, 7, np.max) - box(h, 7, np.min) >= step_height
    obst_nodes = np.asarray(tr.obstacle_mask(terrain, step_height)) | (steep & tall)
    obst, _ = _cells_of_nodes(terrain, ms, obst_nodes)

    # High-pass residual (height minus its 0.25 m local mean), RMS over 0.35 m around a node.
    rms_node = np.sqrt(box((h - box(h, 5)) ** 2, 7))
    # Steps leak into the residual of their neighbours: no roughness within 0.25 m of one.
    near_step = box(obst_nodes.astype(float), 11) > 0
    rms_node = np.where(near_step, 0.0, rms_node)
    sq, cnt = _cells_of_nodes(terrain, ms, rms_node)
    rms = sq / np.maximum(cnt, 1)
    cls = np.full((ms.nx, ms.ny), G.TRAVERSABLE)
    cls[rms > rough_rms] = G.ROUGH
    cls[obst > 0] = G.OBSTACLE
    return cls


def observed_cells(points, valid, ms: G.MapSpec):
    """Map cells holding at least one point (``(..., 3)`` world points)."""
    p = np.asarray(points).reshape(-1, 3)[np.asarray(valid).reshape(-1)]
    i = np.floor((p[:, 0] - ms.x0) / ms.cell).astype(int)
    j = np.floor((p[:, 1] - ms.y0) / ms.cell).astype(int)
    ok = (i >= 0) & (i < ms.nx) & (j >= 0) & (j < ms.ny)
    m = np.zeros((ms.nx, ms.ny), bool)
    m[i[ok], j[ok]] = True
    return m


def _dilate(mask, r=1):
    out = mask.copy()
    p = np.pad(mask, r)
    for di in range(-r, r + 1):
        for dj in range(-r, r + 1):
            out |= p[r + di:r + di + mask.shape[0], r + dj:r + dj + mask.shape[1]]
    return out


def map_metrics(pred, truth, observed, tol=1):
    """Cell metrics of a predicted class layer against the true classes (see module)."""
    pred = np.asarray(pred)
    known = observed & (pred != G.UNKNOWN)
    p_obs = known & (pred == G.OBSTACLE)
    t_obs = observed & (truth == G.OBSTACLE)
    near_t = _dilate(t_obs, tol) if tol else t_obs
    near_p = _dilate(p_obs, tol) if tol else p_obs
    precision = float((p_obs & near_t).sum() / max(p_obs.sum(), 1)) if p_obs.any() else float("nan")
    recall = float((t_obs & near_p).sum() / max(t_obs.sum(), 1)) if t_obs.any() else float("nan")
    trav_ok = (pred == G.TRAVERSABLE) == (truth == G.TRAVERSABLE)
    return {
        "obstacle_precision": precision,
        "obstacle_recall": recall,
        "traversable_accuracy": float(trav_ok[known].mean()) if known.any() else float("nan"),
        "class_accuracy": float((pred == truth)[known].mean()) if known.any() else float("nan"),
        "n_cells": int(known.sum()),
        "n_true_obstacle_cells": int(t_obs.sum()),
        "n_pred_obstacle_cells": int(p_obs.sum()),
    }


# --------------------------------------------------------------------------- vehicles
def pivot_pose(vehicle, x_front, z_front, theta_r, theta_s, y):
    """Full pose of the body pivot (mid-wheelbase on the wheel line) from the vertical states;
    the lasers' offsets are given from this point (see :func:`mounts_for`)."""
    b = float(vehicle.wheel_dist)
    alpha = theta_r - theta_s
    x = x_front - 0.5 * b * jnp.cos(alpha)
    z = z_front + 0.5 * b * jnp.sin(alpha)
    T = x.shape[0]
    return jnp.stack([x, jnp.full(T, y), jnp.zeros(T), z, theta_r], -1)


def mounts_for(vehicle, beams: int):
    """:class:`jaxsam.grids.LaserMount` of each of the vehicle's lasers, offsets from the pivot."""
    b = float(vehicle.wheel_dist)
    angles = np.deg2rad(np.linspace(-90.0, 90.0, beams))
    return tuple(G.LaserMount(offset=(0.5 * b + m[0], 0.0, m[1]), tilt=float(t), angles=angles,
                              max_range=8.0)
                 for m, t in zip(np.asarray(vehicle.laser_mount), np.asarray(vehicle.laser_tilt)))


def simulate_vehicles(key, terrain, vehicle, drives, mounts):
    """For each drive: true full poses, each laser's scans, the full poses of every source
    (world frame; ``x, y, psi`` true here, replaced by the C-SAM estimate in :func:`run`)
    and their vertical errors. Compiled functions are shared by the drives."""
    from .. import vertical as V
    from ..simulation.vertical import simulate_drive

    sim_drive = jax.jit(lambda k, ter, dr: simulate_drive(k, ter, vehicle, dr), static_argnums=2)
    scan = jax.jit(simulate_scans)
    c = (mounts[0].n_beams - 1) // 2
    runs, cfgs = [], []
    for key_v, drive in zip(jax.random.split(key, len(drives)), drives):
        k_drive, k_scan = jax.random.split(key_v)
        truth, inputs = sim_drive(k_drive, terrain, drive)
        true_pose = pivot_pose(vehicle, truth.x_front, truth.z_front, truth.theta_r,
                               truth.theta_s, drive.y)
        keys = jax.random.split(k_scan, len(mounts))
        scans = [scan(k, terrain, true_pose, m) for k, m in zip(keys, mounts)]
        # The EKF sees the centre beams of the same scans (no return -> inf).
        centre = jnp.stack([jnp.where(sc.hit[:, c], sc.ranges[:, c], jnp.inf) for sc in scans], 1)
        inputs = inputs._replace(ranges=centre)
        z0 = float(tr.height_at(terrain, jnp.array([drive.x_start, drive.y])))
        prior = V.default_prior(vehicle, x_front=drive.x_start, z_front=z0)
        cfgs.append(V.config_for(inputs, vehicle, prior))
        runs.append((truth, inputs, true_pose, scans, prior, z0, drive))
    # One filter grid covering every drive, so that one compiled filter serves them all.
    lo = min(cf.grid_origin for cf in cfgs)
    hi = max(cf.grid_origin + cf.n_cells * cf.grid_resolution for cf in cfgs)
    res = cfgs[0].grid_resolution
    cfg = V.FilterConfig(grid_origin=lo, grid_resolution=res, n_cells=int(np.ceil((hi - lo) / res)))
    ekf = jax.jit(lambda i, pr: V.vertical_filter(V.NoiseParams(), i, vehicle, pr, cfg))
    imu_only = jax.jit(lambda i, pr: V.imu_only(i, vehicle, cfg, pr))

    results = []
    for truth, inputs, true_pose, scans, prior, z0, drive in runs:
        out = ekf(inputs, prior)
        imu = imu_only(inputs, prior)
        T = true_pose.shape[0]
        with_horizontal = lambda pose: pose.at[:, :3].set(true_pose[:, :3])
        zeros = jnp.zeros(T)
        poses = {
            "truth": true_pose,
            "ekf": with_horizontal(pivot_pose(vehicle, truth.x_front, out.z_front,
                                              out.mean[:, 0], out.mean[:, 2], drive.y)),
            "flat": with_horizontal(pivot_pose(vehicle, truth.x_front, jnp.full(T, z0), zeros,
                                               zeros, drive.y)),
            "imu": with_horizontal(pivot_pose(vehicle, truth.x_front, imu.z_front,
                                              jnp.where(jnp.isfinite(imu.pitch), imu.pitch, 0.0),
                                              zeros, drive.y)),
        }
        rmse = lambda a, b: float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2)))
        errors = {"pitch_rmse_deg": {k: float(np.degrees(rmse(v[:, 4], true_pose[:, 4])))
                                     for k, v in poses.items()},
                  "z_rmse_m": {k: rmse(v[:, 3], true_pose[:, 3]) for k, v in poses.items()}}
        results.append((true_pose, tuple(sc.ranges for sc in scans), poses, errors))
    return results


# --------------------------------------------------------------------------- C-SAM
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


def roadside_landmarks(key, x_range=(-2.0, 40.0), spacing=2.5, y_range=(8.2, 9.0)):
    """Point landmarks (lamp posts, signs) along both sides of the road, beyond the lasers'
    swath (``(L, 2)``, world frame, m)."""
    xs = np.arange(x_range[0], x_range[1] + 1e-9, spacing)
    k1, k2 = jax.random.split(key)
    side = np.where(np.arange(xs.size) % 2 == 0, 1.0, -1.0)
    y = side * np.asarray(jax.random.uniform(k1, (xs.size,), minval=y_range[0], maxval=y_range[1]))
    x = xs + np.asarray(jax.random.uniform(k2, (xs.size,), minval=-0.5, maxval=0.5)) * spacing
    return jnp.asarray(np.stack([x, y], 1))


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
    from ..simulation.two_vehicles import Layout, Scenario, TwoVehicleData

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
    with Timer() as t_solve:
        sol = jax.block_until_ready(solve(cp.problem, cp.init))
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
        "joint_solve_s": t_solve.s,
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


# --------------------------------------------------------------------------- figures
CMAP_COLORS = ["#d9d9d9", "#7fc97f", "#fdc086", "#e31a1c"]


def _data_xlim(observed, ms: G.MapSpec, margin: float = 1.0):
    """x range (m) of the cells the lasers saw, plus a margin (the full map if none)."""
    cols = np.nonzero(np.asarray(observed).any(axis=1))[0]
    if cols.size == 0:
        return ms.extent[0], ms.extent[1]
    lo = max(ms.extent[0], ms.x0 + cols[0] * ms.cell - margin)
    hi = min(ms.extent[1], ms.x0 + (cols[-1] + 1) * ms.cell + margin)
    short = (ms.extent[3] - ms.extent[2]) - (hi - lo)  # at least as wide as the map is tall
    if short > 0:
        lo, hi = lo - 0.5 * short, hi + 0.5 * short
        lo, hi = (ms.extent[0], hi + ms.extent[0] - lo) if lo < ms.extent[0] else (lo, hi)
        lo, hi = (lo - (hi - ms.extent[1]), ms.extent[1]) if hi > ms.extent[1] else (lo, hi)
    return max(lo, ms.extent[0]), hi


def plot_maps(panels, ms: G.MapSpec, path, xlim=None):
    """Class maps, one panel per ``(title, classes, outlines or None[, features])``, in two
    columns, with the classes' legend."""
    import textwrap

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Polygon

    cmap = ListedColormap(CMAP_COLORS)
    xlim = (ms.extent[0], ms.extent[1]) if xlim is None else xlim
    ylim = (ms.extent[2], ms.extent[3])
    ncol = 2 if len(panels) > 1 else 1
    nrow = int(np.ceil(len(panels) / ncol))
    w = 7.0
    h = 0.86 * w * (ylim[1] - ylim[0]) / (xlim[1] - xlim[0]) + 1.1
    fig, axes = plt.subplots(nrow, ncol, figsize=(w * ncol + 0.6, h * nrow + 0.7), squeeze=False)
    has_feat = has_box = False
    for ax, (title, cls, boxes, *feat) in zip(axes.ravel(), panels):
        ax.imshow(np.asarray(cls).T, origin="lower", extent=ms.extent, cmap=cmap, vmin=-0.5,
                  vmax=3.5, interpolation="nearest", aspect="equal")
        if feat and feat[0] is not None and np.any(np.asarray(feat[0]) >= 0):
            i, j = np.nonzero(np.asarray(feat[0]) >= 0)  # Features layer: cells with a landmark
            ax.plot(ms.x0 + (i + 0.5) * ms.cell, ms.y0 + (j + 0.5) * ms.cell, "o", mfc="none",
                    mec="#2b2bd6", ms=9, mew=1.2)
            has_feat = True
        for poly in boxes or ():
            ax.add_patch(Polygon(poly, closed=True, fill=False, lw=0.7, ec="#222222", alpha=0.7))
            has_box = True
        ax.set_xlim(*xlim)
        ax.set_ylim(*ylim)
        ax.set_title("\n".join(textwrap.wrap(title, 80)), fontsize=9)
        ax.set_ylabel("y (m)")
        ax.set_xlabel("x (m)")
    for ax in axes.ravel()[len(panels):]:
        ax.axis("off")
    handles = [Patch(facecolor=c, edgecolor="k", lw=0.4, label=n) for c, n in zip(CMAP_COLORS, G.CLASS_NAMES)]
    if has_box:
        handles.append(Patch(fill=False, edgecolor="#222222", label="sub-grid world (at its anchor)"))
    if has_feat:
        handles.append(Line2D([], [], ls="", marker="o", mfc="none", mec="#2b2bd6", ms=9, mew=1.2,
                              label="SAM landmark estimate (Features layer)"))
    fig.legend(handles=handles, loc="upper center", ncol=len(handles), fontsize=9, frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.5 / (h * nrow + 0.7)))
    save_figure(fig, path)
    plt.close(fig)


def plot_z(z, ms: G.MapSpec, path, title, xlim=None):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xlim = (ms.extent[0], ms.extent[1]) if xlim is None else xlim
    fig, ax = plt.subplots(figsize=(10, 10 * (ms.extent[3] - ms.extent[2]) / (xlim[1] - xlim[0]) * 0.8 + 1))
    im = ax.imshow(np.asarray(z).T, origin="lower", extent=ms.extent, cmap="terrain",
                   interpolation="nearest", aspect="equal")
    fig.colorbar(im, ax=ax, label="z (m)", shrink=0.8)
    ax.set_xlim(*xlim)
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def subgrid_polygons(anchors, spec: G.GridSpec):
    x0, x1, y0, y1 = spec.extent
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    out = []
    for a in np.asarray(anchors):
        if not np.all(np.isfinite(a)):
            continue
        c, s = np.cos(a[2]), np.sin(a[2])
        out.append(np.stack([a[0] + c * corners[:, 0] - s * corners[:, 1],
                             a[1] + s * corners[:, 0] + c * corners[:, 1]], 1))
    return out


# --------------------------------------------------------------------------- run
def split_merge_rate(points2d, valid, batch: int) -> dict:
    """Scans per second of split-and-merge on this run's cross-sections (after compile)."""
    n = points2d.shape[0]
    reps = int(np.ceil(batch / n))
    P = jnp.tile(points2d, (reps, 1, 1))[:batch]
    V = jnp.tile(valid, (reps, 1))[:batch]
    fn = jax.jit(G.split_and_merge_batch)
    cfg = G.SplitMergeConfig()
    with Timer() as tc:
        jax.block_until_ready(fn(P, V, cfg))
    best, best_cpu = np.inf, np.inf
    for _ in range(3):
        c0 = time.process_time()
        with Timer() as t:
            jax.block_until_ready(fn(P, V, cfg))
        best, best_cpu = min(best, t.s), min(best_cpu, time.process_time() - c0)
    return {"scans_per_s": batch / best, "scans_per_cpu_s": batch / best_cpu,
            "split_merge_batch": int(P.shape[0]), "split_merge_compile_s": tc.s,
            "points_per_scan": int(P.shape[1]), "load_average_1min": os.getloadavg()[0]}


def run(args) -> int:
    from ..geometry import transform_point
    from ..simulation.vertical import DriveConfig
    from ..vertical import Vehicle

    t_start = time.perf_counter()
    out = out_dir(args.out)
    key = jax.random.PRNGKey(args.seed)
    k_ter, k_sim, k_lm, k_sam = jax.random.split(key, 4)
    if not (args.dt > 0 and args.sam_dt >= args.dt and args.duration > 0):
        raise ValueError(f"traversability: need dt > 0, sam-dt >= dt and duration > 0, got dt={args.dt}, "
                         f"sam-dt={args.sam_dt}, duration={args.duration}")
    sam_every = int(round(args.sam_dt / args.dt))
    log(f"traversability: scenario {args.scenario}, {args.duration:g} s at {args.speed:g} m/s, "
        f"dt {args.dt:g} s, {args.beams} beams, a SAM pose every {sam_every} scans")
    terrain, landmarks = make_terrain(k_ter, args.scenario, args.undulation)
    if landmarks is None:
        landmarks = roadside_landmarks(k_lm)
    vehicle = Vehicle()
    mounts = mounts_for(vehicle, args.beams)
    drive_p = DriveConfig(duration=args.duration, dt=args.dt, speed=args.speed, y=0.0)
    drive_q = DriveConfig(duration=args.duration, dt=args.dt, speed=args.speed, x_start=1.5, y=-0.7)

    with Timer() as t_sim:
        sim_p, sim_q = simulate_vehicles(k_sim, terrain, vehicle, (drive_p, drive_q), mounts)
    true_p, ranges_p, poses_p, vert_p = sim_p
    true_q, ranges_q, poses_q, _ = sim_q
    T = true_p.shape[0]
    log(f"simulated 2 vehicles x {T} steps x {len(mounts)} lasers in {t_sim.s:.1f} s; "
        f"pitch RMSE (deg) {vert_p['pitch_rmse_deg']}")

    # Horizontal: own SAM of each vehicle, then the joint C-SAM (anchors, rendezvous).
    with Timer() as t_sam:
        cs = simulate_csam(k_sam, [true_p[:, :3], true_q[:, :3]], args.dt, sam_every, landmarks,
                           ROAD_SENSOR)
    log(f"C-SAM: {cs.info['sam_poses_per_vehicle']} SAM poses per vehicle, pose RMSE (m) "
        f"{ {k: round(v, 3) for k, v in cs.info['pose_rmse_m'].items()} }, alignment error "
        f"{np.round(cs.info['alignment_error_xy_m_psi_deg'], 3).tolist()} (m, m, deg) in {t_sam.s:.1f} s")
    # P's frame is its start pose; it is placed in the terrain frame at P's true start (the
    # map datum). Q's data stay in Q's frame; C-SAM's alignment brings them into P's frame.
    datum = true_p[0, :3]
    in_world = lambda xy: compose(jnp.broadcast_to(datum, xy.shape), xy)
    with_xy = lambda pose, xy: pose.at[:, :3].set(xy)
    anchor_steps = jnp.zeros(T, bool).at[cs.sam_index].set(True)
    est_p = {src: with_xy(poses_p[src], in_world(cs.own[0])) if src != "truth" else poses_p[src]
             for src in SOURCES}  # online: P's own SAM
    resolved_p = {src: with_xy(poses_p[src], in_world(cs.joint[0])) if src != "truth" else poses_p[src]
                  for src in SOURCES}  # after the joint C-SAM re-solve

    tcfg = G.TraversabilityConfig()
    spec = G.GridSpec(cell=0.1, nx=100, ny=120, x0=-2.0, y0=-6.0, keep_box=(-1.0, 4.0, -2.0, 2.0),
                      max_grids=16)
    ms = G.MapSpec(x0=EXTENT[0], y0=-9.5, cell=0.1, nx=int((EXTENT[1] - EXTENT[0]) / 0.1), ny=190)
    pipeline = jax.jit(G.scans_to_subgrids)
    merge = jax.jit(G.merge_subgrids)
    lm_world = transform_point(jnp.broadcast_to(datum, (cs.landmarks.shape[0], 3)), cs.landmarks)

    truth_cls = ground_truth(terrain, ms, float(tcfg.step_height), float(tcfg.max_slope))
    obs_pts = [jax.vmap(G.scan_points, in_axes=(0, 0, None))(r, true_p, m) for r, m in zip(ranges_p, mounts)]
    observed = np.zeros((ms.nx, ms.ny), bool)
    for pts, v in obs_pts:
        observed |= observed_cells(pts, v, ms)

    def build(poses, ranges):
        return jax.block_until_ready(pipeline(poses, ranges, mounts, spec, G.SplitMergeConfig(), tcfg,
                                              anchor_steps))

    maps, grids_of, metrics_of, timing = {}, {}, {}, {}
    for src in SOURCES:
        with Timer() as tg:
            grids = build(est_p[src], ranges_p)
        # Sub-grids are drawn at their anchors' re-solved (joint C-SAM) estimates.
        m = merge(grids, spec, G.anchor_poses(grids, resolved_p[src]), ms, tcfg, lm_world)
        maps[src], grids_of[src] = m, grids
        metrics_of[src] = map_metrics(m.classes, truth_cls, observed)
        metrics_of[src]["strict"] = map_metrics(m.classes, truth_cls, observed, tol=0)
        metrics_of[src]["n_subgrids"] = int(np.sum(np.asarray(grids.anchor_index) >= 0))
        metrics_of[src]["dropped_points"] = int(grids.dropped)
        timing[src] = tg.s
        log(f"{src:5s}: precision {metrics_of[src]['obstacle_precision']:.3f}  recall "
            f"{metrics_of[src]['obstacle_recall']:.3f}  traversable acc "
            f"{metrics_of[src]['traversable_accuracy']:.3f}  ({tg.s:.1f} s)")

    # Sub-grids move when C-SAM re-solves: P's grids at the own-SAM anchors (before) and at
    # the joint anchors (after), and rebuilt from scratch with the joint poses (reference).
    grids_p = grids_of["ekf"]
    anchors_before = G.anchor_poses(grids_p, est_p["ekf"])
    anchors_after = G.anchor_poses(grids_p, resolved_p["ekf"])
    before = merge(grids_p, spec, anchors_before, ms, tcfg)
    rebuilt_grids = build(resolved_p["ekf"], ranges_p)
    rebuilt = merge(rebuilt_grids, spec, G.anchor_poses(rebuilt_grids, resolved_p["ekf"]), ms, tcfg)
    used = np.asarray(grids_p.anchor_index) >= 0
    shift = np.asarray(anchors_after - anchors_before)[used]
    true_anchor = np.asarray(true_p)[np.asarray(grids_p.anchor_index)[used]]
    anchor_err = lambda a: float(np.sqrt(np.mean(np.sum((np.asarray(a)[used, :2] - true_anchor[:, :2]) ** 2, -1))))
    resolve = {
        "anchor_steps_are_sam_poses": bool(np.all(np.isin(np.asarray(grids_p.anchor_index)[used], cs.sam_index))),
        "anchor_shift_m_mean": float(np.mean(np.hypot(shift[:, 0], shift[:, 1]))),
        "anchor_shift_m_max": float(np.max(np.hypot(shift[:, 0], shift[:, 1]))),
        "anchor_shift_deg_max": float(np.degrees(np.max(np.abs(np.asarray(wrap_angle(shift[:, 2])))))),
        "anchor_rmse_m_before": anchor_err(anchors_before), "anchor_rmse_m_after": anchor_err(anchors_after),
        "cells_changed_by_resolve": int(np.sum(np.asarray(before.classes) != np.asarray(maps["ekf"].classes))),
        "before": map_metrics(before.classes, truth_cls, observed),
        "after": {k: metrics_of["ekf"][k] for k in ("obstacle_precision", "obstacle_recall",
                                                    "traversable_accuracy", "n_cells")},
        "rebuilt_from_joint_poses": map_metrics(rebuilt.classes, truth_cls, observed),
        "moved_vs_rebuilt_cell_agreement": float(G.cell_agreement(maps["ekf"].classes, rebuilt.classes)[0]),
    }
    log(f"re-solve moved P's {int(used.sum())} sub-grids by {resolve['anchor_shift_m_mean'] * 100:.1f} cm "
        f"on average (max {resolve['anchor_shift_m_max'] * 100:.1f} cm); anchor RMSE "
        f"{resolve['anchor_rmse_m_before'] * 100:.1f} -> {resolve['anchor_rmse_m_after'] * 100:.1f} cm")

    # Q maps in its own frame with its own SAM poses; its sub-grids are drawn in P's frame
    # through C-SAM: anchors at the joint estimate, composed with the estimated alignment.
    ekf_q_own = with_xy(poses_q["ekf"], cs.own[1])
    grids_q = build(ekf_q_own, ranges_q)
    anchors_q = G.anchors_in_frame(G.anchor_poses(grids_q, with_xy(poses_q["ekf"], cs.joint[1])),
                                   compose(datum, cs.alignment))
    shared = merge(grids_q, spec, anchors_q, ms, tcfg)
    agreement, n_agree = G.cell_agreement(maps["ekf"].classes, shared.classes)
    shared_metrics = map_metrics(shared.classes, truth_cls, observed)
    # Before sharing the solve: Q's own anchors and the alignment of the first rendezvous.
    anchors_q0 = G.anchors_in_frame(G.anchor_poses(grids_q, ekf_q_own), compose(datum, cs.alignment_first_rdv))
    shared0 = merge(grids_q, spec, anchors_q0, ms, tcfg)
    agreement0, _ = G.cell_agreement(before.classes, shared0.classes)
    log(f"shared map: agreement {float(agreement):.3f} over {int(n_agree)} cells (first-rendezvous "
        f"alignment, before the joint solve: {float(agreement0):.3f})")

    # Throughput of the line extraction on this run's scans.
    pts0, v0 = obs_pts[0]
    sec = jax.vmap(G.cross_section)(pts0, true_p)
    rate = split_merge_rate(sec, v0, args.bench_batch)
    log(f"split-and-merge: {rate['scans_per_s']:.0f} scans/s ({rate['scans_per_cpu_s']:.0f} per "
        f"CPU-s) of {rate['points_per_scan']} points")

    e = metrics_of["ekf"]
    metrics = {
        "obstacle_precision": e["obstacle_precision"],
        "obstacle_recall": e["obstacle_recall"],
        "traversable_accuracy": e["traversable_accuracy"],
        "shared_map_cell_agreement": float(agreement),
        "scans_per_s": rate["scans_per_s"],
        "scenario": args.scenario,
        "pose_sources": metrics_of,
        "shared_map_cells": int(n_agree),
        "shared_map_vs_truth": shared_metrics,
        "shared_map_cell_agreement_before_resolve": float(agreement0),
        "csam": cs.info,
        "resolve": resolve,
        "vertical_pose_errors_P": vert_p,
        "feature_cells": int(np.sum(np.asarray(maps["ekf"].features) >= 0)),
        "steps": int(T),
        "sam_every_scans": sam_every,
        "lasers": len(mounts),
        "beams": int(args.beams),
        "grid_build_s": timing,
        "split_merge": rate,
        "total_s": time.perf_counter() - t_start,
    }
    for src in ("flat", "imu", "truth"):
        for k in ("obstacle_precision", "obstacle_recall", "traversable_accuracy"):
            metrics[f"{k}_{src}"] = metrics_of[src][k]

    boxes = subgrid_polygons(anchors_after, spec)
    truth_show = np.where(observed, truth_cls, G.UNKNOWN)
    xlim = _data_xlim(observed | (np.asarray(shared.classes) != G.UNKNOWN), ms)
    plot_maps([("ground truth (cells the lasers saw)", truth_show, None),
               ("P's merged sub-grids at their re-solved C-SAM anchors (z, pitch: vertical EKF)",
                maps["ekf"].classes, boxes, maps["ekf"].features),
               ("P with flat-ground poses (level vehicle)", maps["flat"].classes, None),
               ("P with IMU-only pitch", maps["imu"].classes, None)], ms, out / "maps.png", xlim)
    e0 = cs.info["alignment_first_rendezvous_error_xy_m_psi_deg"]
    e1 = cs.info["alignment_error_xy_m_psi_deg"]
    plot_maps([("P's own map (vertical EKF, C-SAM)", maps["ekf"].classes, None),
               (f"Q's sub-grids in P's frame through the joint C-SAM alignment and re-solved anchors "
                f"(alignment error {e1[2]:+.2f} deg); agreement with P {float(agreement):.3f}",
                shared.classes, subgrid_polygons(anchors_q, spec)),
               (f"before the joint solve: Q's own anchors, alignment from the first rendezvous "
                f"(error {e0[2]:+.2f} deg); agreement {float(agreement0):.3f}",
                shared0.classes, subgrid_polygons(anchors_q0, spec))],
              ms, out / "shared_map.png", xlim)
    plot_z(maps["ekf"].z, ms, out / "z_layer.png", "Z layer (mean height, vertical-EKF poses)", xlim)
    write_metrics(out, metrics)
    log(f"wrote {out / 'metrics.json'} and maps in {metrics['total_s']:.1f} s")
    return 0


def main(argv=None) -> int:
    import argparse
    p = argparse.ArgumentParser(prog="jaxsam traversability", description=__doc__.splitlines()[0])
    add_arguments(p)
    return run(p.parse_args(argv))

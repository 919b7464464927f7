"""The road world of the traversability experiment (paper section IV.A, Fig. 10, 14, 18):
terrains with their point landmarks, the true class of every map cell, and two vehicles
driving it with the vertical simulation, tilted lasers and the vertical EKF.

- :func:`make_terrain`: the scenarios (curb road of Fig. 18-19, corridor of Fig. 14,
  posts and trees, a ditch, rough ground) over :data:`EXTENT` at :data:`RES`;
- :func:`ground_truth`: the true class (traversable / rough / obstacle) per map cell;
- :func:`pivot_pose`, :func:`mounts_for`: the full pose ``[x, y, psi, z, pitch]`` of the
  body pivot and the lasers mounted on it (:class:`jaxsam.grids.LaserMount`);
- :func:`simulate_vehicles`: per drive, true poses, each laser's scans, and the full poses
  of each vertical source (vertical EKF, flat ground, IMU only, truth);
- :func:`roadside_landmarks`: poles along the road for the horizontal sensor
  (:mod:`jaxsam.simulation.road_csam`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..grids import OBSTACLE, ROUGH, TRAVERSABLE, LaserMount, MapSpec
from . import terrain as tr
from .scans import simulate_scans

#: The scenarios of :func:`make_terrain`.
SCENARIOS = ("curb", "corridor", "posts", "ditch", "rough")
#: The sources of the vertical pose components (z, pitch) of :func:`simulate_vehicles`.
SOURCES = ("ekf", "flat", "imu", "truth")
#: World extent ``(x0, x1, y0, y1)`` (m) and terrain resolution (m).
EXTENT = (-2.0, 40.0, -8.0, 8.0)
RES = 0.05


def make_terrain(key, scenario: str, undulation: float):
    """The world of ``scenario`` (one of :data:`SCENARIOS`), on a long-wave undulating base of
    std ``undulation`` (m; 0: flat), and its point landmarks (``(L, 2)`` post centres of
    ``posts``, otherwise ``None``)."""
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



def _cells_of_nodes(terrain: tr.Terrain, ms: MapSpec, values):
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


def ground_truth(terrain: tr.Terrain, ms: MapSpec, step_height: float, max_slope: float,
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
    cls = np.full((ms.nx, ms.ny), TRAVERSABLE)
    cls[rms > rough_rms] = ROUGH
    cls[obst > 0] = OBSTACLE
    return cls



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
    return tuple(LaserMount(offset=(0.5 * b + m[0], 0.0, m[1]), tilt=float(t), angles=angles,
                              max_range=8.0)
                 for m, t in zip(np.asarray(vehicle.laser_mount), np.asarray(vehicle.laser_tilt)))


def simulate_vehicles(key, terrain, vehicle, drives, mounts):
    """For each drive (:class:`jaxsam.simulation.vertical.DriveConfig`): ``(true_pose,
    ranges, poses, errors)``: the ``(T, 5)`` true full poses, each laser's ``(T, beams)``
    ranges, the full poses of every source of :data:`SOURCES` (world frame; ``x, y, psi``
    true here, for the caller to replace with a SAM estimate) and their vertical RMS errors
    (``pitch_rmse_deg``, ``z_rmse_m``). The vertical EKF reads the centre beams of the same
    scans. Compiled functions are shared by the drives."""
    from .. import vertical as V
    from .vertical import simulate_drive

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



def roadside_landmarks(key, x_range=(-2.0, 40.0), spacing=2.5, y_range=(8.2, 9.0)):
    """Point landmarks (lamp posts, signs) along both sides of the road, beyond the lasers'
    swath (``(L, 2)``, world frame, m)."""
    xs = np.arange(x_range[0], x_range[1] + 1e-9, spacing)
    k1, k2 = jax.random.split(key)
    side = np.where(np.arange(xs.size) % 2 == 0, 1.0, -1.0)
    y = side * np.asarray(jax.random.uniform(k1, (xs.size,), minval=y_range[0], maxval=y_range[1]))
    x = xs + np.asarray(jax.random.uniform(k2, (xs.size,), minval=-0.5, maxval=0.5)) * spacing
    return jnp.asarray(np.stack([x, y], 1))


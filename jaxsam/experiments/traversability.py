"""Traversability maps from tilted laser scans (paper section IV.A, Fig. 10, 14, 18).

``jaxsam traversability [--scenario curb] --out DIR``

Two vehicles, P and Q, drive along a 2.5D world (default: the curb road of Fig. 18-19, an
asphalt road with gently undulating surface, a 0.12 m sidewalk curb on the left and gravel
on the right). The vertical simulation (:mod:`jaxsam.simulation.vertical`: suspended body,
two tilted lasers, IMU, odometry) gives each vehicle's true motion; each laser's full
181-beam scans are ray-cast on the terrain (:mod:`jaxsam.simulation.scans`), and their
centre beams feed the vertical EKF (:mod:`jaxsam.vertical`).

Full poses ``[x, y, psi, z, pitch]`` for the grids:

- ``x, y, psi``: the true horizontal pose plus a smooth, bounded error (AR(1), 2 cm and
  0.2 deg, 5 s correlation), a stand-in for the C-SAM solution (the C-SAM simulator works
  on point-landmark worlds, not on this terrain);
- ``z, pitch`` from one of: the vertical EKF (``ekf``, the headline numbers), the
  flat-ground assumption (``flat``: level vehicle at the start height), the IMU-only
  baseline (``imu``), or the truth (``truth``, for reference).

Per source: sub-grids (:func:`jaxsam.grids.scans_to_subgrids`), the merged map, and cell
metrics against the ground-truth terrain. Q's sub-grids (EKF poses, in Q's own frame) are
drawn in P's frame through an estimated alignment (truth plus 2 cm / 0.2 deg error) and
compared with P's own map.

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
(``*_flat``, ``*_imu``, ``*_truth``), and timings.
"""

from __future__ import annotations

import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from .. import grids as G
from ..simulation import terrain as tr
from ..simulation.scans import simulate_scans
from ._common import Timer, log, out_dir, save_figure, write_json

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
def _ar1(key, T, dt, sigma, tau):
    a = float(np.exp(-dt / tau))
    w = jax.random.normal(key, (T,)) * sigma * np.sqrt(1 - a * a)
    x0 = jax.random.normal(jax.random.fold_in(key, 1), ()) * sigma
    _, xs = jax.lax.scan(lambda x, wk: (a * x + wk, a * x + wk), x0, w)
    return xs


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


def simulate_vehicles(key, terrain, vehicle, drives, mounts, horiz_sigma=(0.02, 0.2)):
    """For each drive: true full poses, each laser's scans, the full poses of every source
    (world frame) and their vertical errors. Compiled functions are shared by the drives."""
    from .. import vertical as V
    from ..simulation.vertical import simulate_drive

    sim_drive = jax.jit(lambda k, ter, dr: simulate_drive(k, ter, vehicle, dr), static_argnums=2)
    scan = jax.jit(simulate_scans)
    c = (mounts[0].n_beams - 1) // 2
    runs, cfgs = [], []
    for key_v, drive in zip(jax.random.split(key, len(drives)), drives):
        k_drive, k_scan, k_h = jax.random.split(key_v, 3)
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
        runs.append((truth, inputs, true_pose, scans, prior, z0, k_h, drive))
    # One filter grid covering every drive, so that one compiled filter serves them all.
    lo = min(cf.grid_origin for cf in cfgs)
    hi = max(cf.grid_origin + cf.n_cells * cf.grid_resolution for cf in cfgs)
    res = cfgs[0].grid_resolution
    cfg = V.FilterConfig(grid_origin=lo, grid_resolution=res, n_cells=int(np.ceil((hi - lo) / res)))
    ekf = jax.jit(lambda i, pr: V.vertical_filter(V.NoiseParams(), i, vehicle, pr, cfg))
    imu_only = jax.jit(lambda i, pr: V.imu_only(i, vehicle, cfg, pr))

    results = []
    for truth, inputs, true_pose, scans, prior, z0, k_h, drive in runs:
        out = ekf(inputs, prior)
        imu = imu_only(inputs, prior)
        T = true_pose.shape[0]
        kx, ky, kp = jax.random.split(k_h, 3)
        dt = float(drive.dt)
        err = jnp.stack([_ar1(kx, T, dt, horiz_sigma[0], 5.0), _ar1(ky, T, dt, horiz_sigma[0], 5.0),
                         _ar1(kp, T, dt, np.deg2rad(horiz_sigma[1]), 5.0)], -1)

        def with_horizontal(pose):  # the horizontal estimate: truth + the C-SAM stand-in error
            return pose.at[:, :3].add(err)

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


def to_frame(poses, T_PQ):
    """World (= P frame) poses expressed in Q's frame, ``T_PQ`` = Q's origin in P's frame."""
    c, s = np.cos(T_PQ[2]), np.sin(T_PQ[2])
    dx, dy = poses[:, 0] - T_PQ[0], poses[:, 1] - T_PQ[1]
    return poses.at[:, 0].set(c * dx + s * dy).at[:, 1].set(-s * dx + c * dy).at[:, 2].add(-T_PQ[2])


# --------------------------------------------------------------------------- figures
CMAP_COLORS = ["#d9d9d9", "#7fc97f", "#fdc086", "#e31a1c"]


def plot_maps(panels, ms: G.MapSpec, path, subgrid_boxes=None):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch, Polygon

    cmap = ListedColormap(CMAP_COLORS)
    fig, axes = plt.subplots(len(panels), 1, figsize=(12, 2.3 * len(panels) + 0.6), squeeze=False)
    for ax, (title, cls, boxes, *feat) in zip(axes[:, 0], panels):
        ax.imshow(np.asarray(cls).T, origin="lower", extent=ms.extent, cmap=cmap, vmin=-0.5,
                  vmax=3.5, interpolation="nearest", aspect="equal")
        if feat and feat[0] is not None:  # Features layer: cells holding a SAM landmark
            i, j = np.nonzero(np.asarray(feat[0]) >= 0)
            ax.plot(ms.x0 + (i + 0.5) * ms.cell, ms.y0 + (j + 0.5) * ms.cell, "k+", ms=5,
                    label="SAM landmarks (Features layer)")
        for poly in boxes or ():
            ax.add_patch(Polygon(poly, closed=True, fill=False, lw=0.6, ec="k", alpha=0.6))
        ax.set_xlim(ms.extent[0], ms.extent[1])
        ax.set_ylim(ms.extent[2], ms.extent[3])
        ax.set_title(title, fontsize=9)
        ax.set_ylabel("y (m)")
    axes[-1, 0].set_xlabel("x (m)")
    fig.legend(handles=[Patch(color=c, label=n) for c, n in zip(CMAP_COLORS, G.CLASS_NAMES)],
               loc="upper right", ncol=4, fontsize=8)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    save_figure(fig, path)
    plt.close(fig)


def plot_z(z, ms: G.MapSpec, path, title):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(12, 3))
    im = ax.imshow(np.asarray(z).T, origin="lower", extent=ms.extent, cmap="terrain",
                   interpolation="nearest", aspect="equal")
    fig.colorbar(im, ax=ax, label="z (m)", shrink=0.8)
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
    from ..simulation.vertical import DriveConfig
    from ..vertical import Vehicle

    t_start = time.perf_counter()
    out = out_dir(args.out)
    key = jax.random.PRNGKey(args.seed)
    k_ter, k_sim, k_align = jax.random.split(key, 3)
    log(f"traversability: scenario {args.scenario}, {args.duration:g} s at {args.speed:g} m/s, "
        f"dt {args.dt:g} s, {args.beams} beams")
    terrain, landmarks = make_terrain(k_ter, args.scenario, args.undulation)
    if landmarks is not None:  # SAM's landmark estimates (stand-in: truth + 3 cm noise)
        landmarks = jnp.asarray(landmarks) + 0.03 * jax.random.normal(k_align, landmarks.shape)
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

    tcfg = G.TraversabilityConfig()
    spec = G.GridSpec(cell=0.1, nx=100, ny=120, x0=-2.0, y0=-6.0, keep_box=(-1.0, 4.0, -2.0, 2.0),
                      max_grids=16)
    ms = G.MapSpec(x0=EXTENT[0], y0=-7.0, cell=0.1, nx=int((EXTENT[1] - EXTENT[0]) / 0.1), ny=140)
    pipeline = jax.jit(G.scans_to_subgrids)
    merge = jax.jit(G.merge_subgrids)

    truth_cls = ground_truth(terrain, ms, float(tcfg.step_height), float(tcfg.max_slope))
    obs_pts = [jax.vmap(G.scan_points, in_axes=(0, 0, None))(r, true_p, m) for r, m in zip(ranges_p, mounts)]
    observed = np.zeros((ms.nx, ms.ny), bool)
    for pts, v in obs_pts:
        observed |= observed_cells(pts, v, ms)

    maps, grids_of, metrics_of, timing = {}, {}, {}, {}
    for src in SOURCES:
        with Timer() as tg:
            grids = jax.block_until_ready(pipeline(poses_p[src], ranges_p, mounts, spec, G.SplitMergeConfig(), tcfg))
        m = merge(grids, spec, G.anchor_poses(grids, poses_p[src]), ms, tcfg, landmarks)
        maps[src], grids_of[src] = m, grids
        metrics_of[src] = map_metrics(m.classes, truth_cls, observed)
        metrics_of[src]["strict"] = map_metrics(m.classes, truth_cls, observed, tol=0)
        metrics_of[src]["n_subgrids"] = int(np.sum(np.asarray(grids.anchor_index) >= 0))
        metrics_of[src]["dropped_points"] = int(grids.dropped)
        timing[src] = tg.s
        log(f"{src:5s}: precision {metrics_of[src]['obstacle_precision']:.3f}  recall "
            f"{metrics_of[src]['obstacle_recall']:.3f}  traversable acc "
            f"{metrics_of[src]['traversable_accuracy']:.3f}  ({tg.s:.1f} s)")

    # Q maps in its own frame; its sub-grids are drawn in P's frame through the alignment.
    # Q's frame is its first true pose: T_PQ = that pose in P's (world) frame.
    poses_q_own = to_frame(poses_q["ekf"], np.asarray(true_q[0, :3]))
    align_err = jax.random.normal(jax.random.fold_in(k_align, 1), (3,)) * jnp.array([0.02, 0.02, np.deg2rad(0.2)])
    T_PQ_hat = jnp.asarray(true_q[0, :3]) + align_err
    grids_q = pipeline(poses_q_own, ranges_q, mounts, spec, G.SplitMergeConfig(), tcfg)
    anchors_q = G.anchors_in_frame(G.anchor_poses(grids_q, poses_q_own), T_PQ_hat)
    shared = merge(grids_q, spec, anchors_q, ms, tcfg)
    agreement, n_agree = G.cell_agreement(maps["ekf"].classes, shared.classes)
    shared_metrics = map_metrics(shared.classes, truth_cls, observed)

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
        "alignment_error": np.asarray(align_err).tolist(),
        "vertical_pose_errors_P": vert_p,
        "feature_cells": int(np.sum(np.asarray(maps["ekf"].features) >= 0)),
        "steps": int(T),
        "lasers": len(mounts),
        "beams": int(args.beams),
        "grid_build_s": timing,
        "split_merge": rate,
        "total_s": time.perf_counter() - t_start,
    }
    for src in ("flat", "imu", "truth"):
        for k in ("obstacle_precision", "obstacle_recall", "traversable_accuracy"):
            metrics[f"{k}_{src}"] = metrics_of[src][k]

    boxes = subgrid_polygons(G.anchor_poses(grids_of["ekf"], poses_p["ekf"]), spec)
    truth_show = np.where(observed, truth_cls, G.UNKNOWN)
    plot_maps([("ground truth (cells the lasers saw)", truth_show, None),
               ("merged sub-grids, vertical-EKF poses (squares: sub-grid worlds)", maps["ekf"].classes, boxes,
                maps["ekf"].features if landmarks is not None else None),
               ("flat-ground poses", maps["flat"].classes, None),
               ("IMU-only pitch", maps["imu"].classes, None)], ms, out / "maps.png")
    plot_maps([("P's own map (vertical EKF)", maps["ekf"].classes, None),
               ("Q's sub-grids drawn in P's frame through the estimated alignment", shared.classes,
                subgrid_polygons(anchors_q, spec))], ms, out / "shared_map.png")
    plot_z(maps["ekf"].z, ms, out / "z_layer.png", "Z layer (mean height, vertical-EKF poses)")
    write_json(out / "metrics.json", metrics)
    log(f"wrote {out / 'metrics.json'} and maps in {metrics['total_s']:.1f} s")
    return 0


def main(argv=None) -> int:
    import argparse
    p = argparse.ArgumentParser(prog="jaxsam traversability", description=__doc__.splitlines()[0])
    add_arguments(p)
    return run(p.parse_args(argv))

"""Traversability maps from tilted laser scans (paper section IV.A, Fig. 10, 14, 18).

``jaxsam traversability [--scenario curb] --out DIR``

Two vehicles, P and Q, drive a 2.5D world (default: the curb road of Fig. 18-19) with two
tilted lasers each (:mod:`jaxsam.simulation.traversability`). Full poses
``[x, y, psi, z, pitch]`` for the grids: ``x, y, psi`` from SAM
(:mod:`jaxsam.simulation.road_csam`: each vehicle's own SAM, then the joint C-SAM with
anchors, shared landmarks and rendezvous; scan poses between SAM poses by odometry);
``z, pitch`` from the vertical EKF (``ekf``, the headline numbers), flat ground
(``flat``), the IMU-only baseline (``imu``) or the truth (``truth``, true x, y, psi too).

Per source: sub-grids anchored to SAM poses (:func:`jaxsam.grids.scans_to_subgrids`), the
merged map drawn at the anchors' re-solved (joint C-SAM) estimates, and cell metrics
against the true classes (:func:`jaxsam.grids.map_metrics`, over the cells the lasers saw
from the true poses). Q's sub-grids (own-SAM poses, Q's frame) are drawn in P's frame
through the C-SAM estimate of Q's anchors and of the alignment, and compared with P's map.

Metrics (``metrics.json``): ``obstacle_precision``, ``obstacle_recall`` (within one
cell), ``traversable_accuracy``, ``shared_map_cell_agreement`` (Q's map in P's frame vs
P's, over cells both know), ``scans_per_s`` (split-and-merge after compile; per CPU second
in ``split_merge``). Extras: the strict (zero-tolerance) match and every pose source
(``*_flat``, ``*_imu``, ``*_truth``), ``csam`` (solver figures, pose and alignment
errors), ``resolve`` (how far the re-solve moved P's sub-grids; the map before it and
rebuilt from the joint poses), ``shared_map_cell_agreement_before_resolve`` (Q's own
anchors and the first rendezvous' alignment). Figures: ``maps.png``, ``shared_map.png``,
``z_layer.png``.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from .. import grids as G
from ..geometry import compose
from ..plotting import traversability as PT
from ..simulation import traversability as ST
from ..simulation.road_csam import ROAD_SENSOR, simulate_csam
from ..log import progress
from ..io.report import Timer, log, out_dir, save_figure, write_metrics

SCENARIOS, SOURCES, EXTENT = ST.SCENARIOS, ST.SOURCES, ST.EXTENT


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
    terrain, landmarks = ST.make_terrain(k_ter, args.scenario, args.undulation)
    if landmarks is None:
        landmarks = ST.roadside_landmarks(k_lm)
    vehicle = Vehicle()
    mounts = ST.mounts_for(vehicle, args.beams)
    drive_p = DriveConfig(duration=args.duration, dt=args.dt, speed=args.speed, y=0.0)
    drive_q = DriveConfig(duration=args.duration, dt=args.dt, speed=args.speed, x_start=1.5, y=-0.7)

    with Timer() as t_sim:
        sim_p, sim_q = ST.simulate_vehicles(k_sim, terrain, vehicle, (drive_p, drive_q), mounts)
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

    truth_cls = ST.ground_truth(terrain, ms, float(tcfg.step_height), float(tcfg.max_slope))
    obs_pts = [jax.vmap(G.scan_points, in_axes=(0, 0, None))(r, true_p, m) for r, m in zip(ranges_p, mounts)]
    observed = np.zeros((ms.nx, ms.ny), bool)
    for pts, v in obs_pts:
        observed |= G.observed_cells(pts, v, ms)

    def build(poses, ranges):
        return jax.block_until_ready(pipeline(poses, ranges, mounts, spec, G.SplitMergeConfig(), tcfg,
                                              anchor_steps))

    maps, grids_of, metrics_of, timing = {}, {}, {}, {}
    for src in progress(SOURCES, desc="traversability: sub-grids per pose source"):
        with Timer() as tg:
            grids = build(est_p[src], ranges_p)
        # Sub-grids are drawn at their anchors' re-solved (joint C-SAM) estimates.
        m = merge(grids, spec, G.anchor_poses(grids, resolved_p[src]), ms, tcfg, lm_world)
        maps[src], grids_of[src] = m, grids
        metrics_of[src] = G.map_metrics(m.classes, truth_cls, observed)
        metrics_of[src]["strict"] = G.map_metrics(m.classes, truth_cls, observed, tol=0)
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
    resolve = {
        **G.anchor_shift(grids_p.anchor_index, anchors_before, anchors_after, true_p, cs.sam_index),
        "cells_changed_by_resolve": int(np.sum(np.asarray(before.classes) != np.asarray(maps["ekf"].classes))),
        "before": G.map_metrics(before.classes, truth_cls, observed),
        "after": {k: metrics_of["ekf"][k] for k in ("obstacle_precision", "obstacle_recall",
                                                    "traversable_accuracy", "n_cells")},
        "rebuilt_from_joint_poses": G.map_metrics(rebuilt.classes, truth_cls, observed),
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
    shared_metrics = G.map_metrics(shared.classes, truth_cls, observed)
    # Before sharing the solve: Q's own anchors and the alignment of the first rendezvous.
    anchors_q0 = G.anchors_in_frame(G.anchor_poses(grids_q, ekf_q_own), compose(datum, cs.alignment_first_rdv))
    shared0 = merge(grids_q, spec, anchors_q0, ms, tcfg)
    agreement0, _ = G.cell_agreement(before.classes, shared0.classes)
    log(f"shared map: agreement {float(agreement):.3f} over {int(n_agree)} cells (first-rendezvous "
        f"alignment, before the joint solve: {float(agreement0):.3f})")

    # Throughput of the line extraction on this run's scans.
    pts0, v0 = obs_pts[0]
    sec = jax.vmap(G.cross_section)(pts0, true_p)
    rate = G.split_merge_rate(sec, v0, args.bench_batch)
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

    figs = PT.traversability_figures(ms, spec, truth_cls, observed, maps, shared, shared0, anchors_after, anchors_q,
                                     anchors_q0, cs.info, float(agreement), float(agreement0))
    for name, fig in figs.items():
        _save(fig, out / name)
    write_metrics(out, metrics)
    log(f"wrote {out / 'metrics.json'} and maps in {metrics['total_s']:.1f} s")
    return 0


def _save(fig, path) -> None:
    import matplotlib.pyplot as plt

    save_figure(fig, path)
    plt.close(fig)

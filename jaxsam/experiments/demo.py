"""``jaxsam demo``: two vehicles P and Q, each vehicle's own map and the joint C-SAM map.

Reproduces the paper's Fig. 7 (P's own map; P slips badly late in its run), Fig. 8 (Q's own
map, a calm run, in Q's frame) and Fig. 5 (the joint map in P's frame after C-SAM), with
2-sigma covariance ellipses, for ``--seed`` (figures), and the accuracy over ``--seeds``
trials (seeds ``seed .. seed + seeds - 1``; same layout, new noise). ``metrics.json``:

- ``pose_rmse_{P,Q}_{alone,joint}``: position RMSE (m) of each vehicle's trajectory **in its
  own frame** after the same best-fit SE(2) alignment to the truth
  (:func:`jaxsam.montecarlo.metrics.aligned_rmse`), alone (the vehicle's own SAM) and joint
  (its poses in the C-SAM solve, which keeps each vehicle's poses in its frame), mean over
  the seeds; ``rpe10_{P,Q}_{alone,joint}``: relative pose error over 10 steps (m, frame-free);
  ``per_seed``: the table of these per seed;
- ``chi2_per_dof`` of the joint solve (mean over the seeds) with ``chi2_per_dof_bounds``, its
  two-sided 95% band for a model that matches the simulator (``--no-slip``: it should lie
  inside; with the slip it lies above: the slip is unmodelled); ``chi2_by_kind``: chi2 and
  residual count per factor kind (summed over the seeds);
- unchanged from before, for ``--seed``: ``landmark_rmse_joint`` (P's frame),
  ``final_chi2``, ``dof``, ``anchor_error_*``, timings.
"""

from __future__ import annotations

import numpy as np

from ..io.report import Timer, log, out_dir, save_figure, write_metrics

KINDS = ("motion", "landmarks_P", "landmarks_Q", "rendezvous")


def add_arguments(parser):
    parser.add_argument("--out", default="jaxsam-demo", help="output folder (default ./jaxsam-demo)")
    parser.add_argument("--seed", type=int, default=1, help="first trial seed (noise), default 1; its maps are drawn")
    parser.add_argument("--seeds", type=int, default=8, help="trials averaged in the metrics (default 8)")
    parser.add_argument("--steps", type=int, default=100, help="poses per vehicle (default 100)")
    parser.add_argument("--no-slip", action="store_true", help="no bad-slip episode: the model matches the simulator")


def _rmse(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.sqrt(np.mean(np.sum((a[..., :2] - b[..., :2]) ** 2, -1))))


def _trial(sc, layout, data):
    """Alone and joint solves of one trial and their accuracy figures."""
    from ..horizontal import dof, solve
    from ..horizontal.csam import joint_problem, vehicle_problem
    from ..montecarlo.metrics import aligned_rmse, chi2_by_group, relative_error

    T = sc.num_steps
    row, alone = {}, []
    for v, name in enumerate("PQ"):
        cp = vehicle_problem(sc, layout, data, v)
        s = solve(cp.problem, cp.init)
        alone.append((cp, s))
        row[f"pose_rmse_{name}_alone"] = float(aligned_rmse(s.values.poses, data.truth_local[v]))
        row[f"rpe10_{name}_alone"] = float(relative_error(data.truth_local[v], s.values.poses))
        row[f"chi2_per_dof_{name}_alone"] = float(s.cost) / float(dof(cp.problem))
    cp = joint_problem(sc, layout, data)
    s = solve(cp.problem, cp.init)
    poses = np.asarray(s.values.poses)
    for v, name in enumerate("PQ"):
        own = poses[v * T:(v + 1) * T]        # the joint solve keeps each vehicle's poses in its frame
        row[f"pose_rmse_{name}_joint"] = float(aligned_rmse(own, data.truth_local[v]))
        row[f"rpe10_{name}_joint"] = float(relative_error(data.truth_local[v], own))
    d = int(dof(cp.problem))
    row.update(chi2=float(s.cost), dof=d, chi2_per_dof=float(s.cost) / d, converged=bool(s.converged))
    row["chi2_by_kind"] = chi2_by_group(cp.problem, s.values, KINDS)
    return row, alone, cp, s


def run(args) -> int:
    import jax
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import jaxsam  # noqa: F401  (float64)
    from ..horizontal import marginal_covariances, solve
    from ..montecarlo.metrics import chi2_per_dof_bounds
    from ..simulation.two_vehicles import Scenario, make_layout, simulate

    if args.seeds < 1:
        raise SystemExit("jaxsam demo: --seeds must be >= 1")
    out = out_dir(args.out)
    sc = Scenario(num_steps=args.steps, slip_vehicle=-1 if args.no_slip else 0)
    layout = make_layout(sc)
    T = sc.num_steps
    log(f"scenario: 2 x {T} poses, {sc.num_landmarks} landmarks, {layout.rdv_time.size} mutual rendezvous at "
        f"steps {layout.rdv_time.tolist()}; {'no slip' if args.no_slip else 'bad slip on P (paper Fig. 7)'}")

    seeds = list(range(args.seed, args.seed + args.seeds))
    rows = []
    with Timer() as t_all:
        for i, seed in enumerate(seeds):
            data = simulate(jax.random.PRNGKey(seed), sc, layout)
            row, alone, cp, s = _trial(sc, layout, data)
            rows.append(dict(seed=seed, **row))
            if i == 0:
                first = (data, alone, cp, s)
            log(f"seed {seed}: P alone/joint {row['pose_rmse_P_alone']:.4f}/{row['pose_rmse_P_joint']:.4f} m, "
                f"Q alone/joint {row['pose_rmse_Q_alone']:.4f}/{row['pose_rmse_Q_joint']:.4f} m, "
                f"chi2/dof {row['chi2_per_dof']:.3f}")
    data, alone, cp, s = first
    with Timer() as t_run:
        s2 = solve(cp.problem, cp.init)
        s2.cost.block_until_ready()

    mean = lambda k: float(np.mean([r[k] for r in rows]))  # noqa: E731
    d = rows[0]["dof"]
    lo1, hi1 = chi2_per_dof_bounds(d, 1)
    lo, hi = chi2_per_dof_bounds(d, len(rows))
    kinds = {k: dict(chi2=sum(r["chi2_by_kind"][k][0] for r in rows), residuals=sum(r["chi2_by_kind"][k][1] for r in rows))
             for k in KINDS}
    for k in kinds.values():
        k["chi2_per_residual"] = k["chi2"] / max(k["residuals"], 1)
    poses = np.asarray(s.values.poses)
    aP, aQ = cp.anchors
    anchor_q = poses[aQ]
    lm_truth = np.asarray(layout.landmarks)
    anchor_err = np.asarray(anchor_q) - np.asarray(data.start_Q)
    pc, lc = marginal_covariances(cp.problem, s.values, poses=np.arange(2 * T + 2), points=np.arange(cp.problem.num_points))
    metrics = {k: mean(k) for k in ("pose_rmse_P_alone", "pose_rmse_P_joint", "pose_rmse_Q_alone", "pose_rmse_Q_joint",
                                    "rpe10_P_alone", "rpe10_P_joint", "rpe10_Q_alone", "rpe10_Q_joint",
                                    "chi2_per_dof", "chi2_per_dof_P_alone", "chi2_per_dof_Q_alone")}
    metrics.update({
        "pose_rmse_note": "each vehicle in its own frame, best-fit SE(2) alignment to truth, mean over seeds",
        "chi2_per_dof_bounds": [lo, hi], "chi2_per_dof_bounds_one_seed": [lo1, hi1],
        "chi2_per_dof_inside_bounds": bool(lo <= mean("chi2_per_dof") <= hi),
        "joint_better_P": sum(r["pose_rmse_P_joint"] < r["pose_rmse_P_alone"] for r in rows),
        "joint_better_Q": sum(r["pose_rmse_Q_joint"] < r["pose_rmse_Q_alone"] for r in rows),
        "chi2_by_kind": kinds, "per_seed": [{k: v for k, v in r.items() if k != "chi2_by_kind"} for r in rows],
        "seeds": seeds, "num_seeds": len(seeds), "slip": not args.no_slip, "slip_vehicle": "none" if args.no_slip else "P",
        "landmark_rmse_joint": _rmse(s.values.points, lm_truth[cp.landmark_ids]),
        "landmark_rmse_P_alone": _rmse(alone[0][1].values.points, lm_truth[alone[0][0].landmark_ids]),
        "final_chi2": float(s.cost), "initial_chi2": float(s.initial_cost), "dof": d,
        "iterations": int(s.iterations), "converged": bool(s.converged),
        "anchor_error_xy": float(np.hypot(anchor_err[0], anchor_err[1])),
        "anchor_error_psi": float(abs((anchor_err[2] + np.pi) % (2 * np.pi) - np.pi)),
        "anchor_sigma": np.sqrt(np.diag(np.asarray(pc[aQ]))).tolist(),
        "num_rendezvous": int(layout.rdv_time.size), "all_seeds_s": t_all.s, "solve_s": t_run.s,
        "num_poses": 2 * T, "num_landmarks": int(cp.problem.num_points), "seed": args.seed,
    })

    from ..plotting.csam import plot_csam_maps, plot_pose_errors

    state = {0: "bad slip late in the run" if not args.no_slip else "no slip", 1: "a calm run"}
    titles = [f"UGV-{n}'s own map, {n}'s frame (paper Fig. {7 + v}: {state[v]});\n"
              f"seed {args.seed}, aligned RMSE {rows[0][f'pose_rmse_{n}_alone']:.3f} m" for v, n in enumerate("PQ")]
    titles.append(f"Joint map after C-SAM, reference UGV-P (paper Fig. 5);\nlandmark RMSE "
                  f"{metrics['landmark_rmse_joint']:.3f} m")
    fig, axes = plt.subplots(1, 3, figsize=(17, 5.6))
    plot_csam_maps(axes, layout, data, alone, cp, s, titles, joint_covs=(pc, lc))
    save_figure(fig, out / "maps.png")
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(8, 3.5))
    plot_pose_errors(ax, sc, data, alone, s, f"seed {args.seed}")
    save_figure(fig, out / "pose_errors.png")
    plt.close(fig)

    write_metrics(out, metrics, {"run_s": metrics["solve_s"]})
    log(f"wrote {out / 'maps.png'}, {out / 'pose_errors.png'}, {out / 'metrics.json'} ({t_all.s:.1f} s for {len(seeds)} seeds)")
    for k in ("pose_rmse_P_alone", "pose_rmse_P_joint", "pose_rmse_Q_alone", "pose_rmse_Q_joint",
              "rpe10_Q_alone", "rpe10_Q_joint", "chi2_per_dof"):
        log(f"  {k} = {metrics[k]:.4g}")
    log(f"  chi2_per_dof_bounds (95%, {len(seeds)} seeds) = [{lo:.4f}, {hi:.4f}]")
    for k, v in kinds.items():
        log(f"  chi2 {k}: {v['chi2']:.1f} over {v['residuals']} residuals ({v['chi2_per_residual']:.3f})")
    return 0

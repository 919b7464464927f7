"""``jaxsam demo``: two vehicles P and Q, each vehicle's own map and the joint C-SAM map.

Reproduces the paper's Fig. 7-8 (each vehicle's map, Q's in its own frame, with the late
bad-slip episode on Q) and Fig. 5 (the joint map in P's frame after C-SAM) with 2-sigma
covariance ellipses, and writes ``metrics.json``:

- ``pose_rmse_P_alone``, ``pose_rmse_Q_alone``: position RMSE (m) of each vehicle's own SAM
  against the truth in its own frame (no alignment is estimated alone);
- ``pose_rmse_P_joint``, ``pose_rmse_Q_joint``: the same in P's frame from the joint solve,
  Q's poses through the estimated anchor;
- ``landmark_rmse_joint``: landmark position RMSE (m) of the joint map, P's frame;
- ``final_chi2``, ``dof`` of the joint solve; ``anchor_error`` (m, rad); timings.
"""

from __future__ import annotations

import numpy as np

from ._common import Timer, log, out_dir, save_figure, write_metrics


def add_arguments(parser):
    parser.add_argument("--out", default="jaxsam-demo", help="output folder (default ./jaxsam-demo)")
    parser.add_argument("--seed", type=int, default=1, help="trial seed (noise), default 1")
    parser.add_argument("--steps", type=int, default=100, help="poses per vehicle (default 100)")
    parser.add_argument("--no-slip", action="store_true", help="disable Q's late bad-slip episode")


def _rmse(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.sqrt(np.mean(np.sum((a[..., :2] - b[..., :2]) ** 2, -1))))


def run(args) -> int:
    import jax
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import jaxsam  # noqa: F401  (float64)
    from ..geometry import compose, inverse, transform_point
    from ..horizontal import dof, marginal_covariances, solve
    from ..horizontal.csam import joint_problem, vehicle_problem
    from ..plotting import plot_map
    from ..simulation.two_vehicles import Scenario, make_layout, simulate

    out = out_dir(args.out)
    sc = Scenario(num_steps=args.steps, slip_vehicle=-1 if args.no_slip else 1)
    layout = make_layout(sc)
    data = simulate(jax.random.PRNGKey(args.seed), sc, layout)
    T = sc.num_steps
    log(f"scenario: 2 x {T} poses, {sc.num_landmarks} landmarks, "
        f"{layout.rdv_time.size} mutual rendezvous at steps {layout.rdv_time.tolist()}")

    alone, alone_cov = [], []
    for v, name in enumerate("PQ"):
        cp = vehicle_problem(sc, layout, data, v)
        with Timer() as t:
            s = solve(cp.problem, cp.init)
            s.cost.block_until_ready()
        pc, lc = marginal_covariances(cp.problem, s.values, poses=np.arange(T), points=np.arange(cp.problem.num_points))
        log(f"{name} alone: chi2 {float(s.initial_cost):.1f} -> {float(s.cost):.1f} in "
            f"{int(s.iterations)} iterations ({t.s:.2f} s incl. compile)")
        alone.append((cp, s))
        alone_cov.append((pc, lc))

    cp = joint_problem(sc, layout, data)
    with Timer() as t_first:
        s = solve(cp.problem, cp.init)
        s.cost.block_until_ready()
    with Timer() as t_run:
        s = solve(cp.problem, cp.init)
        s.cost.block_until_ready()
    aP, aQ = cp.anchors
    pc, lc = marginal_covariances(cp.problem, s.values, poses=np.arange(2 * T + 2),
                                  points=np.arange(cp.problem.num_points))
    log(f"joint C-SAM: chi2 {float(s.initial_cost):.1f} -> {float(s.cost):.1f} in "
        f"{int(s.iterations)} iterations; first call {t_first.s:.2f} s (compile + run), "
        f"compiled call {t_run.s:.3f} s")

    poses = np.asarray(s.values.poses)
    anchor_q = poses[aQ]
    xq_world = np.asarray(compose(anchor_q[None], poses[T:2 * T]))
    truth = np.asarray(data.truth_world)
    lm_truth = np.asarray(layout.landmarks)
    anchor_err = np.asarray(anchor_q) - np.asarray(data.start_Q)
    metrics = {
        "pose_rmse_P_alone": _rmse(alone[0][1].values.poses, data.truth_local[0]),
        "pose_rmse_Q_alone": _rmse(alone[1][1].values.poses, data.truth_local[1]),
        "pose_rmse_P_joint": _rmse(poses[:T], truth[0]),
        "pose_rmse_Q_joint": _rmse(xq_world, truth[1]),
        "landmark_rmse_joint": _rmse(s.values.points, lm_truth[cp.landmark_ids]),
        "landmark_rmse_P_alone": _rmse(alone[0][1].values.points, lm_truth[alone[0][0].landmark_ids]),
        "final_chi2": float(s.cost),
        "initial_chi2": float(s.initial_cost),
        "dof": int(dof(cp.problem)),
        "iterations": int(s.iterations),
        "converged": bool(s.converged),
        "anchor_error_xy": float(np.hypot(anchor_err[0], anchor_err[1])),
        "anchor_error_psi": float(abs((anchor_err[2] + np.pi) % (2 * np.pi) - np.pi)),
        "anchor_sigma": np.sqrt(np.diag(np.asarray(pc[aQ]))).tolist(),
        "num_rendezvous": int(layout.rdv_time.size),
        "compile_plus_first_solve_s": t_first.s,
        "solve_s": t_run.s,
        "num_poses": 2 * T,
        "num_landmarks": int(cp.problem.num_points),
        "seed": args.seed,
    }

    # Q's truth in its own frame; its alone map in its own frame (paper Fig. 8)
    fig, axes = plt.subplots(1, 3, figsize=(17, 5.6))
    for v, (name, ax) in enumerate(zip("PQ", axes[:2])):
        cpv, sv = alone[v]
        pcv, lcv = alone_cov[v]
        lm_local = np.asarray(transform_point(inverse(data.truth_world[v][0]), lm_truth[cpv.landmark_ids]))
        plot_map(ax, [sv.values.poses], sv.values.points, lcv, [pcv],
                 truth_trajectories=[data.truth_local[v]], truth_landmarks=lm_local,
                 labels=[f"{name} alone"], colors=["tab:blue" if v == 0 else "tab:red"],
                 title=f"{name}'s own map, {name}'s frame (paper Fig. {7 + v}); "
                       f"RMSE {metrics[f'pose_rmse_{name}_alone']:.3f} m")
    plot_map(axes[2], [poses[:T], xq_world], s.values.points, lc,
             [np.asarray(pc[:T]), None], truth_trajectories=[truth[0], truth[1]],
             truth_landmarks=lm_truth, labels=["P (joint)", "Q (joint, via anchor)"],
             title=f"Joint C-SAM map, P's frame (paper Fig. 5); landmark RMSE "
                   f"{metrics['landmark_rmse_joint']:.3f} m")
    for t in layout.rdv_time:
        axes[2].plot([poses[t, 0], xq_world[t, 0]], [poses[t, 1], xq_world[t, 1]], "g-", lw=0.8)
    save_figure(fig, out / "maps.png")
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 3.5))
    tt = np.arange(T) * sc.dt
    for v, name, xs in ((0, "P", poses[:T]), (1, "Q", xq_world)):
        ax.plot(tt, np.hypot(*(xs[:, :2] - truth[v][:, :2]).T), label=f"{name} joint")
    ax.plot(tt, np.hypot(*(np.asarray(alone[1][1].values.poses)[:, :2] - np.asarray(data.truth_local[1])[:, :2]).T),
            "--", label="Q alone (own frame)")
    if sc.slip_vehicle >= 0:
        ax.axvspan(sc.slip_window[0] * T * sc.dt, sc.slip_window[1] * T * sc.dt, color="orange", alpha=0.2,
                   label="bad slip")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("position error [m]")
    ax.legend(fontsize=8)
    ax.grid(True, lw=0.3)
    save_figure(fig, out / "pose_errors.png")
    plt.close(fig)

    write_metrics(out, metrics, {"compile_s": metrics["compile_plus_first_solve_s"] - metrics["solve_s"], "run_s": metrics["solve_s"]})
    log(f"wrote {out / 'maps.png'}, {out / 'pose_errors.png'}, {out / 'metrics.json'}")
    for k in ("pose_rmse_P_alone", "pose_rmse_Q_alone", "pose_rmse_P_joint", "pose_rmse_Q_joint",
              "landmark_rmse_joint", "final_chi2", "dof"):
        log(f"  {k} = {metrics[k]:.4g}")
    return 0


def main(argv=None) -> int:
    import argparse
    p = argparse.ArgumentParser(prog="jaxsam demo", description=__doc__.splitlines()[0])
    add_arguments(p)
    return run(p.parse_args(argv))

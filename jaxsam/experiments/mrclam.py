"""MR.CLAM: C-SAM of five real robots against dead reckoning, per-robot SAM and EKF SLAM.

``jaxsam mrclam DATASET_DIR --out DIR`` on any UTIAS MR.CLAM data set folder.

Pipeline (every choice is also written to ``metrics.json`` under ``"setup"``):

1. **Keyframes.** Each robot gets keyframes on a common clock at ``--rate`` Hz (default
   0.25 Hz, one per 4 s), from its first odometry row to its last measurement
   (``--t-max`` cuts a window). The ~67 Hz commanded ``(v, omega)`` is integrated with the
   constant-turn model (eq. 4) into an odometry track; the increment between two keyframes
   becomes one motion factor through its *equivalent control* (the ``[v, vlat, omega]``
   that reproduces it exactly in one step, :func:`jaxsam.horizontal.team.equivalent_control`).
2. **Time offsets.** A measurement at time ``t`` is attached to the robot's nearest keyframe
   ``k`` (``|t - t_k| <= 0.5 / rate``); the odometry track gives the robot's motion
   ``delta`` from ``t_k`` to ``t``, and the measured point is moved into keyframe ``k``'s
   body frame, ``z' = delta (+) z``. For a rendezvous the observed robot ``b`` is also
   attached to its nearest keyframe ``k_b``; its own motion from ``t_{k_b}`` to ``t``,
   ``delta_b``, is removed from the measurement, ``z'' = z' - R(psi_b - psi_a) delta_b``,
   with the relative heading taken from the current estimate (dead reckoning with
   landmark-aligned anchors first, then the first C-SAM solve).
3. **Noise** (no figure copied from elsewhere): from the Vicon ground truth of a training
   portion (the first ``--train-fraction`` of each robot's keyframes): ``sigma_v``,
   ``sigma_vlat``, ``sigma_omega`` are the RMS differences between the equivalent controls of
   the ground truth and of the odometry over keyframe intervals; ``sigma_r``, ``sigma_beta``
   the RMS range and bearing residuals of the landmark measurements against the ground
   truth. RMS values are taken after dropping samples beyond 5 robust sigmas, with floors
   (1 mm/s, 1 mrad/s, 1 mm, 0.1 mrad) so noise-free logs stay well posed. A robot without
   ground truth uses the pooled figures of the others; with no ground truth at all the
   figures come from the residuals of a first solve (variance-component scaling).
4. **Outliers.** After a first solve, measurements with chi2 above the 0.999 quantile of
   chi2(2) are masked (weight 0) and the problem is solved again.
5. **Estimators.** Dead reckoning (the keyframe chain), each robot's own SAM (its keyframes
   and the landmarks it saw), EKF SLAM per robot (same keyframe motion and measurements,
   chi2 gating), and joint C-SAM of all robots (anchors initialised by aligning the robots'
   own landmark maps).
   A robot that shares no landmark and no rendezvous with the others (e.g. all of its
   measurements spurious) keeps dead reckoning and its own SAM; its C-SAM entry is its own
   SAM, and ``setup.csam_robots`` lists the robots of the joint solve.
6. **Metrics.** ATE per robot: RMS position error at the keyframes that have ground truth,
   after the least-squares SE(2) alignment (Umeyama/Horn on positions, no scale) of that
   robot's trajectory; landmark RMSE after the same alignment (C-SAM: one alignment of all
   robots together, since they share one frame).

The library code is :mod:`jaxsam.datasets.mrclam` (loader and pipeline) and
:mod:`jaxsam.plotting.mrclam` (figures); this module parses arguments, calls them and writes
``metrics.json`` and the PNGs.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from ..datasets import mrclam as D
from ..datasets.mrclam import log as _log
from ..horizontal.team import anchors_from_landmarks
from ._common import save_figure, write_metrics

__all__ = ["add_arguments", "run", "main"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    default = D.default_data_root() / "mrclam" / "MRCLAM_Dataset6"
    parser.add_argument("dataset", nargs="?", default=str(default),
                        help=f"MR.CLAM data set folder (default {default})")
    parser.add_argument("--out", default="out/mrclam", help="output folder for PNGs and metrics.json")
    parser.add_argument("--rate", type=float, default=0.25,
                        help="keyframe rate in Hz (default 0.25: one keyframe per 4 s)")
    parser.add_argument("--t-max", type=float, default=None,
                        help="only use the first T_MAX seconds of the data set (default: all)")
    parser.add_argument("--robots", type=int, nargs="+", default=None,
                        help="robot subjects to use (default: all with odometry)")
    parser.add_argument("--train-fraction", type=float, default=0.2,
                        help="fraction of each robot's keyframes whose ground truth sets the noise")
    parser.add_argument("--linear-solver", choices=("auto", "dense", "chain", "sparse", "pcg"), default="auto",
                        help="linear solver of the Levenberg-Marquardt step (auto: chain, or pcg "
                        "when the chain's border is expensive, as with five robots' rendezvous)")
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")


def _check_out(out: Path) -> None:
    """``--out`` writable (checked before any work; created only when results are written)."""
    from ..io.atomic import OutputError

    if out.exists() and not out.is_dir():
        raise OutputError(f"--out {out}: exists and is not a folder")
    up = next(q for q in [out, *out.resolve().parents] if q.exists())
    if not os.access(up, os.W_OK | os.X_OK):
        raise OutputError(f"--out {out}: {up} is not writable")


def run(args) -> int:
    out = Path(args.out)
    _check_out(out)
    if not 0 < args.train_fraction <= 1:
        raise ValueError(f"--train-fraction must be in (0, 1], got {args.train_fraction}")
    t_start = time.perf_counter()
    _log(f"[1/6] loading {args.dataset}")
    ds = D.load_mrclam(args.dataset, robots=args.robots)
    P = D.prepare(ds, args.rate, args.t_max)
    N, T = len(P["robots"]), [len(t) for t in P["kf_t"]]
    meas = D.team_measurements(P)
    _log(f"      {N} robots, {sum(T)} keyframes at {args.rate} Hz, {len(meas.lm_robot)} landmark "
         f"and {len(meas.rdv_robot_a)} robot-robot measurements, spurious dropped "
         f"{sum(ds.spurious.values())}")
    gt_kf = [D.groundtruth_at(r.groundtruth, kt) for r, kt in zip(ds.robots, P["kf_t"])]
    has_gt = [bool(np.isfinite(g[:, 0]).sum() >= 3) for g in gt_kf]
    for s, h in zip(P["robots"], has_gt):
        if not h:
            _log(f"      robot {s}: no ground truth: estimated, reported without ATE")

    _log(f"[2/6] noise from ground truth (first {args.train_fraction:.0%} of each robot)")
    solver = args.linear_solver
    noise, noise_rep = D.estimate_noise(ds, P, args.train_fraction)
    if noise is None:
        _log("      no ground truth: noise from the residuals of a first solve")
        noise, noise_rep = D.noise_from_residuals(meas, solver)
    for s in P["robots"]:
        f = noise_rep.get(str(s))
        if f:
            _log(f"      robot {s}: sigma_v {f['sigma_v']:.4f} m/s, vlat {f['sigma_vlat']:.4f} m/s, "
                 f"omega {f['sigma_omega']:.4f} rad/s, r {f['sigma_r']:.4f} m, beta {f['sigma_beta']:.4f} rad")

    names = ("dead_reckoning", "single_sam", "ekf", "ekf_gated", "csam")
    results = {k: {f: [None] * N for f in ("poses", "lms", "ate", "align", "lm_rmse")} for k in names}
    solve_s = {"single_sam": {}, "ekf": {}}
    compile_s = {"single_sam": 0.0, "ekf": 0.0, "csam": 0.0}
    truth = ds.landmark_truth

    def score(name, i, poses, lms):
        a, Tf = D.ate_aligned(poses[:, :2], gt_kf[i][:, :2]) if has_gt[i] else (None, None)
        res = results[name]
        res["poses"][i], res["lms"][i], res["ate"][i], res["align"][i] = poses, lms, a, Tf
        if lms is not None:
            res["lm_rmse"][i] = D.landmark_rmse(lms, truth, Tf)

    for i in range(N):
        score("dead_reckoning", i, P["kf_local"][i], None)

    _log("[3/6] each robot's own SAM")
    single_local, single_maps = [None] * N, [None] * N
    n_obs = [int((meas.lm_robot == i).sum()) for i in range(N)]
    pad = (max(T), meas.num_points, (max(T) - 1, max(n_obs)))  # one compile for every robot
    for i, s in enumerate(P["robots"]):
        tp, sol, _, _, sec, _, comp = D.solve_gated(meas, noise, [i], solver, pad=pad)
        solve_s["single_sam"][str(s)] = sec
        compile_s["single_sam"] += comp
        single_local[i] = np.asarray(sol.values.poses)[:T[i]]
        single_maps[i] = D.points_of(tp, sol, meas.num_points)
        score("single_sam", i, single_local[i], single_maps[i])
        _log(f"      robot {s}: {T[i]} keyframes, {n_obs[i]} landmark rows, {int(sol.iterations)} "
             f"LM iterations, {sec:.2f} s, ATE {results['single_sam']['ate'][i]}")

    _log("[4/6] EKF SLAM per robot")
    pad_e, pad_m = D.ekf_pad(meas), D.mc_ekf_pad(meas)
    for i, s in enumerate(P["robots"]):
        t = time.perf_counter()
        poses, lms = D.ekf_slam_montecarlo(meas, i, noise[i], pad=pad_m)
        sec = time.perf_counter() - t
        if i == 0:  # first call compiles: run again for the time
            t = time.perf_counter()
            D.ekf_slam_montecarlo(meas, i, noise[i], pad=pad_m)
            compile_s["ekf"], sec = sec - (time.perf_counter() - t), time.perf_counter() - t
        solve_s["ekf"][str(s)] = sec
        score("ekf_gated", i, *D.ekf_slam(meas, i, noise[i], pad=pad_e))
        score("ekf", i, poses, lms)
        _log(f"      robot {s}: ATE {results['ekf']['ate'][i]} (chi2-gated EKF {results['ekf_gated']['ate'][i]})")

    team = D.linked_robots(meas)
    alone = [P["robots"][i] for i in range(N) if i not in team]
    _log(f"[5/6] joint C-SAM of {len(team)} robots"
         + (f"; robots {alone} share nothing with the team: their C-SAM is their own SAM" if alone else ""))
    rdv_sigmas = None
    if "rendezvous" in noise_rep:
        rdv_sigmas = (noise_rep["rendezvous"]["sigma_r"], noise_rep["rendezvous"]["sigma_beta"])
    world, csam_lms = list(single_local), single_maps[team[0]]
    lmw, rdw = np.ones(0), np.ones(0)
    solve_s["csam"] = solve_s["single_sam"][str(P["robots"][team[0]])]
    if len(team) > 1:
        anchors0 = anchors_from_landmarks(meas, single_local, robots=team, maps_local=single_maps)
        heads0 = [single_local[i][:, 2] for i in range(N)]
        for k, i in enumerate(team):
            heads0[i] = heads0[i] + anchors0[k, 2]

        def rebuild(tp, sol):
            heads = list(heads0)
            for i, w in zip(tp.robots, D.world_poses(tp, sol)):
                heads[i] = w[:, 2]
            return D.team_measurements(P, heads)

        meas = D.team_measurements(P, heads0)
        tp, sol, lmw, rdw, sec, _, comp = D.solve_gated(
            meas, noise, team, solver, poses_local=single_local, anchors0=anchors0, rebuild=rebuild,
            rdv_sigmas=rdv_sigmas)
        solve_s["csam"], compile_s["csam"] = sec, comp
        for i, w in zip(tp.robots, D.world_poses(tp, sol)):
            world[i] = w
        csam_lms = D.points_of(tp, sol, meas.num_points)
        _log(f"      {int(sol.iterations)} LM iterations, {sec:.1f} s, status {int(sol.status)}, "
             f"masked {int((lmw == 0).sum())} landmark and {int((rdw == 0).sum())} rendezvous rows")
    for i in range(N):
        score("csam", i, world[i], csam_lms if i in team else single_maps[i])
    # one alignment of the whole team (common frame) for the map
    in_gt = [i for i in team if has_gt[i]]
    ate_joint, T_joint = (D.ate_aligned(np.concatenate([world[i][:, :2] for i in in_gt]),
                                        np.concatenate([gt_kf[i][:, :2] for i in in_gt]))
                          if in_gt else (None, None))

    _log("[6/6] metrics and figures")
    names = [str(s) for s in P["robots"]]

    def per_robot(name, field="ate"):
        return {n: results[name][field][i] for i, n in enumerate(names)}

    metrics = {
        "dataset": str(ds.path),
        **{f"ate_{k}": per_robot(k) for k in ("dead_reckoning", "single_sam", "ekf", "csam", "ekf_gated")},
        "ate_csam_joint_alignment": ate_joint,
        "landmark_rmse": {"csam": D.landmark_rmse(csam_lms, truth, T_joint),
                          **{k: per_robot(k, "lm_rmse") for k in ("single_sam", "ekf", "ekf_gated")}},
        "solve_s": solve_s, "compile_s": compile_s,
        "robots_without_ground_truth": [n for n, h in zip(names, has_gt) if not h],
        "noise": noise_rep,
        "setup": {
            "keyframe_rate_hz": args.rate, "keyframes": dict(zip(names, T)),
            "t_max": args.t_max, "linear_solver": args.linear_solver,
            "csam_robots": [P["robots"][i] for i in team],
            "landmark_measurements": int(len(meas.lm_robot)),
            "rendezvous_measurements": int(len(meas.rdv_robot_a)),
            "spurious_dropped": {str(k): v for k, v in ds.spurious.items()},
            "dropped_outside_keyframe_window": int(P["dropped_outside"]),
            "masked_outliers_csam": {"landmark": int((lmw == 0).sum()), "rendezvous": int((rdw == 0).sum())},
            "time_offsets": "measurement attached to the nearest keyframe of the observer (and of the "
                            "observed robot for rendezvous); the odometry motion between keyframe and "
                            "measurement time is compensated on both sides",
            "ate": "RMS keyframe position error after per-robot least-squares SE(2) alignment "
                   "(Umeyama/Horn, no scale)",
            "total_s": time.perf_counter() - t_start,
        },
    }
    scored = [n for n, h in zip(names, has_gt) if h]
    metrics["targets"] = {
        "csam_below_single_sam_every_robot": all(metrics["ate_csam"][n] < metrics["ate_single_sam"][n] for n in scored),
        "csam_below_ekf_every_robot": all(metrics["ate_csam"][n] < metrics["ate_ekf"][n] for n in scored)}
    out.mkdir(parents=True, exist_ok=True)
    write_metrics(out, metrics)
    if not args.no_figures:
        from ..plotting.mrclam import mrclam_figures

        import matplotlib.pyplot as plt

        for name, fig in mrclam_figures(ds, P, results, gt_kf, world, csam_lms, T_joint).items():
            save_figure(fig, out / name, dpi=110)
            plt.close(fig)
    for n in names:
        f = lambda v: "  n/a " if v is None else f"{v:6.3f}"  # noqa: E731
        _log(f"      robot {n}: ATE DR {f(metrics['ate_dead_reckoning'][n])}  SAM "
             f"{f(metrics['ate_single_sam'][n])}  EKF {f(metrics['ate_ekf'][n])}  C-SAM "
             f"{f(metrics['ate_csam'][n])} m")
    _log(f"done in {time.perf_counter() - t_start:.1f} s: {out / 'metrics.json'}")
    return 0


def main(argv=None) -> int:
    from ..cli import run_guarded as _run_guarded

    p = argparse.ArgumentParser(prog="jaxsam mrclam", description=__doc__.splitlines()[0])
    add_arguments(p)
    return _run_guarded("mrclam", run, p.parse_args(argv), False)


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())

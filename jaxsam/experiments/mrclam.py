"""MR.CLAM: C-SAM of five real robots against dead reckoning, per-robot SAM and EKF SLAM.

``jaxsam mrclam DATASET_DIR --out DIR`` on any UTIAS MR.CLAM data set folder.

The pipeline (keyframes, time offsets, noise from ground truth, outlier gating, the
estimators and the aligned ATE; every choice is also written to ``metrics.json`` under
``"setup"``) is described in :mod:`jaxsam.datasets._mrclam_estimators`.

The library code is :mod:`jaxsam.datasets.mrclam` (loader and pipeline) and
:mod:`jaxsam.plotting.mrclam` (figures); this module parses arguments, calls them and writes
``metrics.json`` and the PNGs.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from ..horizontal.auto import LINEAR_SOLVERS
from ..datasets import mrclam as D
from ..datasets.mrclam import log as _log
from ..io.atomic import check_folder_writable
from ..io.report import save_figure, write_metrics

__all__ = ["add_arguments", "run"]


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
    parser.add_argument("--linear-solver", choices=LINEAR_SOLVERS, default="auto",
                        help="linear solver of the Levenberg-Marquardt step (auto: chain, or pcg "
                        "when the chain's border is expensive, as with five robots' rendezvous)")
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")


def run(args) -> int:
    out = Path(args.out)
    check_folder_writable(out)  # checked before any work; created only when results are written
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

    est = D.run_estimators(P, meas, noise, noise_rep, solver, gt_kf, has_gt, ds.landmark_truth, log=_log)
    results, world, csam_lms, team, meas = est.results, est.world, est.csam_lms, est.team, est.meas
    lmw, rdw, ate_joint, T_joint, truth = est.lm_weight, est.rdv_weight, est.ate_joint, est.T_joint, ds.landmark_truth
    solve_s, compile_s = est.solve_s, est.compile_s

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


if __name__ == "__main__":  # pragma: no cover
    import sys

    from ..cli import main

    raise SystemExit(main(["mrclam", *sys.argv[1:]]))

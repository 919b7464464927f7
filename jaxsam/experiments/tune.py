"""``jaxsam tune``: fit noise sigmas by gradient, through the SAM solve and through the EKF.

1. C-SAM, loss (b) (Laplace marginal likelihood, implicit gradient through the solve): a
   batch of simulated two-vehicle runs without the bad-slip episode (the model is then
   correctly specified); every sigma starts 3x off (x3 / x1/3 alternately); BFGS.
2. With ``--check-gradients`` (minutes), before the fit: gradient checks on one run at the initial sigmas: the implicit gradient against central
   finite differences (losses a and b) and against differentiation through unrolled
   Gauss-Newton iterations; timing (after compile) of one value-and-gradient of loss (b)
   against one plain default solve (``LevenbergMarquardt()``, as ``jaxsam.horizontal.solve``)
   of the same problem, at the initial and at the true sigmas
   (``grad_time_over_solve_time`` is the larger ratio). The expected standard error of each
   fitted ``log sigma`` (inverse observed information of the batch NLL) is reported.
3. Loss (c), the vertical EKF's innovation NLL (:mod:`jaxsam.vertical`) over its sensor
   rows (laser, IMU, gyro; the grid and rear-wheel rows re-read the filter's own map and
   are not data, see :mod:`jaxsam.tuning.ekf`) on simulated drives over the corridor: the
   filter's sigmas that have a simulated truth (``range``, ``imu``, ``gyro``, ``body``)
   start 3x off; the rest stay at their defaults.

``--quick`` fits at small settings (4 runs of 20 poses, up to 100 optimiser steps, no EKF, no
standard errors); options given explicitly are kept. Measured (2026-12-22, one core of the
2-core machine; CPU time = user + sys): from an empty cache 44 s wall (44 s CPU) on an idle
core, against 131 s wall (81 s CPU; the core shared) before this change. What takes the time
now (CPU): imports ~1.5 s; the simulation's compile ~6 s (the layout and the first run's
problem are one compiled call each); the one run's loss value-and-gradient
(:func:`jaxsam.tuning.tune.batch_value_and_grad`: compiled once, called run by run, its
program an LM solve, the exact-Newton polish, the Laplace terms and their implicit
backward, which reuses the polish's last exact Hessian) ~6 s trace and ~21 s XLA compile;
the BFGS step, which no longer holds the loss (it is handed the loss and gradient at its
``y_eval``), ~2 s; the fit's other 52 steps ~1 s. Warm cache (a second run; the command line
keeps it in ``$JAXSAM_CACHE_DIR``): 16.5 s CPU (33 s wall, the core shared), mostly tracing.
With 10 steps the fit stalled at the start; with 100 (and :func:`jaxsam.tuning.tune`
restarting BFGS after three rejected steps in a row) it ends at fitted/true 0.55 / 0.85 /
1.22 / 1.00 / 0.99 (the same iterates as before).

Writes ``params.png`` (sigma / true over iterations) and ``metrics.json``.
"""

from __future__ import annotations

import os
import time

from ..tuning.fit import SAM_FACTORS, SIGMA_NAMES  # noqa: F401  (re-exported)
from ..io.report import save_figure, write_metrics


def add_arguments(parser):
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--runs", type=int, default=32,
                        help="simulated C-SAM runs in the batch (32: expected standard error of the "
                             "worst-determined sigma, sigma_vlat, ~4.5%%)")
    parser.add_argument("--num-steps", type=int, default=100, help="poses per vehicle")
    parser.add_argument("--num-landmarks", type=int, default=24)
    parser.add_argument("--max-steps", type=int, default=60, help="optimiser steps at most")
    parser.add_argument("--ekf-runs", type=int, default=8, help="vertical EKF drives in the batch")
    parser.add_argument("--ekf-duration", type=float, default=30.0, help="s per EKF drive")
    parser.add_argument("--skip-ekf", action="store_true", help="skip loss (c)")
    parser.add_argument("--unrolled-iters", type=int, default=30,
                        help="Gauss-Newton iterations of the unrolled reference")
    parser.add_argument("--fd-step", type=float, default=1e-5, help="central-difference step in log sigma")
    parser.add_argument("--timing-reps", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true",
                        help="small settings (options left at their defaults become "
                             + ", ".join(f"--{k.replace('_', '-')} {v}" for k, v in QUICK.items() if v is not True)
                             + ", --skip-ekf; no standard errors): a small fit, its time mostly the gradient's compile")
    parser.add_argument("--check-gradients", action="store_true",
                        help="before the fit: gradients vs central differences and vs the unrolled "
                             "solve, and gradient / solve timings (minutes)")


#: What ``--quick`` sets, for the options the user left at their defaults.
QUICK = {"runs": 4, "num_steps": 20, "num_landmarks": 8, "max_steps": 100, "skip_ekf": True,
         "unrolled_iters": 5, "timing_reps": 1}


def apply_quick(args, defaults: dict) -> None:
    """``--quick``: every option of :data:`QUICK` still at its default (``defaults``: the
    parser's) takes the quick value; options given on the command line are kept."""
    if getattr(args, "quick", False):
        for k, v in QUICK.items():
            if getattr(args, k) == defaults[k]:
                setattr(args, k, v)


def run(args) -> int:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import jaxsam  # noqa: F401  (float64)

    import argparse

    from ..io.report import log

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    apply_quick(args, vars(parser.parse_args(["--out", args.out])))
    os.makedirs(args.out, exist_ok=True)

    from ..plotting.tuning import plot_sigma_history
    from ..tuning.fit import check_csam_gradients, csam_setup, fit_ekf, fit_csam

    t0 = time.perf_counter()
    setup = csam_setup(args.runs, args.num_steps, args.num_landmarks, args.seed)
    sam = {}
    if args.check_gradients:
        sam = check_csam_gradients(setup, fd_step=args.fd_step, unrolled_iters=args.unrolled_iters,
                                   timing_reps=args.timing_reps, log=log)
    fit, sam_hist = fit_csam(setup, max_steps=args.max_steps, full=not args.quick, log=log)
    sam.update(fit)
    metrics = {
        "true": sam["true"], "initial": sam["initial"], "fitted": sam["fitted"],
        "max_relative_error": sam["max_relative_error"],
        "expected_standard_error": sam["expected_standard_error"],
        "sam": sam, "quick": bool(args.quick), "checked_gradients": bool(args.check_gradients),
    }
    if args.check_gradients:
        metrics.update({
            "grad_vs_fd_max_rel_error": max(c["max_rel_error"] for c in sam["grad_checks"].values()),
            "grad_vs_unrolled_max_rel_error": sam["grad_vs_unrolled_max_rel_error"],
            "grad_time_over_solve_time": sam["grad_time_over_solve_time"]})
    ekf_hist = None
    if not args.skip_ekf:
        ekf, ekf_hist = fit_ekf(args.ekf_runs, args.ekf_duration, args.seed, max_steps=args.max_steps,
                                check_gradients=args.check_gradients, fd_step=args.fd_step, log=log)
        metrics["ekf"] = ekf
        metrics["ekf_max_relative_error"] = ekf["max_relative_error"]
        if ekf["grad_check"] is not None:
            metrics["ekf_grad_vs_fd_max_rel_error"] = ekf["grad_check"]["max_rel_error"]

    ncol = 1 if ekf_hist is None else 2
    fig, axes = plt.subplots(1, ncol, figsize=(6.5 * ncol, 4.2), squeeze=False)
    plot_sigma_history(axes[0, 0], sam_hist, SIGMA_NAMES, 0.10, f"C-SAM, Laplace NLL (b), {args.runs} runs")
    if ekf_hist is not None:
        hist, names = ekf_hist
        plot_sigma_history(axes[0, 1], hist, names, 0.15,
                           f"vertical EKF, innovation NLL (c), {args.ekf_runs} drives")
    fig.tight_layout()
    save_figure(fig, os.path.join(args.out, "params.png"), dpi=110)
    plt.close(fig)
    write_metrics(args.out, metrics, {"run_s": time.perf_counter() - t0})
    log(f"tune: wrote {args.out}/metrics.json and params.png")
    return 0

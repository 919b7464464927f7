"""``jaxsam consistency``: Monte Carlo consistency of EKF SLAM, FEJ-EKF and SAM (NEES / ANEES).

For ``--runs N`` seeded trials of a scenario (``bailey``: Tim Bailey's simulator set-up;
``huang``: Huang et al.'s circle; ``csam``: vehicle P of the two-vehicle C-SAM scenario),
runs the EKF and the FEJ-EKF at every observation epoch and SAM with the data up to each
epoch, and writes

- ``nees_pose.png``: pose ANEES (3 dof) over time, with the two-sided 95% chi-square
  bounds for the number of runs of each estimator (the plot of Bailey et al. 2006 and
  Huang et al. 2008); ``nees_landmarks.png``: the same for landmarks (2 dof, mean over the
  mapped landmarks of the per-landmark ANEES); ``heading.png``: heading standard deviation
  reported by each estimator against the RMS heading error; ``scenario.png``: the truth;
- ``metrics.json``: one entry per estimator (``ekf``, ``fej``, ``sam``) with
  ``anees_pose_final``, ``fraction_of_steps_inside_bounds`` (pose ANEES inside the 95%
  bounds), ``ate`` (mean over runs of the RMS position error of the estimate at each
  evaluated epoch, m), ``runs_per_s`` (after compile) and extras (bounds, landmark ANEES,
  NIS, RPE, the filters' fractions at the SAM epochs, timings).

SAM (``--sam-mode every``, the default) is evaluated at **every** epoch ``1..K-1`` of every
run (:func:`jaxsam.montecarlo.sam.sam_every_epoch`): each epoch adds its data exactly at
the linearisation point, and every ``--sam-relinearize`` epochs (1 = every epoch) SAM is
relinearised with ``--sam-gn-steps`` Gauss-Newton steps on the structured solve, warm-started
from the current estimate. ``--sam-mode grid`` is the older from-scratch LM solve at about
``--sam-steps`` epochs (``--sam-every``).

Several processes (hosts, or processes on one host): start the same command in each with
``--coordinator HOST:PORT --num-processes N --process-id I`` (``I = 0..N-1``; the same
``HOST:PORT``, that of process 0, everywhere). ``jax.distributed`` joins them; each process
runs its contiguous share of the seeds and the shares are gathered (run ``s`` uses
``fold_in(key, s)`` wherever it runs, so the metrics do not depend on the split); process 0
writes the figures and ``metrics.json``.

CPU: before JAX starts, :func:`jaxsam.montecarlo.runner.configure_cpu` sets ``--cpu-devices``
host devices (default 1) without XLA's intra-op thread pool (``--xla-threads`` keeps it).
On the shared 2-core machine this was the fastest set-up measured: the thread pool made
runs 5-100x slower under load, and 2 host devices were slower still.
"""

from __future__ import annotations

import numpy as np

from ..io.report import log, out_dir, save_figure, write_metrics


def add_arguments(parser):
    parser.add_argument("--scenario", choices=["bailey", "huang", "csam"], default="bailey")
    parser.add_argument("--runs", type=int, default=100, help="Monte Carlo runs of the filters (default 100)")
    parser.add_argument("--sam-runs", type=int, default=None,
                        help="runs of SAM (default: --runs in mode every, min(runs, 50) in mode grid); 0 skips SAM")
    parser.add_argument("--sam-mode", choices=["every", "grid"], default="every",
                        help="every: SAM at every epoch, incremental (default); grid: from-scratch solves on a grid")
    parser.add_argument("--sam-relinearize", type=int, default=16,
                        help="mode every: relinearise (GN on the whole problem) every k-th epoch (1: every epoch)")
    parser.add_argument("--sam-gn-steps", type=int, default=1, help="mode every: Gauss-Newton steps per relinearisation")
    parser.add_argument("--sam-steps", type=int, default=40,
                        help="about this many SAM epochs, every k-th on a grid (default 40)")
    parser.add_argument("--sam-every", type=int, default=0, help="SAM at every k-th epoch (overrides --sam-steps)")
    parser.add_argument("--batch", type=int, default=100, help="filter runs per device per compiled batch")
    parser.add_argument("--chunk", type=int, default=8, help="filter runs vmapped at a time (lax.map over chunks)")
    parser.add_argument("--sam-batch", type=int, default=25, help="SAM runs per device per compiled batch")
    parser.add_argument("--cpu-devices", type=int, default=1, help="host devices on CPU (default 1)")
    parser.add_argument("--xla-threads", action="store_true", help="keep XLA's intra-op thread pool on CPU")
    parser.add_argument("--epochs", type=int, default=0, help="truncate the scenario to this many epochs (0: all)")
    parser.add_argument("--linear-solver", choices=["auto", "chain", "dense"], default="auto",
                        help="SAM linear solver (auto: the structured chain solver when available)")
    parser.add_argument("--seed", type=int, default=0, help="base key seed")
    parser.add_argument("--out", default="jaxsam-consistency", help="output folder")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                        help="jax.distributed coordinator (process 0's address) for a run over several processes")
    parser.add_argument("--num-processes", type=int, default=1, help="processes taking part (with --coordinator)")
    parser.add_argument("--process-id", type=int, default=0, help="this process, 0..num-processes-1 (with --coordinator)")


def _scenario(args):
    from ..montecarlo.scenarios import make_scenario
    kw = {}
    if args.epochs:
        kw = {"num_steps": args.epochs} if args.scenario == "csam" else {"max_epochs": args.epochs}
    return make_scenario(args.scenario, **kw)


def run(args) -> int:
    from ..montecarlo.runner import configure_cpu, init_distributed
    cpu_note = configure_cpu(args.cpu_devices, single_thread=not args.xla_threads)
    dist_note = init_distributed(args.coordinator, args.num_processes, args.process_id)

    import jax
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import jaxsam  # noqa: F401
    from ..montecarlo.chi2 import anees_bounds
    from ..montecarlo.estimators import make_trial_fn
    from ..montecarlo.metrics import consistency_summary, estimator_metrics, fraction_inside
    from ..montecarlo.runner import monte_carlo
    from ..montecarlo.sam import default_linear_solver, epoch_grid, make_sam_every_epoch_fn

    if args.runs < 1:
        raise SystemExit("jaxsam consistency: --runs must be >= 1")
    out = out_dir(args.out)
    log(cpu_note)
    log(dist_note)
    sc = _scenario(args)
    L = sc.layout
    K = L.num_epochs
    log(f"consistency: scenario {sc.name}: {K} epochs ({(K - 1) * L.dt:.1f} s), {L.num_landmarks} landmarks, "
        f"{L.obs_pose.size} observations, {jax.device_count()} device(s), {jax.process_count()} process(es)")
    key = jax.random.PRNGKey(args.seed)
    t_filter = np.arange(1, K) * L.dt
    results, metrics = {}, {}
    for est in ("ekf", "fej"):
        res = monte_carlo(make_trial_fn(sc, est), key, args.runs, batch_per_device=args.batch,
                          chunk=args.chunk if args.chunk > 0 else None, progress=not args.no_progress, desc=est)
        s = consistency_summary(res["nees_pose"], res["nees_landmarks"])
        results[est] = (res, s)
        nis = float(np.sum(res["nis"]) / max(np.sum(res["nis_dof"]), 1))
        metrics[est] = dict(estimator_metrics(res, s), nis_per_dof=nis,
                            num_runs=args.runs, steps_evaluated=K - 1)
        log(f"{est}: ANEES pose final {s['anees_pose_final']:.2f} (95% bounds {s['bounds_pose'][0]:.2f}-"
            f"{s['bounds_pose'][1]:.2f}), inside {100 * s['fraction_of_steps_inside_bounds']:.0f}% of steps, "
            f"ATE {metrics[est]['ate']:.3f} m, {metrics[est]['runs_per_s']:.1f} runs/s")

    every_mode = args.sam_mode == "every"
    n_sam = (args.runs if every_mode else min(args.runs, 50)) if args.sam_runs is None else args.sam_runs
    every = 1 if every_mode else (args.sam_every if args.sam_every > 0 else max(1, (K - 1) // max(args.sam_steps, 1)))
    epochs = np.arange(1, K) if every_mode else epoch_grid(K, every)
    if n_sam > 0:
        ls = None if every_mode else default_linear_solver(L, args.linear_solver)
        if every_mode:
            log(f"sam: {n_sam} runs x every epoch ({K - 1}), relinearised every {args.sam_relinearize} "
                f"epoch(s) with {args.sam_gn_steps} Gauss-Newton step(s)")
            fn = make_sam_every_epoch_fn(sc, relinearize_every=args.sam_relinearize, gn_steps=args.sam_gn_steps)
            res = monte_carlo(fn, key, n_sam, batch_per_device=min(args.sam_batch, n_sam),
                              chunk=args.chunk if args.chunk > 0 else None, progress=not args.no_progress, desc="sam")
        else:
            log(f"sam: {n_sam} runs x {len(epochs)} epochs (every {every}-th of {K - 1})")
            res = monte_carlo(make_trial_fn(sc, "sam", epochs=epochs, linear_solver=ls), key, n_sam,
                              batch_per_device=min(args.sam_batch, n_sam), chunk=1, progress=not args.no_progress,
                              desc="sam")
        s = consistency_summary(res["nees_pose"], res["nees_landmarks"])
        results["sam"] = (res, s)
        em = estimator_metrics(res, s)
        metrics["sam"] = dict(
            em, ate_smoothed=float(np.mean(res["ate_smoothed"])), solves_per_s=em["runs_per_s"] * len(epochs),
            num_runs=n_sam,
            epochs_evaluated=int(len(epochs)), num_epochs=int(K - 1), epoch_list=epochs,
            epochs_note="epochs 1..K-1 estimated (epoch 0 is the known first pose, as for the filters)",
            steps_evaluated=int(len(epochs)), sam_every=int(every), mode=args.sam_mode,
            relinearize_every=int(args.sam_relinearize) if every_mode else None,
            gn_steps=int(args.sam_gn_steps) if every_mode else None,
            linear_solver="chain + landmark Schur (built in)" if every_mode else type(ls).__name__,
            converged_fraction=float(np.mean(res["status"] == 0)), mean_iterations=float(np.mean(res["iterations"])))
        log(f"sam: ANEES pose final {s['anees_pose_final']:.2f} (bounds {s['bounds_pose'][0]:.2f}-"
            f"{s['bounds_pose'][1]:.2f}, {n_sam} runs), inside {100 * s['fraction_of_steps_inside_bounds']:.0f}% "
            f"of {len(epochs)} epochs, ATE {metrics['sam']['ate']:.3f} m, {metrics['sam']['runs_per_s']:.2f} runs/s")
        # the filters at the same epochs and with SAM's number of runs, for a like-for-like view
        lo_s, hi_s = anees_bounds(n_sam, 3)
        for est in ("ekf", "fej"):
            a = np.mean(results[est][0]["nees_pose"][:n_sam][:, epochs - 1], 0)
            metrics[est]["fraction_inside_at_sam_epochs_same_runs"] = fraction_inside(a, lo_s, hi_s)
            metrics[est]["anees_pose_at_sam_epochs_same_runs"] = a

    metrics["scenario"] = dict(name=sc.name, num_epochs=K, dt=L.dt, num_landmarks=L.num_landmarks,
                               num_observations=int(L.obs_pose.size), config=sc.info["config"],
                               devices=jax.device_count(), processes=jax.process_count(), seed=args.seed,
                               cpu_setup=cpu_note, distributed=dist_note)
    if jax.process_index() != 0:
        return 0

    from ..plotting.consistency import plot_anees, plot_heading, plot_scenario

    times = {est: (t_filter if est != "sam" else epochs * L.dt) for est in results}
    for kind, dof, fname in (("pose", 3, "nees_pose.png"), ("landmarks", 2, "nees_landmarks.png")):
        fig, ax = plt.subplots(figsize=(8, 4.5))
        plot_anees(ax, results, times, kind, dof, f"{sc.name}: {kind} ANEES over time")
        save_figure(fig, out / fname)
        plt.close(fig)
    fig, ax = plt.subplots(figsize=(8, 4.5))
    plot_heading(ax, results, times, f"{sc.name}: heading uncertainty vs actual error")
    save_figure(fig, out / "heading.png")
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 5))
    plot_scenario(ax, sc.info["truth"], sc.info["landmarks"], f"{sc.name}: {K} epochs, {L.num_landmarks} landmarks")
    save_figure(fig, out / "scenario.png")
    plt.close(fig)

    write_metrics(out, metrics)
    log(f"consistency: wrote {out}/metrics.json and 4 figures")
    return 0

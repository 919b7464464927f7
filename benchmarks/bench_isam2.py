"""SAM at every epoch: jaxsam (vmap over runs) against GTSAM iSAM2 on the same runs.

    . .venv/bin/activate
    python benchmarks/bench_isam2.py                           # Bailey, 500 runs of each, one core each
    python benchmarks/bench_isam2.py --runs 64 --isam-runs 16 --relinearize 1 4 16 --json out.json
    python benchmarks/bench_isam2.py --cpu-devices 2           # jaxsam on 2 host devices (2 cores)

Both estimate, at every epoch ``t = 1..K-1`` of every run, pose ``t`` given the data up to
``t`` and its marginal covariance (the filtering marginal), from the same simulated trials
(run ``s`` is ``fold_in(PRNGKey(seed), s)``):

- jaxsam: :func:`jaxsam.montecarlo.sam.sam_every_epoch` (incremental, exact at the
  linearisation point; relinearised every ``--relinearize`` epochs with ``--gn-steps``
  structured Gauss-Newton steps), also the marginals of every landmark at every epoch;
  timed after compile (batches after the first, :func:`jaxsam.montecarlo.runner.monte_carlo`;
  the simulation of each run is inside the timed function). ``--cpu-devices 1`` (default):
  one host device, one thread, like iSAM2; ``2``: the batch sharded over 2 host devices.
- iSAM2 (GTSAM's defaults: relinearize threshold 0.1, skip 10, Cholesky): one ``update``
  per epoch with that epoch's between factor and range-bearing factors, then
  ``calculateEstimatePose2`` and ``marginalCovariance`` of pose ``t`` (``--isam-landmarks``:
  also every landmark's marginal, like jaxsam). Observations as range and bearing
  (``BearingRangeFactor2D``, diagonal ``sigma_b``, ``sigma_r``); jaxsam uses the same
  measurements in the Cartesian form of paper eq. 9-11. Single thread, the simulation not
  timed.

Both are timed in the same process, one after the other, in wall seconds and in this
process's CPU seconds (``runs_per_cpu_s``: the figure that survives a shared, overloaded
machine; jaxsam's CPU seconds are summed over its devices); the load average is printed
with each figure (compare the two in one run, not across runs). jaxsam's timed call reuses
the compile of a first call of one batch, so every batch of it is timed.
"""

from __future__ import annotations

import argparse
import json
import time


def _load():
    return " ".join(open("/proc/loadavg").read().split()[:3])


def isam2_run(layout, trial, cfg, landmark_marginals=False):
    """iSAM2 over one trial: ``(poses (K-1, 3), covs (K-1, 3, 3), seconds)``."""
    import gtsam
    import numpy as np

    from jaxsam.montecarlo.sam import _between_cov
    X = lambda i: gtsam.symbol("x", int(i))  # noqa: E731
    L = lambda j: gtsam.symbol("l", int(j))  # noqa: E731
    inc = np.asarray(trial.increments)
    cov = np.asarray(__import__("jax").vmap(_between_cov)(trial.increments, trial.increment_cov))
    z = np.asarray(trial.obs_z)
    rng, brg = np.hypot(z[:, 0], z[:, 1]), np.arctan2(z[:, 1], z[:, 0])
    nm = gtsam.noiseModel.Diagonal.Sigmas(np.array([cfg.sigma_b, cfg.sigma_r]))
    K = layout.num_epochs
    obs_pose, obs_lm = np.asarray(layout.obs_pose), np.asarray(layout.obs_landmark)
    starts = np.searchsorted(obs_pose, np.arange(K + 1))
    x0 = np.asarray(layout.x0)
    noises = [gtsam.noiseModel.Gaussian.Covariance(c) for c in cov]
    out_x, out_c = np.zeros((K - 1, 3)), np.zeros((K - 1, 3, 3))
    t0 = time.perf_counter()
    isam = gtsam.ISAM2(gtsam.ISAM2Params())
    g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    g.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(*x0), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
    v.insert(X(0), gtsam.Pose2(*x0))
    isam.update(g, v)
    est = gtsam.Pose2(*x0)
    seen = set()
    for t in range(1, K):
        g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        g.add(gtsam.BetweenFactorPose2(X(t - 1), X(t), gtsam.Pose2(*inc[t - 1]), noises[t - 1]))
        xt = est.compose(gtsam.Pose2(*inc[t - 1]))
        v.insert(X(t), xt)
        for k in range(starts[t], starts[t + 1]):
            j = int(obs_lm[k])
            if j not in seen:
                seen.add(j)
                v.insert(L(j), xt.transformFrom(gtsam.Point2(*z[k])))
            g.add(gtsam.BearingRangeFactor2D(X(t), L(j), gtsam.Rot2(brg[k]), rng[k], nm))
        isam.update(g, v)
        est = isam.calculateEstimatePose2(X(t))
        out_x[t - 1] = (est.x(), est.y(), est.theta())
        out_c[t - 1] = isam.marginalCovariance(X(t))
        if landmark_marginals:
            for j in seen:
                isam.marginalCovariance(L(j))
    return out_x, out_c, time.perf_counter() - t0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=500, help="jaxsam runs (timed after the first batch)")
    p.add_argument("--isam-runs", type=int, default=500, help="iSAM2 runs (the first of the same seeds)")
    p.add_argument("--batch", type=int, default=50, help="jaxsam runs per compiled batch (per device)")
    p.add_argument("--cpu-devices", type=int, default=1, help="jaxsam host devices (one thread each)")
    p.add_argument("--chunk", type=int, default=0, help="jaxsam runs vmapped at a time (0: the whole batch)")
    p.add_argument("--relinearize", type=int, nargs="+", default=[16], help="jaxsam: relinearise every k epochs")
    p.add_argument("--gn-steps", type=int, default=1)
    p.add_argument("--isam-landmarks", action="store_true", help="iSAM2 also reads every landmark marginal")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)

    from jaxsam.montecarlo.runner import configure_cpu
    print(configure_cpu(args.cpu_devices), flush=True)
    import jax
    import numpy as np

    import jaxsam  # noqa: F401
    from jaxsam.montecarlo.chi2 import anees_bounds
    from jaxsam.montecarlo.metrics import consistency_summary, fraction_inside, pose_nees
    from jaxsam.montecarlo.runner import monte_carlo, run_keys
    from jaxsam.montecarlo.sam import make_sam_every_epoch_fn
    from jaxsam.montecarlo.scenarios import make_scenario

    sc = make_scenario("bailey")
    L = sc.layout
    K = L.num_epochs
    cfg = sc.info["config"]
    cfg = type("C", (), cfg)
    key = jax.random.PRNGKey(args.seed)
    print(f"bailey: {K} epochs, {L.num_landmarks} landmarks, {L.obs_pose.size} observations", flush=True)
    rows = []
    for R in args.relinearize:
        fn = make_sam_every_epoch_fn(sc, relinearize_every=R, gn_steps=args.gn_steps)
        bpd = min(args.batch, args.runs)
        t0 = time.perf_counter()   # compile (and one batch): the same compiled batch serves the timed call
        monte_carlo(fn, key, bpd * jax.device_count(), batch_per_device=bpd, chunk=args.chunk or None, progress=False)
        compile_s = time.perf_counter() - t0
        l0 = _load()
        t0, c0 = time.perf_counter(), time.process_time()
        res = monte_carlo(fn, key, args.runs, batch_per_device=bpd, chunk=args.chunk or None, progress=False)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        s = consistency_summary(res["nees_pose"], res["nees_landmarks"])
        rows.append(dict(estimator=f"jaxsam R={R} G={args.gn_steps}", devices=jax.device_count(), runs=args.runs,
                         seconds_after_compile=round(wall, 2), cpu_seconds=round(cpu, 2),
                         compile_and_first_batch_s=round(compile_s, 2), runs_per_s=round(args.runs / wall, 3),
                         runs_per_cpu_s=round(args.runs / cpu, 3),
                         fraction_inside=round(s["fraction_of_steps_inside_bounds"], 4),
                         anees_final=round(s["anees_pose_final"], 3), ate=float(np.mean(res["ate"])),
                         load_before=l0, load_after=_load()))
        print(json.dumps(rows[-1]), flush=True)
        nees_j = res["nees_pose"]
    # iSAM2 on the first isam-runs of the same seeds
    sim = jax.jit(sc.simulate)
    keys = run_keys(key, np.arange(args.isam_runs))
    l0 = _load()
    nees, secs, cpu = [], 0.0, 0.0
    for i in range(args.isam_runs):
        tr = jax.block_until_ready(sim(keys[i]))
        c0 = time.process_time()
        x, c, dt = isam2_run(L, tr, cfg, args.isam_landmarks)
        cpu += time.process_time() - c0
        secs += dt
        nees.append(np.asarray(pose_nees(tr.truth[1:], x, c)))
    nees = np.stack(nees)
    n = args.isam_runs
    lo, hi = anees_bounds(n, 3)
    jlo, jhi = anees_bounds(n, 3)
    rows.append(dict(estimator="gtsam iSAM2" + (" +landmark marginals" if args.isam_landmarks else ""), runs=n,
                     seconds=round(secs, 2), cpu_seconds=round(cpu, 2), runs_per_s=round(n / secs, 3),
                     runs_per_cpu_s=round(n / cpu, 3),
                     fraction_inside=round(fraction_inside(np.mean(nees, 0), lo, hi), 4),
                     anees_final=round(float(np.mean(nees[:, -1])), 3), load_before=l0, load_after=_load()))
    print(json.dumps(rows[-1]), flush=True)
    rows.append(dict(estimator=f"jaxsam (last setting), same {n} runs", runs=n,
                     fraction_inside=round(fraction_inside(np.mean(nees_j[:n], 0), jlo, jhi), 4)))
    print(json.dumps(rows[-1]), flush=True)
    if args.json:
        from jaxsam.io.report import write_json

        write_json(args.json, rows)  # atomic; NaN as null
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Monte Carlo throughput of the EKF / FEJ-EKF (and optionally SAM) on a consistency scenario.

    . .venv/bin/activate
    python benchmarks/bench_montecarlo.py                          # Bailey, 500 runs, EKF and FEJ
    python benchmarks/bench_montecarlo.py --chunks 1 8 32 --runs 128   # chunk sweep
    python benchmarks/bench_montecarlo.py --devices 1 --no-single-thread  # JAX's default threading

Times one compile (first batch, compile included) and then all ``--runs`` runs again with the
compiled function (seeds ``runs..2*runs-1``, so no cached result), and prints the load average
before and after each measurement. The CPU set-up (host devices, intra-op threads) is
:func:`jaxsam.montecarlo.runner.configure_cpu`, done before JAX starts, as in
``jaxsam consistency``.
"""

from __future__ import annotations

import argparse
import json
import os
import time


def _load():
    return " ".join(open("/proc/loadavg").read().split()[:3])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="bailey", choices=["bailey", "huang", "csam"])
    p.add_argument("--runs", type=int, default=500)
    p.add_argument("--estimators", nargs="+", default=["ekf", "fej"], choices=["ekf", "fej", "sam"])
    p.add_argument("--batch", type=int, default=0, help="runs per device per call (0: runs / devices)")
    p.add_argument("--chunks", type=int, nargs="+", default=[8], help="vmap widths inside a device (0: one vmap)")
    p.add_argument("--devices", type=int, default=1, help="host devices (default 1: 2 were much slower on the shared 2-core machine)")
    p.add_argument("--no-single-thread", action="store_true", help="keep XLA's intra-op thread pool")
    p.add_argument("--sam-every", type=int, default=8, help="SAM: every k-th epoch")
    p.add_argument("--json", default=None, help="also write the results here")
    args = p.parse_args(argv)

    from jaxsam.montecarlo.runner import configure_cpu
    print(configure_cpu(args.devices, single_thread=not args.no_single_thread), flush=True)

    import jax
    import numpy as np

    import jaxsam  # noqa: F401
    from jaxsam.montecarlo.estimators import make_trial_fn
    from jaxsam.montecarlo.runner import monte_carlo
    from jaxsam.montecarlo.sam import default_linear_solver, epoch_grid
    from jaxsam.montecarlo.scenarios import make_scenario

    sc = make_scenario(args.scenario)
    L = sc.layout
    nd = jax.device_count()
    print(f"{sc.name}: {L.num_epochs} epochs, {L.num_landmarks} landmarks, {L.obs_pose.size} observations; "
          f"{nd} device(s); cores {os.cpu_count()}", flush=True)
    rows = []
    key = jax.random.PRNGKey(0)
    for est in args.estimators:
        kw = {}
        if est == "sam":
            kw = dict(epochs=epoch_grid(L.num_epochs, args.sam_every), linear_solver=default_linear_solver(L))
        fn = make_trial_fn(sc, est, **kw)
        for ch in args.chunks:
            bpd = args.batch or -(-args.runs // nd)
            chunk = None if ch == 0 else ch
            l0 = _load()
            t = time.perf_counter()
            first = monte_carlo(fn, key, nd * bpd, batch_per_device=bpd, chunk=chunk, progress=False)
            t_first = time.perf_counter() - t
            # same compiled shapes, new seeds: the after-compile time of args.runs runs
            t = time.perf_counter()
            res = monte_carlo(fn, jax.random.fold_in(key, 1), args.runs, batch_per_device=bpd, chunk=chunk,
                              progress=False)
            wall = time.perf_counter() - t
            l1 = _load()
            row = dict(estimator=est, chunk=ch, devices=nd, batch_per_device=bpd, runs=args.runs,
                       first_call_s=round(t_first, 2), compile_s=round(first.compile_seconds, 2),
                       wall_after_compile_s=round(wall, 2), runs_per_s=round(args.runs / wall, 2),
                       load_before=l0, load_after=l1,
                       anees_pose_final=float(np.mean(res["nees_pose"][:, -1])))
            rows.append(row)
            print(json.dumps(row), flush=True)
    if args.json:
        from jaxsam.io.report import write_json

        write_json(args.json, rows)  # atomic; NaN as null
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

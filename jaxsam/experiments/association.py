"""``jaxsam association``: rendezvous validation and landmark association without ids.

Sweeps the share of spurious rendezvous candidates (wrong-time pairs and vehicle-sized
landmarks mistaken for the other vehicle) over ``--rates``, with clutter and missed
detections (:mod:`jaxsam.simulation.association`). Per trial, each vehicle's sub-map is
built once from its unlabelled detections (JCBB); per rate, rendezvous are validated
(mutual check, PCM maximum consistent set, gating), the maps aligned, Q's landmarks merged
into P's (JCBB on the joint marginals) and the joint problem re-solved
(:mod:`jaxsam.association.pipeline`). The oracle is the same joint problem with the true
association (true ids, true rendezvous only).

Writes ``metrics.json``: ``sweep``, a list of entries (means over trials) with
``outlier_rate``, ``rendezvous_precision``, ``rendezvous_recall``,
``landmark_association_f1`` (pairwise over all detections of both vehicles),
``joint_map_rmse`` and ``joint_map_rmse_oracle`` (m), plus ``within_vehicle_f1``,
``cross_map_f1``, ``aligned_fraction``; ``all_rejected_case`` (trial 0 with only the
one-sided spurious candidates of the largest rate: the sub-maps must stay separate and say
so) and ``targets``. Figures:
``association_sweep.png`` (precision/recall/F1 and RMSE vs outlier rate) and
``association_map.png`` (the joint map of one trial at the middle rate).
"""

from __future__ import annotations

import warnings

import numpy as np

from ..log import progress
from ..io.report import Timer, log, out_dir, save_figure, write_metrics


def add_arguments(parser):
    parser.add_argument("--out", default="jaxsam-association", help="output folder")
    parser.add_argument("--trials", type=int, default=2, help="Monte Carlo trials per rate (default 2)")
    parser.add_argument("--rates", type=float, nargs="+", default=[0.0, 0.1, 0.2, 0.3, 0.4],
                        help="spurious shares of the rendezvous candidates (default 0 .. 0.4)")
    parser.add_argument("--seed", type=int, default=0, help="first trial seed")
    parser.add_argument("--steps", type=int, default=100, help="poses per vehicle (default 100)")
    parser.add_argument("--landmarks", type=int, default=24, help="landmarks (default 24)")
    parser.add_argument("--clutter", type=float, default=0.3, help="clutter returns per scan (default 0.3)")
    parser.add_argument("--p-miss", type=float, default=0.1, help="missed-detection probability (default 0.1)")
    parser.add_argument("--window", type=int, default=10, help="sub-map re-solve period (steps, default 10)")
    parser.add_argument("--method", choices=["jcbb", "nn"], default="jcbb", help="landmark association")


def _mean(xs):
    xs = [x for x in xs if x is not None and np.isfinite(x)]
    return float(np.mean(xs)) if xs else float("nan")


def run(args) -> int:
    import jax
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import jaxsam  # noqa: F401
    from ..association.pipeline import associate_two_vehicles, build_submap, evaluate, oracle_two_vehicles
    from ..simulation.association import AssociationScenario, make_association_layout, simulate_association
    from ..simulation.two_vehicles import Scenario

    bad = [r for r in args.rates if not 0.0 <= r < 1.0]
    if bad or not 0.0 <= args.p_miss < 1.0 or args.clutter < 0:
        raise ValueError(f"--rates must be in [0, 1) (got {bad}), --p-miss in [0, 1), --clutter >= 0")
    base = Scenario(num_steps=args.steps, num_landmarks=args.landmarks, max_rendezvous=10, slip_vehicle=-1)
    cfgs = {r: AssociationScenario(base=base, outlier_rate=r, clutter_per_scan=args.clutter, p_miss=args.p_miss)
            for r in args.rates}
    try:
        layouts = {r: make_association_layout(c) for r, c in cfgs.items()}
    except ValueError as e:
        if "vehicle_like_fraction" not in str(e):
            raise
        raise ValueError(f"--landmarks {args.landmarks} / --steps {args.steps}: no landmark of the "
                         "vehicle's size is ever seen, so no spurious rendezvous can be made for "
                         f"--rates {max(args.rates)}; raise --landmarks or --steps, or lower "
                         "--rates") from None
    out = out_dir(args.out)
    per_rate = {r: [] for r in args.rates}
    keep = None
    timings = {"submaps_s": 0.0, "joint_s": 0.0, "oracle_s": 0.0}
    all_rejected = None
    for k in progress(range(args.trials), desc="association: trials"):
        key = jax.random.PRNGKey(args.seed + k)
        r0 = args.rates[0]
        d0 = simulate_association(key, cfgs[r0], layouts[r0])
        with Timer() as t:
            subs = tuple(build_submap(cfgs[r0], d0, v, method=args.method, window=args.window) for v in range(2))
        timings["submaps_s"] += t.s
        with Timer() as t:
            orc = evaluate(oracle_two_vehicles(cfgs[r0], d0), d0, layouts[r0])
        timings["oracle_s"] += t.s
        log(f"trial {k}: sub-maps {subs[0].in_use.sum()} + {subs[1].in_use.sum()} landmarks; "
            f"oracle RMSE {orc['joint_map_rmse']:.3f} m")
        for r in args.rates:
            d = simulate_association(key, cfgs[r], layouts[r])  # same detections, other candidates
            with Timer() as t:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    res = associate_two_vehicles(cfgs[r], d, subs, method=args.method)
            timings["joint_s"] += t.s
            m = evaluate(res, d, layouts[r])
            m["joint_map_rmse_oracle"] = orc["joint_map_rmse"]
            per_rate[r].append(m)
            log(f"  rate {r:.2f}: precision {m['rendezvous_precision']:.3f} recall {m['rendezvous_recall']:.3f} "
                f"F1 {m['landmark_association_f1']:.3f} RMSE {m['joint_map_rmse']:.3f} ({res.message})")
            if k == 0 and (keep is None or abs(r - 0.2) < abs(keep[0] - 0.2)):
                keep = (r, res, d)
        if k == 0:
            # no silent failure: only the one-sided spurious candidates of the largest rate
            rmax = max(args.rates)
            d_max = simulate_association(key, cfgs[rmax], layouts[rmax])
            first = 2 * layouts[rmax].base.rdv_time.size + 2 * layouts[rmax].num_wrong_time
            import jax.numpy as jnp
            d_bad = d_max._replace(cand_valid=d_max.cand_valid & (jnp.arange(d_max.cand_valid.size) >= first))
            with warnings.catch_warnings(record=True) as w:
                warnings.simplefilter("always")
                res_bad = associate_two_vehicles(cfgs[rmax], d_bad, subs, method=args.method)
            all_rejected = dict(aligned=bool(res_bad.aligned), message=res_bad.message,
                                warned=any("sub-maps stay separate" in str(x.message) for x in w))
            log(f"all-spurious case: aligned={res_bad.aligned}: {res_bad.message}")

    keys = ["rendezvous_precision", "rendezvous_recall", "landmark_association_f1", "joint_map_rmse",
            "joint_map_rmse_oracle", "within_vehicle_f1", "cross_map_f1", "num_false_landmarks"]
    sweep = []
    for r in args.rates:
        e = {"outlier_rate": float(r), "num_trials": len(per_rate[r]),
             "aligned_fraction": float(np.mean([m["aligned"] for m in per_rate[r]]))}
        e.update({kk: _mean([m[kk] for m in per_rate[r]]) for kk in keys})
        e["num_candidates"] = int(np.size(simulate_association(jax.random.PRNGKey(0), cfgs[r], layouts[r]).cand_valid))
        sweep.append(e)
    r20 = min(sweep, key=lambda e: abs(e["outlier_rate"] - 0.2))
    targets = {
        "rate": r20["outlier_rate"],
        "precision_ge_0.95": r20["rendezvous_precision"] >= 0.95,
        "recall_ge_0.9": r20["rendezvous_recall"] >= 0.9,
        "rmse_within_10pct_of_oracle": r20["joint_map_rmse"] <= 1.1 * r20["joint_map_rmse_oracle"],
        "landmark_f1_ge_0.95": r20["landmark_association_f1"] >= 0.95,
        "all_rejected_stays_separate": bool(all_rejected and not all_rejected["aligned"] and all_rejected["warned"]),
    }
    metrics = dict(sweep=sweep, targets=targets, all_rejected_case=all_rejected, timings=timings,
                   config=dict(trials=args.trials, steps=args.steps, landmarks=args.landmarks,
                               clutter_per_scan=args.clutter, p_miss=args.p_miss, window=args.window,
                               method=args.method, seed=args.seed))
    write_metrics(out, metrics)

    from ..plotting.association import plot_association_sweep, plot_joint_map

    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    plot_association_sweep(ax, sweep)
    fig.tight_layout()
    save_figure(fig, out / "association_sweep.png")
    plt.close(fig)
    if keep is not None:
        r, res, d = keep
        fig, ax = plt.subplots(figsize=(6.5, 5.5))
        plot_joint_map(ax, res, d, layouts[r].base.landmarks, base.num_steps, f"joint map, spurious share {r:.2f}")
        save_figure(fig, out / "association_map.png")
        plt.close(fig)
    log(f"wrote {out / 'metrics.json'}; targets: {targets}")
    return 0

"""``jaxsam vertical``: the vertical EKF against its baselines (paper Fig. 16-17, sec. IV.B-C).

Simulates ``--runs`` seeded drives over the corridor (flat, a small uphill, a plateau, a
steeper slope, level again), along a road with a curb and gravel, or over rough ground (a
Gaussian height field of ``--terrain-sigma`` m and ``--terrain-length`` m, one terrain per
run; the filter's prior and ground noise follow that roughness,
:mod:`jaxsam.vertical._roughness`), filters them all in one vmapped call, runs the
flat-ground and IMU-only baselines, and writes

- ``fig16_pitch.png``: body pitch over run 0 (truth, EKF with 2 sigma, IMU, flat ground);
- ``fig17_ground_profile.png``: the ground profile of run 0 (truth, EKF, baselines) and its
  error, with the surface irregularities the filter flagged;
- ``anees.png``: the ANEES over time with its 95% chi-square bounds;
- ``metrics.json``: ``ground_rmse_ekf``, ``ground_rmse_flat``, ``ground_rmse_imu`` (m, RMS
  over all runs of the final ground profile against the truth, on the cells from the start
  to the last front-wheel position), ``pitch_rmse_ekf``, ``pitch_rmse_imu`` (deg, over all
  steps and runs), ``anees`` (time mean of the per-step ANEES, normalised by the state size;
  a ground element whose beam meets nothing has no truth and is left out of that step's
  NEES and its size) and ``anees_bounds`` (its per-step two-sided 95% bounds with every
  state defined), plus extras (medians,
  fraction of steps inside the bounds, flat-ground pitch, timings, flags), and
  ``lost_track_fraction``: the fraction of runs whose pitch error stays beyond 3 sigma or
  2 deg for more than 1 s (:func:`jaxsam.vertical.lost_track`), with ``reinit_per_run``
  (the filter's own lost-track re-initialisations), ``nees_by_state`` (each state's mean
  ``e^2 / P`` over runs and steps) and ``start_tilt_sigma_deg``.

``--start-tilt`` tilts the whole world of each run by a random angle about the start (std in
degrees, or ``prior``: the filter prior's wheel-line sigma). The scenarios are level at the
start, while the prior allows the start patch a tilt; a NEES test assumes the truth drawn
from the prior, which ``--start-tilt prior`` does (the sensor draws stay those of the level
runs).
"""

from __future__ import annotations

import numpy as np

from ._common import Timer, log, out_dir, save_figure, write_metrics



def add_arguments(parser):
    from ..simulation.vertical import SCENARIOS
    parser.add_argument("--scenario", choices=SCENARIOS, default="corridor",
                        help="corridor (paper Fig. 14-17), curb road (Fig. 18-19) or rough ground")
    parser.add_argument("--runs", type=int, default=200,
                        help="Monte Carlo drives, filtered in one vmapped call (default 200)")
    parser.add_argument("--duration", type=float, default=60.0, help="drive length (s)")
    parser.add_argument("--terrain-sigma", type=float, default=0.03,
                        help="rough: height std of the ground (m, default 0.03)")
    parser.add_argument("--terrain-length", type=float, default=0.3,
                        help="rough: correlation length of the ground (m, default 0.3)")
    parser.add_argument("--noise", action="append", default=[], metavar="NAME=SIGMA",
                        help="override one filter noise sigma of jaxsam.vertical.NoiseParams "
                             "(SI units, after the scenario's defaults; repeatable), e.g. "
                             "--noise slope=0.011")
    parser.add_argument("--start-tilt", default="0", metavar="DEG|prior",
                        help="std (deg) of a random tilt of the whole world per run, about the "
                             "start; 'prior' = the filter prior's wheel-line sigma (the truth "
                             "drawn from the prior, as a NEES test assumes; default 0: the "
                             "scenario as built, level at the start)")
    parser.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    parser.add_argument("--out", default="jaxsam-vertical", help="output folder")


def _override_noise(params, specs):
    """``params`` with the ``NAME=SIGMA`` overrides of ``--noise`` (clear errors)."""
    fields = params._fields
    for spec in specs:
        name, sep, value = spec.partition("=")
        if not sep or name not in fields:
            raise SystemExit(f"--noise {spec!r}: expected NAME=SIGMA with NAME one of "
                             f"{', '.join(fields)}")
        try:
            sigma = float(value)
        except ValueError:
            raise SystemExit(f"--noise {spec!r}: {value!r} is not a number") from None
        if not (np.isfinite(sigma) and sigma > 0):
            raise SystemExit(f"--noise {spec!r}: a sigma must be finite and > 0")
        params = params._replace(**{name: sigma})
    return params


def _start_tilt_sigma(spec, prior) -> float:
    """``--start-tilt``: ``prior`` (the prior's wheel-line sigma, rad) or a std in degrees."""
    from ..vertical import model as M
    if spec == "prior":
        cov = np.asarray(prior.cov)
        return float(np.sqrt(cov[M.I_THETA_R, M.I_THETA_R] - cov[M.I_THETA_S, M.I_THETA_S]))
    try:
        deg = float(spec)
    except ValueError:
        raise SystemExit(f"--start-tilt {spec!r}: expected a std in degrees or 'prior'") from None
    if not (np.isfinite(deg) and deg >= 0):
        raise SystemExit(f"--start-tilt {spec!r}: the std must be finite and >= 0 deg")
    return deg * np.pi / 180.0


def run(args) -> int:
    import jax
    import jax.numpy as jnp
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import jaxsam  # noqa: F401  (float64)
    from .. import vertical as V
    from ..montecarlo.metrics import chi2_per_dof_bounds
    from ..simulation import vertical as SV
    from ..simulation.terrain import tilted

    if args.runs < 1:
        raise SystemExit("--runs must be >= 1")
    if not args.duration > 0:
        raise SystemExit("--duration must be > 0 s")
    out = out_dir(args.out)
    key = jax.random.PRNGKey(args.seed)
    k_ter, k_runs = jax.random.split(key)
    rough = args.scenario == "rough"
    ts, tl = (args.terrain_sigma, args.terrain_length) if rough else (0.0, 1.0)
    if rough and not (ts >= 0 and tl > 0):
        raise SystemExit("--terrain-sigma must be >= 0 and --terrain-length > 0 m")
    terrain_of = lambda k: SV.scenario_terrain(args.scenario, k, terrain_sigma=ts,  # noqa: E731
                                               terrain_length=tl)[0]
    terrain, y = SV.scenario_terrain(args.scenario, k_ter, terrain_sigma=ts, terrain_length=tl)
    vehicle = V.Vehicle()
    drive = SV.DriveConfig(duration=args.duration, y=y)
    N, T = args.runs, drive.n_steps
    log(f"{args.scenario}: {N} runs x {T} steps of {drive.dt} s ({args.duration} s drive)")

    prior = V.default_prior(vehicle, x_front=drive.x_start, **V.roughness_prior_sigmas(vehicle, ts, tl))
    sigma_tilt = _start_tilt_sigma(args.start_tilt, prior)
    keys = jax.random.split(k_runs, N)
    kt = jax.random.split(k_ter, N)
    terrains = jax.vmap(terrain_of)(kt) if rough else None   # rough: one terrain per run
    # the world's tilt per run (its own key: the sensor draws are those of --start-tilt 0)
    tilts = sigma_tilt * jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(k, 7), ()))(keys)

    def sim_one(k, kk, tilt):
        ter = tilted(terrain_of(kk) if rough else terrain, tilt, drive.x_start)
        tr, inp = SV.simulate_drive(k, ter, vehicle, drive)
        return tr, inp, SV.ground_height_along(ter, drive.x_start, y)

    with Timer() as t_sim:
        truth, inputs, z_start = jax.jit(jax.vmap(sim_one))(keys, kt, tilts)
        jax.block_until_ready(inputs)
    log(f"simulated in {t_sim.s:.1f} s" + (f" (world tilted per run, std {sigma_tilt * 180 / np.pi:.3f} deg)"
                                          if sigma_tilt > 0 else ""))
    cfg = V.config_for(jax.tree.map(lambda a: a[0], inputs), vehicle, prior,
                       grid_resolution=0.05, **V.roughness_config(ts, tl))
    params = _override_noise(V.roughness_noise(ts, tl), args.noise)
    x_true = jax.vmap(SV.truth_states)(truth)
    # the run's height datum is its start height (rough: different per run)
    priors = jax.vmap(lambda z: prior._replace(z_front=z))(z_start)

    filt = jax.jit(jax.vmap(lambda i, tr, pr: V.vertical_filter(params, i, vehicle, pr, cfg,
                                                                  truth=tr)))
    with Timer() as t_compile:
        est = filt(inputs, x_true, priors)
        jax.block_until_ready(est)
    with Timer() as t_filter:
        est = filt(inputs, x_true, priors)
        jax.block_until_ready(est)
    log(f"EKF: compile + run {t_compile.s:.1f} s, run {t_filter.s:.2f} s for {N} runs")
    imu = jax.jit(jax.vmap(lambda i, pr: V.imu_only(i, vehicle, cfg, pr)))(inputs, priors)
    flat = jax.jit(jax.vmap(lambda i, pr: V.flat_ground(i, vehicle, cfg, pr)))(inputs, priors)

    # ---- ground profiles (final grids) against the truth, on a common set of cells
    gx = np.asarray(est.grid.x)
    if rough:
        z_true = np.asarray(jax.vmap(lambda t, x: SV.ground_height_along(t, x, y))(
            terrains, jnp.asarray(gx)))
    else:
        z_true = np.asarray(SV.ground_height_along(terrain, jnp.asarray(gx), y))
    z_true = z_true - np.tan(np.asarray(tilts))[:, None] * (gx - drive.x_start)   # as tilted()
    written_ekf = np.asarray((est.grid.writer >= 0) & (est.grid.step >= 0))
    written_imu = np.asarray((imu.grid.writer >= 0) & (imu.grid.step >= 0))
    x_end = np.asarray(est.x_front[:, -1])[:, None]
    cells = written_ekf & written_imu & (gx >= drive.x_start) & (gx <= x_end)
    z0 = np.asarray(z_start)[:, None]

    def rms(err, mask):
        return float(np.sqrt(np.sum(np.where(mask, err, 0.0) ** 2) / max(np.sum(mask), 1)))

    z_ekf, z_imu = np.asarray(est.grid.z), np.asarray(imu.grid.z)
    g_ekf = rms(z_ekf - z_true, cells)
    g_imu = rms(z_imu - z_true, cells)
    g_flat = rms(z0 - z_true, cells)
    # IMU-only with its bias removed (the truth's): how much of its error is the bias
    per_run_ekf = [rms((z_ekf - z_true)[r], cells[r]) for r in range(N)]

    deg = 180.0 / np.pi
    th_true = np.asarray(truth.theta_r)
    th_ekf = np.asarray(est.mean[..., V._model.I_THETA_R])
    p_ekf = float(np.sqrt(np.mean((th_ekf - th_true) ** 2))) * deg
    p_imu = float(np.sqrt(np.nanmean((np.asarray(imu.pitch) - th_true) ** 2))) * deg
    p_flat = float(np.sqrt(np.nanmean((np.asarray(flat.pitch) - th_true) ** 2))) * deg

    # ---- consistency: ANEES over time with its chi-square bounds
    # (a ground element whose beam meets nothing has no truth: the NEES leaves it out and
    # each step's ANEES is normalised by the states it covers, est.nees_dof)
    n = x_true.shape[-1]
    nees, dof = np.asarray(est.nees), np.asarray(est.nees_dof).astype(float)
    dof_t = dof.sum(axis=0)
    anees_t = nees.sum(axis=0) / dof_t
    lo, hi = chi2_per_dof_bounds(N * n)
    bounds_t = {k: chi2_per_dof_bounds(k) for k in np.unique(dof_t).astype(int)}
    lo_t, hi_t = (np.array([bounds_t[int(k)][j] for k in dof_t]) for j in (0, 1))
    inside = float(np.mean((anees_t >= lo_t) & (anees_t <= hi_t)))
    per_run = nees.sum(axis=1) / dof.sum(axis=1)
    fl = est.flags
    labels = V.group_labels(vehicle.n_lasers)
    sd_th = np.sqrt(np.asarray(est.var[..., V._model.I_THETA_R]))
    lt = V.lost_track(th_ekf - th_true, sd_th, drive.dt)
    lt_deg = V.lost_track(th_ekf - th_true, sd_th, drive.dt, n_sigma=np.inf)
    lt_sig = V.lost_track(th_ekf - th_true, sd_th, drive.dt, max_error=np.inf)
    # each state's normalised squared error e^2 / P, mean over runs and steps (defined truth)
    z2 = (np.asarray(est.mean) - np.asarray(x_true)) ** 2 / np.asarray(est.var)
    nees_by_state = dict(zip(V.state_names(vehicle.n_lasers),
                             np.nanmean(z2.reshape(-1, n), axis=0).tolist()))

    metrics = {
        "scenario": args.scenario, "runs": N, "steps": T, "dt": drive.dt,
        "ground_rmse_ekf": g_ekf, "ground_rmse_flat": g_flat, "ground_rmse_imu": g_imu,
        "ground_rmse_ekf_median_run": float(np.median(per_run_ekf)),
        "ground_ratio_flat_over_ekf": g_flat / g_ekf, "ground_ratio_imu_over_ekf": g_imu / g_ekf,
        "pitch_rmse_ekf": p_ekf, "pitch_rmse_imu": p_imu, "pitch_rmse_flat": p_flat,
        "anees": float(np.mean(anees_t)), "anees_bounds": [lo, hi],
        "anees_median_over_time": float(np.median(anees_t)),
        "anees_fraction_of_steps_inside": inside,
        "anees_runs_median": float(np.median(per_run)),
        "anees_runs_fraction_below_2": float(np.mean(per_run < 2.0)),
        "state_size": n,
        "nees_by_state": nees_by_state,
        "start_tilt_sigma_deg": sigma_tilt * 180.0 / np.pi,
        "nees_states_defined_fraction": float(dof.sum() / (dof.size * n)),
        "irregularities_per_run": np.asarray(fl.irregular).sum(axis=(1, 2)).mean(),
        "skipped_per_run": dict(zip(labels, np.asarray(fl.skipped).sum(axis=1).mean(0).tolist())),
        "lost_track_fraction": float(np.mean(np.asarray(lt.lost))),
        "lost_track_rule": "pitch error beyond 3 sigma or 2 deg for more than 1 s",
        "lost_track_fraction_2deg_only": float(np.mean(np.asarray(lt_deg.lost))),
        "lost_track_fraction_3sigma_only": float(np.mean(np.asarray(lt_sig.lost))),
        "lost_track_longest_excursion_s": float(np.max(np.asarray(lt.longest))),
        "lost_runs": np.flatnonzero(np.asarray(lt.lost)).tolist(),
        "reinit_per_run": float(np.asarray(fl.reinit).sum(axis=1).mean()),
        "grazing_rejected_per_run": np.asarray(fl.grazing).sum(axis=1).mean(0).tolist(),
        "jump_reacquired_per_run": np.asarray(fl.jump).sum(axis=1).mean(0).tolist(),
        "inflated_per_run": dict(zip(labels, np.asarray(fl.inflated).sum(axis=1).mean(0).tolist())),
        "noise_params": {k: float(v) for k, v in params._asdict().items()},
        "terrain_sigma": ts, "terrain_length": tl if rough else None,
        "filter_time_s": t_filter.s, "filter_compile_and_run_s": t_compile.s,
        "simulation_time_s": t_sim.s,
    }
    write_metrics(out, metrics, {"compile_s": metrics["filter_compile_and_run_s"] - metrics["filter_time_s"], "run_s": metrics["filter_time_s"]})
    log(f"ground RMS: EKF {g_ekf:.4f} m, flat {g_flat:.4f} m, IMU-only {g_imu:.4f} m; "
        f"pitch RMS: EKF {p_ekf:.3f} deg, IMU {p_imu:.3f} deg; ANEES {metrics['anees']:.2f} "
        f"(median {metrics['anees_median_over_time']:.2f}) bounds [{lo:.3f}, {hi:.3f}]; "
        f"lost track {metrics['lost_track_fraction']:.3f}")

    from ..plotting.vertical import plot_anees_over_time, plot_ground_profile, plot_pitch

    t = np.asarray(truth.t[0])
    fig, ax = plt.subplots(figsize=(9, 3.6))
    plot_pitch(ax, t, th_true[0], th_ekf[0], np.sqrt(np.asarray(est.var[0, :, V._model.I_THETA_R])),
               imu.pitch[0], flat.pitch[0], args.scenario)
    save_figure(fig, out / "fig16_pitch.png")
    plt.close(fig)
    irr = np.asarray(fl.irregular[0]).any(axis=1)
    x_irr = np.asarray(est.x_front[0])[irr] + np.asarray(est.mean[0, irr, V._model.i_d(0)])
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True, gridspec_kw=dict(height_ratios=[2, 1]))
    plot_ground_profile(a1, a2, gx[0], cells[0], z_true[0], z_ekf[0], z_imu[0], float(z0[0, 0]), x_irr,
                        args.scenario)
    save_figure(fig, out / "fig17_ground_profile.png")
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(9, 3.2))
    plot_anees_over_time(ax, t, nees / dof * n, n, (lo, hi))
    save_figure(fig, out / "anees.png")
    plt.close(fig)
    log(f"wrote {out}/metrics.json, fig16_pitch.png, fig17_ground_profile.png, anees.png")
    return 0


def main(argv=None) -> int:
    import argparse
    p = argparse.ArgumentParser(prog="jaxsam vertical", description=__doc__.splitlines()[0])
    add_arguments(p)
    return run(p.parse_args(argv))

"""Ninth and tenth passes: the corridor with its start drawn from the filter's prior (issue 15).

    PYTHONPATH=$PWD python benchmarks/vertical_nees/start_prior.py RUNS OUT.json
    python benchmarks/vertical_nees/start_prior.py --plot OUT.json corridor_start_prior.png

The drives are those of ``jaxsam vertical --scenario corridor --runs RUNS [--start-tilt
prior]`` (same keys, same per-run tilt). For the level start (library defaults) and the
prior-drawn one with the ninth pass's filter (``map_tilt=False, alpha_rate_share=1.0``), with
the map tilt only, and with the library defaults, it records each state's NEES, theta_r's
NEES over time, and the regression on the bias error of the front-wheel height error (truth,
across runs) against the filter's own coefficient (acc[2]).
"""
import json
import sys

import numpy as np


def filtered(N, tilt_prior, cfgkw, priorkw=None, params=None):
    """The CLI's corridor drives (``--start-tilt prior`` if ``tilt_prior``) and the filter's
    output on them with ``FilterConfig(keep_covariance=True, **cfgkw)`` and ``params``
    (default ``NoiseParams()``): ``(est, truth, xt, drive, tilt sigma)``."""
    import jax
    import jaxsam  # noqa: F401
    from jaxsam import vertical as V
    from jaxsam.simulation import vertical as SV
    from jaxsam.simulation.terrain import tilted
    key = jax.random.PRNGKey(0)
    k_ter, k_runs = jax.random.split(key)
    terrain, y = SV.scenario_terrain("corridor", k_ter)
    vehicle = V.Vehicle()
    drive = SV.DriveConfig(duration=60.0, y=y)
    prior = V.default_prior(vehicle, x_front=drive.x_start, **(priorkw or {}))
    cov = np.asarray(prior.cov)
    sig = float(np.sqrt(cov[0, 0] - cov[2, 2])) if tilt_prior else 0.0
    keys = jax.random.split(k_runs, N)
    tilts = sig * jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(k, 7), ()))(keys)

    def sim_one(k, t):
        ter = tilted(terrain, t, drive.x_start)
        tr, inp = SV.simulate_drive(k, ter, vehicle, drive)
        return tr, inp, SV.ground_height_along(ter, drive.x_start, y)

    truth, inputs, z0 = jax.jit(jax.vmap(sim_one))(keys, tilts)
    cfg = V.config_for(jax.tree.map(lambda a: a[0], inputs), vehicle, prior, grid_resolution=0.05,
                       keep_covariance=True, **cfgkw)
    xt = jax.vmap(SV.truth_states)(truth)
    priors = jax.vmap(lambda z: prior._replace(z_front=z))(z0)
    params = V.NoiseParams() if params is None else params
    est = jax.jit(jax.vmap(lambda i, tr, pr: V.vertical_filter(params, i, vehicle, pr, cfg, truth=tr)))(
        inputs, xt, priors)
    return est, truth, xt, drive, sig


def run(N, tilt_prior, cfgkw, priorkw=None):
    from jaxsam import vertical as V
    from jaxsam.vertical import _model as M
    est, truth, xt, drive, sig = filtered(N, tilt_prior, cfgkw, priorkw)
    e = np.asarray(est.mean - xt)
    var = np.asarray(est.var)
    C = np.asarray(est.cov)
    eb = e[:, :, M.I_BIAS]
    ezf = np.asarray(est.z_front) - np.asarray(truth.z_front)
    sd = np.sqrt(var[..., 0])
    lt = V.lost_track(e[..., 0], sd, drive.dt)
    ks = np.arange(40, e.shape[1], 20)
    reg = lambda a, b: float(np.cov(a, b)[0, 1] / np.var(b, ddof=1))  # noqa: E731
    return dict(
        tilt_sigma_deg=sig * 180 / np.pi, cfg=repr(cfgkw), prior=repr(priorkw), runs=N,
        lost=float(np.mean(np.asarray(lt.lost))), lost_runs=np.flatnonzero(np.asarray(lt.lost)).tolist(),
        pitch_rmse_deg=float(np.sqrt(np.mean(e[..., 0] ** 2)) * 180 / np.pi),
        anees=float(np.mean(np.asarray(est.nees).sum(0) / np.asarray(est.nees_dof).sum(0))),
        nees_by_state=dict(zip(V.state_names(2), np.nanmean((e ** 2 / var).reshape(-1, e.shape[-1]), 0).tolist())),
        t=(ks * drive.dt).tolist(), x=np.asarray(est.x_front)[0, ks].tolist(),
        nees_theta_r=[float(np.mean(e[:, k, 0] ** 2 / var[:, k, 0])) for k in ks],
        dzf_db_truth=[reg(ezf[:, k], eb[:, k]) for k in ks],
        dzf_db_filter=[float(np.mean(np.asarray(est.acc)[:, k, 2])) for k in ks],
        dh0_db_truth=[reg(e[:, k, 6], eb[:, k]) for k in ks],
        dh0_db_filter=[float(np.mean(C[:, k, 6, 4] / C[:, k, 4, 4])) for k in ks],
    )


def plot(src, png):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    d = json.load(open(src))
    lev, old, mt, pri = d["level"], d["prior_ninth"], d["prior_map_tilt"], d["prior"]
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    names = list(lev["nees_by_state"])
    w = 0.2
    for j, (r, lab) in enumerate([(lev, "level start (the scenario as built)"),
                                  (old, "prior start, ninth pass's filter"),
                                  (mt, "prior start, + map tilt"),
                                  (pri, "prior start, + rate share (library)")]):
        ax[0].bar(np.arange(len(names)) + (j - 1.5) * w, [r["nees_by_state"][n] for n in names], w,
                  label=f"{lab}: ANEES {r['anees']:.3f}, lost {r['lost']:.3f}")
    ax[0].axhline(1.0, color="k", lw=0.8)
    ax[0].set_xticks(np.arange(len(names)), names, rotation=45)
    ax[0].set_ylabel("mean e^2 / P over runs and steps")
    ax[0].set_title(f"(a) NEES by state, corridor, {lev['runs']} runs")
    ax[0].legend(fontsize=7)
    for r, lab, c in [(old, "ninth pass", "C1"), (pri, "library (map tilt)", "C3")]:
        ax[1].plot(r["x"], r["dzf_db_filter"], color=c, label=f"filter's own coefficient acc[2], {lab}")
    ax[1].plot(pri["x"], pri["dzf_db_truth"], "k--", label="truth: regression across runs")
    ax[1].set_xlabel("front-wheel x (m)")
    ax[1].set_ylabel("d(front-wheel height error) / d(bias error)  (m/rad)")
    ax[1].set_title("(b) the map tilts with the pitch error")
    ax[1].legend(fontsize=7)
    for r, lab, c in [(lev, "level start", "C0"), (old, "prior start, ninth pass", "C1"),
                      (mt, "prior start, + map tilt", "C2"), (pri, "prior start, library", "C3")]:
        ax[2].plot(r["t"], r["nees_theta_r"], color=c, label=lab)
    ax[2].axhline(1.0, color="k", lw=0.8)
    ax[2].set_xlabel("t (s)")
    ax[2].set_ylabel("NEES of theta_r (mean over runs)")
    ax[2].set_title("(c) body pitch NEES over time")
    ax[2].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(png, dpi=110)


if __name__ == "__main__":
    if sys.argv[1] == "--plot":
        plot(sys.argv[2], sys.argv[3])
    else:
        N, out = int(sys.argv[1]), sys.argv[2]
        res = dict(level=run(N, False, {}),
                   prior_ninth=run(N, True, dict(map_tilt=False, alpha_rate_share=1.0)),
                   prior_map_tilt=run(N, True, dict(alpha_rate_share=1.0)),
                   prior=run(N, True, {}))
        for k, v in res.items():
            print(k, {q: v[q] for q in ("anees", "lost", "lost_runs", "pitch_rmse_deg")}, flush=True)
        json.dump(res, open(out, "w"), indent=1)

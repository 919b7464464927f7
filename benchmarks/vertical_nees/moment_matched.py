"""Eleventh pass: the slope walk matched to the corridor's slope changes (issue 15).

    PYTHONPATH=$PWD python benchmarks/vertical_nees/moment_matched.py RUNS OUT.json
    python benchmarks/vertical_nees/moment_matched.py --plot OUT.json corridor_moment_matched.png
    PYTHONPATH=$PWD python benchmarks/vertical_nees/moment_matched.py RUNS OUT.json \
        "(dict(slope=0.03), dict(alpha_rate_share=0.6))" ...   # other configurations, prior start

The drives are those of ``jaxsam vertical --scenario corridor --runs RUNS [--start-tilt
prior]`` (``start_prior.filtered``). Cases: the tenth pass's filter (slope walk 0.1/sqrt(m),
rate share 0.6) and the library's (0.02, 0.5), each from the level start and from the start
drawn from the prior. For each it records ANEES/n per step with its 95% band, the means on
level ground and near the kinks, each state's NEES, the NEES along the eigen-directions of the
correlation matrix (``start_prior_eig.py``), the lost runs and the pitch RMSE; and, for the
figure, the slope variogram ``E[(s(x + D) - s(x))^2] / D`` of the corridor and the curb.
"""
import json
import sys

import numpy as np

KNOTS = np.cumsum([6.0, 4.0, 6.0, 3.0])  # corridor_profile's kinks (m), blend 0.3 m
LAGS = [0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0, 2.0, 4.0]
CASES = [("tenth", True), ("tenth", False), ("library", True), ("library", False)]
#: case name -> (NoiseParams overrides, FilterConfig overrides)
CONFIGS = {"tenth": (dict(slope=0.1), dict(alpha_rate_share=0.6)), "library": ({}, {})}


def variogram():
    """Slope variogram per metre of lag, along the path, of the corridor and the curb."""
    import jax
    import jax.numpy as jnp
    import jaxsam  # noqa: F401
    from jaxsam.simulation import vertical as SV
    from jaxsam.simulation.terrain import height_gradient
    k_ter = jax.random.split(jax.random.PRNGKey(0))[0]
    out = {}
    for scen in ("corridor", "curb"):
        terrain, y = SV.scenario_terrain(scen, k_ter)
        xs = np.arange(0.0, 36.0, 0.01)
        s = np.asarray(height_gradient(terrain, jnp.stack([xs, 0 * xs + y], -1))[..., 0])
        out[scen] = [float(np.mean((s[int(round(L / 0.01)):] - s[:-int(round(L / 0.01))]) ** 2) / L)
                     for L in LAGS]
    return out


def run(N, case, tilt_prior):
    sys.path.insert(0, "benchmarks/vertical_nees")
    from start_prior import filtered
    from start_prior_eig import eig_split
    from jaxsam import vertical as V
    from jaxsam.montecarlo.chi2 import chi2_quantile
    from jaxsam.vertical import _model as M
    pk, cfgkw = CONFIGS[case]
    params = V.NoiseParams(**pk)
    est, truth, xt, drive, _ = filtered(N, tilt_prior, cfgkw, params=params)
    e, var = np.asarray(est.mean - xt), np.asarray(est.var)
    nees, dof = np.asarray(est.nees), np.asarray(est.nees_dof)
    a = nees.sum(0) / dof.sum(0)
    D = dof.sum(0)
    lo, hi = (np.asarray(chi2_quantile(p, D)) / D for p in (0.025, 0.975))
    xs = [np.asarray(truth.x_front)[0], np.asarray(truth.x_rear)[0]]
    xs += [np.asarray(truth.hit_x)[0, :, i] for i in range(truth.hit_x.shape[-1])]
    kink = np.any([np.abs(x[:, None] - KNOTS[None, :]).min(1) < 0.25 for x in xs], axis=0)
    level = np.r_[80:180, 880:a.shape[0]]
    lt = V.lost_track(e[..., 0], np.sqrt(var[..., 0]), drive.dt)
    dirs, L = eig_split(e, np.asarray(est.cov))
    names = V.state_names(2)
    tot = float(nees.sum() / dof.sum())
    return dict(
        case=case, start="prior" if tilt_prior else "level", runs=N,
        anees=float(np.mean(a)), anees_pooled=tot,
        anees_level=float(a[level].mean()), anees_kink=float(a[kink].mean()),
        inside=float(np.mean((a >= lo) & (a <= hi))), anees_max=float(a.max()),
        lost=float(np.mean(np.asarray(lt.lost))), lost_runs=np.flatnonzero(np.asarray(lt.lost)).tolist(),
        pitch_rmse_deg=float(np.sqrt(np.mean(e[..., 0] ** 2)) / M.DEG),
        nees_by_state=dict(zip(names, np.nanmean((e ** 2 / var).reshape(-1, e.shape[-1]), 0).tolist())),
        nees_by_direction=dirs.tolist(),
        direction_loads=[", ".join(f"{names[i]} {L[i, j]:.2f}" for i in np.argsort(-L[:, j])[:3])
                         for j in range(L.shape[1])],
        t=np.asarray(truth.t)[0].tolist(), anees_t=a.tolist(), lo_t=lo.tolist(), hi_t=hi.tolist(),
        kink_t=kink.tolist(),
    )


def plot(src, png):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    d = json.load(open(src))
    res = {(r["case"], r["start"]): r for r in d["cases"]}
    fig, ax = plt.subplots(2, 2, figsize=(14, 8.5))
    a = ax[0, 0]
    for scen, c in (("corridor", "C0"), ("curb", "C2")):
        a.loglog(LAGS, d["variogram"][scen], "o-", color=c, label=f"{scen}: E[(s(x+D) - s(x))^2] / D")
    for q, ls, lab in ((0.1, "--", "walk 0.1/sqrt(m) (tenth pass)"), (0.02, "-", "walk 0.02/sqrt(m) (library)")):
        a.axhline(q * q, color="k", ls=ls, lw=0.9, label=lab)
    a.axvline(0.3, color="grey", lw=0.6, ls=":")
    a.text(0.31, 1.2e-4, "kinks' blend", fontsize=7, color="grey")
    a.set_xlabel("lag D along the path (m)"); a.set_ylabel("slope change variance per metre (1/m)")
    a.set_title("(a) the terrain's slope variogram against the filter's walk", fontsize=9)
    a.legend(fontsize=7)
    for a, start in ((ax[0, 1], "prior"), (ax[1, 0], "level")):
        r0 = res[("tenth", start)]
        t = np.asarray(r0["t"])
        for case, c in (("tenth", "C7"), ("library", "C3")):
            r = res[(case, start)]
            lab = "tenth pass (0.1, share 0.6)" if case == "tenth" else "library (0.02, share 0.5)"
            a.plot(t, r["anees_t"], color=c, lw=0.8,
                   label=f"{lab}: time mean {r['anees']:.3f}, lost {r['lost']:.3f}, "
                         f"steps in band {r['inside']:.2f}")
        a.fill_between(t, r0["lo_t"], r0["hi_t"], color="g", alpha=0.25, lw=0, label="per-step 95% band")
        a.fill_between(t, 0, 1, where=np.asarray(r0["kink_t"]), transform=a.get_xaxis_transform(),
                       color="orange", alpha=0.15, lw=0)
        a.axhline(1.0, color="k", lw=0.5)
        a.set_ylim(0, 3.0); a.set_xlabel("t (s)"); a.set_ylabel("ANEES / n")
        a.set_title(f"({'b' if start == 'prior' else 'c'}) corridor, {r0['runs']} runs, start "
                    f"{'drawn from the prior' if start == 'prior' else 'level (as built)'}; "
                    f"shaded: a wheel or beam within 0.25 m of a kink", fontsize=8)
        a.legend(fontsize=7, loc="upper left")
    a = ax[1, 1]
    names = list(res[("tenth", "prior")]["nees_by_state"])
    w = 0.2
    for j, (key, lab) in enumerate([(("tenth", "prior"), "tenth, prior start"),
                                    (("library", "prior"), "library, prior start"),
                                    (("tenth", "level"), "tenth, level start"),
                                    (("library", "level"), "library, level start")]):
        a.bar(np.arange(len(names)) + (j - 1.5) * w, [res[key]["nees_by_state"][n] for n in names], w,
              label=f"{lab}: ANEES {res[key]['anees']:.3f}")
    a.axhline(1.0, color="k", lw=0.8)
    a.set_xticks(np.arange(len(names)), names, rotation=45)
    a.set_ylabel("mean e^2 / P over runs and steps"); a.set_ylim(0, 1.6)
    a.set_title("(d) NEES by state", fontsize=9); a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(png, dpi=110)


if __name__ == "__main__":
    if sys.argv[1] == "--plot":
        plot(sys.argv[2], sys.argv[3])
    else:
        N, out = int(sys.argv[1]), sys.argv[2]
        cases = []
        if len(sys.argv) > 3:   # extra named configurations, prior start only
            for j, spec in enumerate(sys.argv[3:]):
                CONFIGS[f"extra{j}"] = eval(spec)
            CASES = [(f"extra{j}", True) for j in range(len(sys.argv) - 3)]
        for case, prior in CASES:
            r = run(N, case, prior)
            print(json.dumps({k: r[k] for k in ("case", "start", "anees", "anees_level", "anees_kink",
                                                "inside", "anees_max", "lost", "lost_runs",
                                                "pitch_rmse_deg")}), CONFIGS[case],
                  "directions", [round(v, 2) for v in r["nees_by_direction"]], flush=True)
            cases.append(r)
        json.dump(dict(variogram=variogram(), cases=cases), open(out, "w"))

"""Corridor ANEES/n over time: why the time mean is below its bounds, and what puts it inside
(issue 15, sixth pass).

    PYTHONPATH=$PWD python benchmarks/vertical_nees/anees_figure.py RUNS [SEED]

Writes into this folder

- ``corridor_anees_why.png``: (a) ANEES/n per step over the CLI's corridor drives (``RUNS``
  runs x 60 s, the library defaults; the parent commit's 3 mm footprint, ``footprint=None``,
  for reference) with
  its per-step 95% band, the steps where a beam or a wheel is on a kink shaded; (b) each
  state's ``e_i^2 / P_ii`` (2 s moving mean); (c) the scalar reason: a constant tracked by a
  random-walk model with gain ``K`` has NEES ``1 / (2 - K)`` in steady state (0.5 for a
  small walk, whatever its size), checked by simulation;
- ``corridor_anees_fix.png``: (a), (b) for the configuration ``FIX`` below, and its
  lost-track fraction on the corridor and the curb;

and prints one JSON line per case (time mean, level-ground mean, kink mean, fraction of steps
inside the band, lost-track fraction).
"""
import json, os, sys
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import numpy as np
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
import diag  # noqa: E402
from jaxsam import vertical as V  # noqa: E402
from jaxsam.montecarlo.chi2 import chi2_quantile  # noqa: E402
from jaxsam.vertical._model import DEG  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
N = int(sys.argv[1]); SEED = int(sys.argv[2]) if len(sys.argv) > 2 else 0
KNOTS = np.cumsum([6.0, 4.0, 6.0, 3.0])   # corridor_profile's kinks (m), blend 0.3 m
PATCH = 0.0002                             # the simulated corridor start is exactly level
MATCHED_PRIOR = dict(patch_sigma=PATCH, sigma_alpha=float(np.arctan(np.sqrt(2) * PATCH / 0.6)))
#: the configuration of the second figure: the library defaults with a stationary slope walk
#: of FIX_SLOPE (1/sqrt(m)) instead of 0.1; with FIX_MATCHED=1 also the terms matched to the
#: simulated corridor (level start patch, constant IMU bias, wheel-line rate FIX_ALPHA; the
#: curb keeps the default 2 mm patch, its start has 2 mm texture)
FIX_SLOPE = float(os.environ.get("FIX_SLOPE", "0.011"))
FIX_ALPHA = float(os.environ.get("FIX_ALPHA", "0.03"))
FIX_MATCHED = os.environ.get("FIX_MATCHED", "0") == "1"
FIX = ((V.NoiseParams(alpha_rate=FIX_ALPHA, bias=1e-4 * DEG, slope=FIX_SLOPE), {}, MATCHED_PRIOR)
       if FIX_MATCHED else (V.NoiseParams(slope=FIX_SLOPE), {}, None))


def on_kink(truth, margin=0.25):
    """(T,) steps where the front or rear wheel or a beam's hit is within ``margin`` (m) of a
    kink (run 0; the drives share their along-track motion)."""
    xs = [np.asarray(truth.x_front)[0], np.asarray(truth.x_rear)[0]]
    xs += [np.asarray(truth.hit_x)[0, :, i] for i in range(truth.hit_x.shape[-1])]
    return np.any([np.abs(x[:, None] - KNOTS[None, :]).min(1) < margin for x in xs], axis=0)


def case(scenario, params, cfgkw, prior):
    r, est, truth, xt = diag.run(scenario, N, 60.0, seed=SEED, params=params, cfgkw=cfgkw,
                                 priorkw=prior)
    e = np.asarray(est.mean - xt); var = np.asarray(est.var); n = e.shape[-1]
    a = np.asarray(est.nees).mean(0) / n
    per_state = (e ** 2 / var).mean(0)
    return r, a, per_state, truth


def smooth(y, w=40):
    k = np.ones(w) / w
    return np.convolve(np.pad(y, (w // 2, w - 1 - w // 2), mode="edge"), k, mode="valid")


def summary(name, r, a, kink, lo, hi, extra=None):
    level = np.r_[80:180, 880:a.shape[0]]
    d = dict(case=name, runs=N, seed=SEED, lost=r["lost"], lost_runs=r["lost_runs"],
             anees=round(float(a.mean()), 3), anees_level=round(float(a[level].mean()), 3),
             anees_kink=round(float(a[kink].mean()), 3),
             inside=round(float(np.mean((a >= lo) & (a <= hi))), 3),
             anees_max=round(float(a.max()), 2), pitch_rmse=round(r["pitch_rmse"], 3),
             bounds=[round(lo, 3), round(hi, 3)])
    d.update(extra or {})
    print(json.dumps(d), flush=True)
    return d


def panels(axs, t, cases, kink, lo, hi, names):
    ax = axs[0]
    for lab, a, st in cases:
        ax.plot(t, a, lw=0.8, label=f"{lab}: time mean {a.mean():.3f}", **st)
    ax.axhspan(lo, hi, color="g", alpha=0.25, label=f"95% band [{lo:.3f}, {hi:.3f}]")
    ax.axhline(1.0, color="k", lw=0.5)
    for ax_ in axs[:2]:
        ax_.fill_between(t, 0, 1, where=kink, transform=ax_.get_xaxis_transform(),
                         color="orange", alpha=0.15, lw=0)
    top = min(10.0, max(3.0, 1.05 * max(float(a.max()) for _, a, _ in cases)))
    ax.set_ylabel("ANEES / n"); ax.set_ylim(0, top); ax.legend(fontsize=7, loc="upper left")
    ax.set_title("shaded: a wheel or a beam within 0.25 m of a kink", fontsize=8)


def per_state_panel(ax, t, ps, names, title, top=3.0):
    cmap = plt.get_cmap("tab20")
    for j, nm in enumerate(names):
        ax.plot(t, smooth(ps[:, j]), lw=0.8, color=cmap(j), label=nm)
    ax.axhline(1.0, color="k", lw=0.5)
    ax.set_ylim(0, top); ax.set_ylabel("e_i^2 / P_ii (2 s mean)"); ax.set_xlabel("t (s)")
    ax.legend(fontsize=6, ncol=6, loc="upper left"); ax.set_title(title, fontsize=8)


def local_level(ax):
    """Steady-state NEES of a constant tracked by a random walk (variance Q per step) from
    measurements of variance R: analytic 1 / (2 - K) and a simulation."""
    rng = np.random.default_rng(0)
    q = np.logspace(-6, 2, 30); R = 1.0
    P = 0.5 * (-q + np.sqrt(q * q + 4 * q * R))        # prior variance in steady state
    K = (P + q) / (P + q + R)                          # gain
    ax.semilogx(q / R, 1 / (2 - K), "k", label="analytic 1 / (2 - K)")
    sims = []
    for Kk, qq in zip(K[::3], q[::3]):
        e, acc = 0.0, []
        for k in range(20000):
            e = (1 - Kk) * e + Kk * rng.normal() * np.sqrt(R)
            acc.append(e * e)
        sims.append(np.mean(acc[2000:]) / (Kk * R))
    ax.semilogx(q[::3] / R, sims, "o", ms=3, label="simulated")
    ax.axhline(1.0, color="k", lw=0.5)
    ax.set_xlabel("random-walk variance per step / measurement variance")
    ax.set_ylabel("NEES (truth constant)"); ax.set_ylim(0, 1.1)
    ax.legend(fontsize=7)
    ax.set_title("a constant tracked by a random walk is underconfident by up to 2x", fontsize=8)


def main():
    names = V.state_names(2)
    n = len(names)
    lo, hi = (float(chi2_quantile(p, N * n)) / (N * n) for p in (0.025, 0.975))
    res = []
    r0, a0, ps0, truth = case("corridor", None, {}, None)
    kink = on_kink(truth)
    t = np.asarray(truth.t)[0]
    res.append(summary("default", r0, a0, kink, lo, hi))
    r1, a1, _, _ = case("corridor", None, dict(footprint=None), None)
    res.append(summary("parent: footprint 3 mm", r1, a1, kink, lo, hi))
    fig, axs = plt.subplots(3, 1, figsize=(10, 10), gridspec_kw=dict(height_ratios=[1, 1, 0.8]))
    panels(axs, t, [("library default", a0, dict(color="C0")),
                    ("parent (footprint 3 mm a step)", a1, dict(color="C7"))], kink, lo, hi, names)
    per_state_panel(axs[1], t, ps0, names, "library default, per state")
    local_level(axs[2])
    fig.suptitle(f"corridor, {N} runs x 60 s (seed {SEED}): why the ANEES is below its band")
    fig.tight_layout(); fig.savefig(os.path.join(HERE, "corridor_anees_why.png"), dpi=110)

    P, C, PK = FIX
    r2, a2, ps2, _ = case("corridor", P, C, PK)
    rc, ac, _, _ = case("curb", P, C, None)
    extra = dict(curb_lost=rc["lost"], curb_lost_runs=rc["lost_runs"],
                 curb_anees=round(float(ac.mean()), 3), slope=FIX_SLOPE, matched=FIX_MATCHED,
                 alpha_rate=FIX_ALPHA if FIX_MATCHED else float(V.NoiseParams().alpha_rate))
    res.append(summary("fix", r2, a2, kink, lo, hi, extra))
    fig, axs = plt.subplots(2, 1, figsize=(10, 7))
    panels(axs, t, [("fix", a2, dict(color="C3")), ("library default", a0, dict(color="C0"))],
           kink, lo, hi, names)
    per_state_panel(axs[1], t, ps2, names, "fix, per state", top=10.0)
    what = "matched terms, " if FIX_MATCHED else "library defaults but "
    fig.suptitle(f"corridor, {N} runs (seed {SEED}): {what}slope walk {FIX_SLOPE}/sqrt(m): "
                 f"lost {r2['lost']:.3f} (curb {rc['lost']:.3f}, ANEES {ac.mean():.3f})", fontsize=9)
    fig.tight_layout(); fig.savefig(os.path.join(HERE, "corridor_anees_fix.png"), dpi=110)
    with open(os.path.join(HERE, f"anees_figure_{N}.json"), "w") as f:
        json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()

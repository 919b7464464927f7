"""Corridor ANEES over time: the default noise against noise matched to the corridor's truth.

    PYTHONPATH=$PWD python benchmarks/vertical_nees/anees_matched.py RUNS OUT.png

"matched": the simulated corridor start is exactly level (patch 0.2 mm instead of 2 mm,
sigma_alpha following it), the simulated IMU bias is constant (walk 1e-4 deg/sqrt(s)
instead of 0.01), the ground slope is constant between the kinks (walk 0.01/sqrt(m)
instead of 0.1) and the wheel-line rate follows it (0.005 rad/s instead of 0.03).
"matched, default slope walk": the same with the slope walk left at 0.1/sqrt(m).
"""
import json, sys
import numpy as np, matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
sys.path.insert(0, "benchmarks/vertical_nees")
import diag  # noqa: E402
from jaxsam import vertical as V  # noqa: E402
from jaxsam.montecarlo.chi2 import chi2_quantile  # noqa: E402
from jaxsam.vertical._model import DEG  # noqa: E402

N = int(sys.argv[1]); out = sys.argv[2]
patch = 0.0002
matched_prior = dict(patch_sigma=patch, sigma_alpha=float(np.arctan(np.sqrt(2) * patch / 0.6)))
cases = {
    "default": (V.NoiseParams(), None),
    "matched": (V.NoiseParams(alpha_rate=0.005, slope=0.01, bias=1e-4 * DEG), matched_prior),
    "matched, default slope walk": (V.NoiseParams(alpha_rate=0.005, bias=1e-4 * DEG), matched_prior),
}
fig, ax = plt.subplots(figsize=(10, 4))
res = {}
for (name, (p, pk)), col in zip(cases.items(), ("tab:blue", "tab:red", "tab:green")):
    r, est, truth, xt = diag.run("corridor", N, 60.0, params=p, priorkw=pk)
    nees = np.asarray(est.nees); n = xt.shape[-1]
    a = nees.mean(0) / n
    t = np.arange(a.shape[0]) * 0.05
    ax.semilogy(t, a, color=col, lw=0.8, label=f"{name}: ANEES {a.mean():.2f}, lost {r['lost']:.2f}")
    res[name] = dict(anees=float(a.mean()), lost=r["lost"], anees_sixths=r["anees_sixths"],
                     pitch_rmse=r["pitch_rmse"],
                     nees_state={k: round(float(np.mean(v)), 2) for k, v in r["nees_state"].items()})
lo, hi = (float(chi2_quantile(q, N * n)) / (N * n) for q in (0.025, 0.975))
ax.axhline(lo, color="k", ls="--", lw=0.7, label=f"95% bounds ({N} runs)")
ax.axhline(hi, color="k", ls="--", lw=0.7)
# front wheel over the corridor's kinks (x = 6, 10, 16, 19 m; 0.5 m/s after 2 s rest + 2 s ramp)
for xk in (6.0, 10.0, 16.0, 19.0):
    ax.axvline(3.0 + xk / 0.5, color="0.6", lw=0.6)
ax.set_xlabel("time (s)"); ax.set_ylabel("ANEES / n"); ax.grid(alpha=0.3, which="both")
ax.set_title(f"corridor, {N} runs x 60 s (grey: front wheel at a slope kink)")
ax.legend(fontsize=7)
fig.tight_layout(); fig.savefig(out, dpi=80)
print(json.dumps(dict(bounds=[lo, hi], **res), indent=1))

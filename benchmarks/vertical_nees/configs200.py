"""ANEES, lost track and pitch RMSE of several filter settings on the CLI's drives (fifth pass).

    PYTHONPATH=$PWD python benchmarks/vertical_nees/configs200.py SCENARIO RUNS SEED \
        'PARAMS|CONFIG|PRIOR' ...

Each argument: three Python expressions separated by ``|`` (``NoiseParams``, extra
``FilterConfig`` keywords, ``default_prior`` keywords; empty = the CLI's), e.g. ``||`` (the
CLI's settings) or ``V.NoiseParams(slope=0.01)||``. The drives are those of ``jaxsam
vertical --scenario SCENARIO --runs RUNS --seed SEED`` (``diag.run``). Printed: lost-track
fraction (and the 3-sigma clause alone), the time-mean ANEES/n, the fraction of steps whose
ANEES/n is inside the 95% bounds, its mean over level ground (4-9 s and 44-60 s: before laser
1 reaches the first kink and after the rear wheel has left the last one), its maximum.
"""
import sys, json
sys.path.insert(0, "benchmarks/vertical_nees")
import numpy as np
import diag  # noqa: E402
from jaxsam import vertical as V  # noqa: E402,F401
from jaxsam.vertical._model import DEG  # noqa: E402,F401
from jaxsam.montecarlo.chi2 import chi2_quantile  # noqa: E402

sc = sys.argv[1]; N = int(sys.argv[2]); seed = int(sys.argv[3])
for spec in sys.argv[4:]:
    P, C, PK = (spec.split("|") + ["", "", ""])[:3]
    params = eval(P) if P else None
    cfgkw = eval(C) if C else {}
    pk = eval(PK) if PK else None
    r, est, truth, xt = diag.run(sc, N, 60.0, seed=seed, params=params, cfgkw=cfgkw, priorkw=pk)
    nees = np.asarray(est.nees); n = xt.shape[-1]; a = nees.mean(0) / n
    lo, hi = (float(chi2_quantile(q, N * n)) / (N * n) for q in (0.025, 0.975))
    level = np.r_[80:180, 880:a.shape[0]]
    print(json.dumps(dict(
        spec=spec, lost=r["lost"], lost3s=r["lost3s"], lost_runs=r["lost_runs"],
        pitch_rmse=round(r["pitch_rmse"], 3), anees=round(float(a.mean()), 3),
        inside=round(float(np.mean((a >= lo) & (a <= hi))), 3),
        anees_level=round(float(a[level].mean()), 3), anees_max=round(float(a.max()), 2),
        bounds=[round(lo, 3), round(hi, 3)])), flush=True)

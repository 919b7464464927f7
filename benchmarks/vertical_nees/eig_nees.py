"""Where the level-ground NEES deficit lies: the NEES split over the eigen-directions of P
(sixth pass).

    PYTHONPATH=$PWD python benchmarks/vertical_nees/eig_nees.py RUNS SCENARIO 'PARAMS|CONFIG|PRIOR' ...

For each spec (as in ``configs200.py``): the ANEES/n over level ground (4-9 s, 44-60 s), each
state's ``e_i^2 / P_ii`` there, and the mean over those steps of ``(u_j' e)^2 / lambda_j`` for the
eigen-directions ``u_j`` of the correlation matrix ``D^-1 P D^-1`` ordered by eigenvalue
(smallest first), with the state that loads most on each direction. ``WIN=a:b`` (steps, e.g.
``WIN=730:830`` for 36.5-41.5 s) takes that window instead of level ground.
"""
import sys, json, time
sys.path.insert(0, "benchmarks/vertical_nees")
import numpy as np
import diag  # noqa: E402
from jaxsam import vertical as V  # noqa: E402,F401
from jaxsam.vertical._model import DEG  # noqa: E402,F401

N = int(sys.argv[1]); sc = sys.argv[2]
names = V.state_names(2)
for spec in sys.argv[3:]:
    P_, C_, PK_ = (spec.split("|") + ["", "", ""])[:3]
    params = eval(P_) if P_ else None
    cfgkw = eval(C_) if C_ else {}
    pk = eval(PK_) if PK_ else None
    t0 = time.time()
    r, est, truth, xt = diag.run(sc, N, 60.0, params=params, priorkw=pk,
                                 cfgkw=dict(keep_covariance=True, **cfgkw))
    e = np.asarray(est.mean - xt); P = np.asarray(est.cov); n = e.shape[-1]
    nees = np.asarray(est.nees) / n
    level = eval("np.r_[" + __import__("os").environ["WIN"] + "]") if "WIN" in __import__("os").environ else np.r_[80:180, 880:e.shape[1]]
    el, Pl = e[:, level], P[:, level]
    dinv = 1 / np.sqrt(np.einsum('...ii->...i', Pl))
    C = Pl * dinv[..., :, None] * dinv[..., None, :]
    w, U = np.linalg.eigh(C)
    z = np.einsum('...ji,...j->...i', U, el * dinv) ** 2 / w
    zm = z.mean((0, 1)); wm = np.median(w, (0, 1))
    load = np.abs(U).mean((0, 1))
    print(json.dumps(dict(spec=spec, lost=r["lost"], lost_runs=r["lost_runs"],
                          anees=round(r["anees"], 3), level=round(float(nees[:, level].mean()), 3),
                          secs=round(time.time() - t0, 1))))
    print("  state NEES (level): " + " ".join(f"{nm}={np.mean(el[..., j]**2 / Pl[..., j, j]):.2f}"
                                             for j, nm in enumerate(names)))
    for j in range(n):
        top = np.argsort(-load[:, j])[:3]
        print(f"  eig {j:2d} lam {wm[j]:9.2e} nees {zm[j]:6.2f}  " +
              " ".join(f"{names[t]}:{load[t, j]:.2f}" for t in top))

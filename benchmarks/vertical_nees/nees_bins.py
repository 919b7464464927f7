"""Per-state and per-block NEES by time bin (fifth pass).

    PYTHONPATH=$PWD python benchmarks/vertical_nees/nees_bins.py RUNS SCENARIO \
        [PARAMS] [CONFIG] [SEED] [PRIOR]

PARAMS, CONFIG, PRIOR: Python expressions (``V`` = ``jaxsam.vertical``, ``DEG``, ``np``) for
the ``NoiseParams``, extra ``FilterConfig`` keywords and ``default_prior`` keywords; empty =
the CLI's. Columns: ANEES/n (full NEES), each state's ``e_i^2 / P_ii``, and the NEES of the
robot block, each laser's block, the two slopes and (theta_s, omega_s, s_0, s_1), each over
its dimension; the mean over runs and the steps of each bin.
"""
import sys, json
sys.path.insert(0, "benchmarks/vertical_nees")
import numpy as np
import diag  # noqa: E402
from jaxsam import vertical as V  # noqa: E402,F401
from jaxsam.vertical._model import DEG  # noqa: E402,F401

N = int(sys.argv[1]); sc = sys.argv[2]
arg = lambda i: sys.argv[i] if len(sys.argv) > i and sys.argv[i] else None  # noqa: E731
params = eval(arg(3)) if arg(3) else None
cfgkw = eval(arg(4)) if arg(4) else {}
seed = int(arg(5)) if arg(5) else 0
priorkw = eval(arg(6)) if arg(6) else None
r, est, truth, xt = diag.run(sc, N, 60.0, seed=seed, params=params, priorkw=priorkw,
                             cfgkw=dict(keep_covariance=True, **cfgkw))
e = np.asarray(est.mean - xt); P = np.asarray(est.cov); n = e.shape[-1]
bins = [(0, 4), (4, 9), (9, 13), (13, 18), (18, 25), (25, 33), (33, 38), (38, 44), (44, 52), (52, 60)]
names = V.state_names(2)
blocks = {"robot": [0, 1, 2, 3, 4], "L0": [5, 6, 7], "L1": [8, 9, 10], "s": [7, 10], "ws": [2, 3, 7, 10]}


def block_nees(idx, sl):
    ee = e[:, sl][..., idx]; PP = P[:, sl][..., idx, :][..., idx]
    q = np.einsum('...i,...i', ee, np.linalg.solve(PP, ee[..., None])[..., 0])
    return float(np.mean(q)) / len(idx)


print(json.dumps({k: r[k] for k in ("lost", "lost_runs", "pitch_rmse", "anees")}))
nees = np.asarray(est.nees)
print("bin(s)   ANEES " + " ".join(f"{nm:>7}" for nm in names) + " | "
      + " ".join(f"{b:>6}" for b in blocks))
for a, b in bins:
    sl = slice(int(a / 0.05), int(b / 0.05))
    row = [nees[:, sl].mean() / n] + [np.mean(e[:, sl, j] ** 2 / P[:, sl, j, j]) for j in range(n)]
    bl = [block_nees(idx, sl) for idx in blocks.values()]
    print(f"{a:2d}-{b:2d}   " + " ".join(f"{v:7.2f}" for v in row) + " | "
          + " ".join(f"{v:6.2f}" for v in bl))

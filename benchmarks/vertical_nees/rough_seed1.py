"""Rough ``--seed 1``: the lost runs' true IMU bias in sigmas and the filter's pitch-bias
split (sixth pass).

    PYTHONPATH=$PWD python benchmarks/vertical_nees/rough_seed1.py
"""
import sys
sys.path.insert(0, "benchmarks/vertical_nees")
import numpy as np, diag
from jaxsam import vertical as V
from jaxsam.vertical._model import DEG
r, est, truth, xt = diag.run("rough", 200, 60.0, seed=1, cfgkw=dict(keep_covariance=True))
print("lost", r["lost_runs"])
e = np.asarray(est.mean - xt); P = np.asarray(est.cov)
bias = np.asarray(truth.bias)
sb0 = np.sqrt(P[:, 100, 4, 4])
print("all runs: |true bias|/sigma_b >2:", np.flatnonzero(np.abs(bias) / sb0 > 2).tolist())
for k in r["lost_runs"] + [0, 1]:
    sd_t = np.sqrt(P[k, :, 0, 0]); sd_b = np.sqrt(P[k, :, 4, 4]); reg = P[k, :, 0, 4] / P[k, :, 4, 4]
    z = np.abs(e[k, :, 0]) / sd_t
    q = [slice(i * 300, (i + 1) * 300) for i in range(4)]
    print(f"run {k}: bias {bias[k]/DEG:+.2f} deg = {bias[k]/sb0[k]:+.2f} sigma; bias err {e[k,-1,4]/DEG:+.2f} deg; "
          f"pitch sd/bias sd by quarter {[round(float((sd_t[s]/sd_b[s]).mean()),2) for s in q]}; "
          f"reg {[round(float(reg[s].mean()),2) for s in q]}; corr(e_t, e_b) {[round(float(np.corrcoef(e[k,s,0], e[k,s,4])[0,1]),2) for s in q]}; "
          f"max |e|/sd {z.max():.1f}; steps >3sd {(z>3).sum()}")

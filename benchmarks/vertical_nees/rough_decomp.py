"""Rough ground: split the pitch error into the IMU-bias part and the rest (issue 15, 4th pass).

    PYTHONPATH=$PWD taskset -c 1 python benchmarks/vertical_nees/rough_decomp.py 20 'disabled=()' 'disabled=("laser_1",)'

For each FilterConfig given (keyword arguments, ';'-free strings), the 20 (or N) seeded
rough drives of ``jaxsam vertical --scenario rough`` (seed 0) are filtered with the full
covariance kept, and the pitch error is split with the filter's own regression
``beta = P_tb / P_bb``: ``e_dyn = e_theta - beta e_bias`` with predicted variance
``P_tt - P_tb^2 / P_bb``. Printed: lost runs, NEES / RMS / predicted sd of ``e_dyn`` by
quarter of the run, the mean of ``beta`` by quarter, and the bias NEES.
"""
import sys

import jax
import jax.numpy as jnp
import numpy as np

import jaxsam  # noqa: F401
from jaxsam import vertical as V
from jaxsam.simulation import vertical as SV
from jaxsam.vertical import _model as M

N = int(sys.argv[1])
key = jax.random.PRNGKey(0)
k_ter, k_runs = jax.random.split(key)
ts, tl = 0.03, 0.3
terrain_of = lambda k: SV.scenario_terrain("rough", k, terrain_sigma=ts, terrain_length=tl)[0]  # noqa: E731
_, y = SV.scenario_terrain("rough", k_ter, terrain_sigma=ts, terrain_length=tl)
vehicle = V.Vehicle()
drive = SV.DriveConfig(duration=60.0, y=y)
keys, kt = jax.random.split(k_runs, N), jax.random.split(k_ter, N)


def sim_one(k, kk):
    ter = terrain_of(kk)
    tr, inp = SV.simulate_drive(k, ter, vehicle, drive)
    return tr, inp, SV.ground_height_along(ter, drive.x_start, y)


truth, inputs, z_start = jax.jit(jax.vmap(sim_one))(keys, kt)
prior = V.default_prior(vehicle, x_front=drive.x_start, **V.roughness_prior_sigmas(vehicle, ts, tl))
x_true = jax.vmap(SV.truth_states)(truth)
priors = jax.vmap(lambda z: prior._replace(z_front=z))(z_start)
params = V.roughness_noise(ts, tl)
for spec in sys.argv[2:]:
    kw = eval("dict(" + spec + ")")
    cfg = V.config_for(jax.tree.map(lambda a: a[0], inputs), vehicle, prior, grid_resolution=0.05,
                       keep_covariance=True, **V.roughness_config(ts, tl), **kw)
    est = jax.jit(jax.vmap(lambda i, tr, pr: V.vertical_filter(params, i, vehicle, pr, cfg, truth=tr)))(
        inputs, x_true, priors)
    e, P = np.asarray(est.mean - x_true), np.asarray(est.cov)
    ptt, ptb, pbb = P[..., 0, 0], P[..., 0, 4], P[..., 4, 4]
    beta = ptb / pbb
    edyn, vdyn = e[..., 0] - beta * e[..., 4], ptt - ptb ** 2 / pbb
    lost = np.flatnonzero(np.asarray(V.lost_track(e[..., 0], np.sqrt(ptt), drive.dt).lost))
    T = e.shape[1]
    q = [slice(i * T // 4, (i + 1) * T // 4) for i in range(4)]
    r = lambda a: [round(float(v), 3) for v in a]  # noqa: E731
    print(spec, "lost", lost.tolist())
    print("  e_dyn NEES", r(np.mean(edyn[:, s] ** 2 / vdyn[:, s]) for s in q),
          "RMS deg", r(np.sqrt(np.mean(edyn[:, s] ** 2)) / M.DEG for s in q),
          "predicted sd deg", r(np.sqrt(np.mean(vdyn[:, s])) / M.DEG for s in q))
    print("  beta", r(np.mean(beta[:, s]) for s in q), "bias NEES", r([np.mean(e[..., 4] ** 2 / pbb)]))

"""Kink statistic of the (not adopted) kink-detector patch over time, corridor (fifth pass).

    git apply benchmarks/vertical_nees/kink_detector.patch
    PYTHONPATH=$PWD python benchmarks/vertical_nees/kink_stat.py RUNS "dict(slope_quiet=0.1, ...)"

Per 2 s: each laser's EWMA m of its normalised range innovation (mean over runs), its
statistic c = m^2 (2 - a) / a (chi-square(1) for white unit innovations) and the slope-walk
gain.
"""
import sys, json
import numpy as np, jax, jax.numpy as jnp
from jaxsam import vertical as V
from jaxsam.vertical import _filter as F
from jaxsam.simulation import vertical as SV
N = int(sys.argv[1]); cfgkw = eval(sys.argv[2]) if len(sys.argv) > 2 else {}
key = jax.random.PRNGKey(0); k_ter, k_runs = jax.random.split(key)
terrain, y = SV.scenario_terrain("corridor", k_ter, terrain_sigma=0.0, terrain_length=1.0)
vehicle = V.Vehicle(); drive = SV.DriveConfig(duration=60.0, y=y)
keys = jax.random.split(k_runs, N)
truth, inputs = jax.jit(jax.vmap(lambda k: SV.simulate_drive(k, terrain, vehicle, drive)))(keys)
prior = V.default_prior(vehicle, x_front=drive.x_start)
cfg = V.config_for(jax.tree.map(lambda a: a[0], inputs), vehicle, prior, grid_resolution=0.05, **cfgkw)
params = V.NoiseParams()
params = V.NoiseParams(*[jnp.asarray(v, dtype=float) for v in params])
def one(inp):
    T = inp.dx.shape[0]
    data = F.StepData(jnp.arange(T, dtype=jnp.int32), inp.dx, inp.ranges, inp.imu_pitch, inp.gyro_rate, jnp.broadcast_to(inp.dt, (T,)))
    def body(st, d):
        st2, out = F.filter_step(params, vehicle, cfg, st, d)
        return st2, (st2.kink, F.kink_gain(st2.kink, cfg))
    return jax.lax.scan(body, F.init_state(prior, vehicle, cfg), data)[1]
kk, gg = jax.jit(jax.vmap(one))(inputs)
kk = np.asarray(kk); gg = np.asarray(gg)
a = cfg.kink_memory; c = kk**2 * (2-a)/a
for t0 in range(0, 60, 2):
    sl = slice(int(t0/0.05), int((t0+2)/0.05))
    print(f"{t0:2d}s  m0 {kk[:, sl, 0].mean():6.2f} m1 {kk[:, sl, 1].mean():6.2f}  c0 {c[:, sl, 0].mean():6.2f} c1 {c[:, sl, 1].mean():6.2f}  gain0 {gg[:, sl, 0].mean():.2f} gain1 {gg[:, sl, 1].mean():.2f}")

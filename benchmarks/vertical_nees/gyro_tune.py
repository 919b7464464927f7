"""Loss (c) fit from 3x off (gating on), as `jaxsam tune` does, with library calls only."""
import time, json, sys
import jax, jax.numpy as jnp, numpy as np
import jaxsam
from jaxsam import vertical as V
from jaxsam.simulation import terrain as tr
from jaxsam.simulation.vertical import DriveConfig, SensorNoise, simulate_drive
from jaxsam.tuning import tune
from jaxsam.tuning.ekf import VERTICAL_TRUE_FIELDS, vertical_nll_loss
runs, dur = int(sys.argv[1]), float(sys.argv[2])
vehicle = V.Vehicle(); terrain = tr.corridor(); drive = DriveConfig(duration=dur); noise = SensorNoise()
sim = jax.jit(jax.vmap(lambda k: simulate_drive(k, terrain, vehicle, drive, noise)[1]))
inputs = sim(jax.random.split(jax.random.PRNGKey(7), runs))
prior = V.default_prior(vehicle, x_front=drive.x_start, z_front=float(tr.height_at(terrain, jnp.array([drive.x_start, drive.y]))))
cfg = V.config_for(jax.tree.map(lambda x: x[0], inputs), vehicle, prior)
loss = vertical_nll_loss(vehicle, prior, cfg)
true = {k: float(getattr(noise, k)) for k in VERTICAL_TRUE_FIELDS}
factors = dict(zip(VERTICAL_TRUE_FIELDS, (3.0, 1.0 / 3.0, 3.0, 1.0 / 3.0)))
p0 = {k: jnp.log(jnp.asarray(true[k] * factors[k])) for k in VERTICAL_TRUE_FIELDS}
t0 = time.time()
res = tune(loss, p0, inputs, max_steps=60, names=sorted(VERTICAL_TRUE_FIELDS))
fit = {k: float(jnp.exp(v)) / true[k] for k, v in res.params.items()}
print(json.dumps(dict(fitted_over_true=fit, steps=res.num_steps, converged=res.converged, seconds=time.time() - t0)))

"""Tenth pass: the corridor's prior-start NEES split over the eigen-directions of P (issue 15).

    PYTHONPATH=$PWD python benchmarks/vertical_nees/start_prior_eig.py RUNS ['CONFIG']

The drives of ``jaxsam vertical --scenario corridor --runs RUNS --start-tilt prior`` (same keys
and tilts as ``start_prior.py``), filtered with ``FilterConfig(**CONFIG)``; for every 10th step
from 5 s, the mean of ``(u_j' D^-1 e)^2 / lambda_j`` for the eigen-directions ``u_j`` of the
correlation matrix ``D^-1 P D^-1`` (smallest eigenvalue first, as ``eig_nees.py``), with the
three states loading most on each. Their mean is the ANEES/n over those steps.
"""
import sys

import numpy as np


def main(N, cfgkw):
    import jax
    from jaxsam import vertical as V
    from jaxsam.simulation import vertical as SV
    from jaxsam.simulation.terrain import tilted
    key = jax.random.PRNGKey(0)
    k_ter, k_runs = jax.random.split(key)
    terrain, y = SV.scenario_terrain("corridor", k_ter)
    vehicle = V.Vehicle()
    drive = SV.DriveConfig(duration=60.0, y=y)
    prior = V.default_prior(vehicle, x_front=drive.x_start)
    cov = np.asarray(prior.cov)
    sig = float(np.sqrt(cov[0, 0] - cov[2, 2]))
    keys = jax.random.split(k_runs, N)
    tilts = sig * jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(k, 7), ()))(keys)

    def sim_one(k, t):
        ter = tilted(terrain, t, drive.x_start)
        tr, inp = SV.simulate_drive(k, ter, vehicle, drive)
        return tr, inp, SV.ground_height_along(ter, drive.x_start, y)

    truth, inputs, z0 = jax.jit(jax.vmap(sim_one))(keys, tilts)
    cfg = V.config_for(jax.tree.map(lambda a: a[0], inputs), vehicle, prior, keep_covariance=True,
                       **cfgkw)
    xt = jax.vmap(SV.truth_states)(truth)
    priors = jax.vmap(lambda z: prior._replace(z_front=z))(z0)
    est = jax.jit(jax.vmap(lambda i, tr, pr: V.vertical_filter(V.NoiseParams(), i, vehicle, pr, cfg,
                                                               truth=tr)))(inputs, xt, priors)
    e, C = np.asarray(est.mean - xt), np.asarray(est.cov)
    names = V.state_names(vehicle.n_lasers)
    n = e.shape[-1]
    out, load = [], []
    for k in range(100, e.shape[1], 10):
        dsd = np.sqrt(np.einsum("rii->ri", C[:, k]))
        w, U = np.linalg.eigh(C[:, k] / dsd[:, :, None] / dsd[:, None, :])
        z = np.einsum("rji,rj->ri", U, e[:, k] / dsd)
        out.append(z ** 2 / w)
        load.append(np.abs(U).mean(0))
    m, L = np.mean(out, axis=(0, 1)), np.mean(load, axis=0)
    print(f"config {cfgkw}: ANEES/n over these steps {m.mean():.3f}")
    for j in range(n):
        top = np.argsort(-L[:, j])[:3]
        print(f"  direction {j}: NEES {m[j]:.2f}  loads", ", ".join(f"{names[i]} {L[i, j]:.2f}" for i in top))


if __name__ == "__main__":
    main(int(sys.argv[1]), eval(sys.argv[2]) if len(sys.argv) > 2 else {})

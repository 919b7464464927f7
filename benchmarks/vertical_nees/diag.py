import sys, time, json
import numpy as np, jax, jax.numpy as jnp
import jaxsam
from jaxsam import vertical as V
from jaxsam.simulation import vertical as SV
from jaxsam.vertical import _model as M

def run(scenario="corridor", N=20, duration=60.0, seed=0, ts=0.03, tl=0.3, params=None, cfgkw={}, priorkw=None, out=None, noise=SV.SensorNoise() if False else None):
    key = jax.random.PRNGKey(seed)
    k_ter, k_runs = jax.random.split(key)
    rough = scenario == "rough"
    ts, tl = (ts, tl) if rough else (0.0, 1.0)
    terrain_of = lambda k: SV.scenario_terrain(scenario, k, terrain_sigma=ts, terrain_length=tl)[0]
    terrain, y = SV.scenario_terrain(scenario, k_ter, terrain_sigma=ts, terrain_length=tl)
    vehicle = V.Vehicle()
    drive = SV.DriveConfig(duration=duration, y=y)
    keys = jax.random.split(k_runs, N); kt = jax.random.split(k_ter, N)
    def sim_one(k, kk):
        ter = terrain_of(kk) if rough else terrain
        tr, inp = SV.simulate_drive(k, ter, vehicle, drive, noise if noise is not None else SV.SensorNoise())
        return tr, inp, SV.ground_height_along(ter, drive.x_start, y)
    truth, inputs, z_start = jax.jit(jax.vmap(sim_one))(keys, kt)
    pk = V.roughness_prior_sigmas(vehicle, ts, tl) if priorkw is None else priorkw
    prior = V.default_prior(vehicle, x_front=drive.x_start, **pk)
    cfg = V.config_for(jax.tree.map(lambda a: a[0], inputs), vehicle, prior, grid_resolution=0.05, **V.roughness_config(ts, tl), **cfgkw)
    params = V.roughness_noise(ts, tl) if params is None else params
    x_true = jax.vmap(SV.truth_states)(truth)
    priors = jax.vmap(lambda z: prior._replace(z_front=z))(z_start)
    filt = jax.jit(jax.vmap(lambda i, tr, pr: V.vertical_filter(params, i, vehicle, pr, cfg, truth=tr)))
    t0 = time.time(); est = filt(inputs, x_true, priors); jax.block_until_ready(est); tc = time.time()-t0
    e = np.asarray(est.mean - x_true); var = np.asarray(est.var)
    n = e.shape[-1]
    nees = np.asarray(est.nees)
    th_e = e[..., 0]; sd = np.sqrt(var[..., 0])
    lt = V.lost_track(th_e, sd, drive.dt); lt2 = V.lost_track(th_e, sd, drive.dt, n_sigma=np.inf)
    lt3 = V.lost_track(th_e, sd, drive.dt, max_error=np.inf)
    T = e.shape[1]
    q = [slice(i*T//6, (i+1)*T//6) for i in range(6)]
    names = V.state_names(2)
    r = dict(scenario=scenario, N=N, time=tc,
        lost=float(np.mean(lt.lost)), lost2deg=float(np.mean(lt2.lost)), lost3s=float(np.mean(lt3.lost)),
        lost_runs=np.flatnonzero(np.asarray(lt.lost)).tolist(),
        pitch_rmse=float(np.sqrt(np.mean(th_e**2))/M.DEG),
        pitch_rmse_sixths=[float(np.sqrt(np.mean(th_e[:, s]**2))/M.DEG) for s in q],
        anees=float(nees.mean()/n), anees_sixths=[float(nees[:, s].mean()/n) for s in q],
        nees_state={nm: [round(float(np.mean(e[:, s, j]**2/var[:, s, j])),2) for s in q] for j, nm in enumerate(names)},
        frac_beyond3s=float(np.mean(np.abs(th_e) > 3*sd)),
        reinit=float(np.asarray(est.flags.reinit).sum(1).mean()),
    )
    if out: np.savez(out, e=e, var=var, nees=nees, xf=np.asarray(est.x_front), ztrue=np.asarray(truth.z_front), zf=np.asarray(est.z_front))
    return r, est, truth, x_true

if __name__ == "__main__":
    sc = sys.argv[1]; N = int(sys.argv[2]); dur = float(sys.argv[3]) if len(sys.argv) > 3 else 60.0
    r, *_ = run(sc, N, dur, out=f"/tmp/vd/{sc}.npz")
    print(json.dumps(r, indent=1))

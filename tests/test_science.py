"""Issue 19: the simulator's key use, the C-SAM scenario frames, SAM at every epoch."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsam  # noqa: F401
from jaxsam.horizontal.motion import predict
from jaxsam.simulation import two_vehicles as tv


def test_slip_draws_independent_of_process_noise():
    """The bad-slip draws share no value with the process noise (they came from one key)."""
    sc = tv.Scenario(slip_vehicle=1)
    layout = tv.make_layout(sc)
    mask = np.asarray(layout.slip_mask) > 0
    assert mask.sum() >= 5
    sig = np.asarray(sc.motion_sigmas)
    for seed in range(4):
        w = np.asarray(tv.motion_noise(jax.random.PRNGKey(seed), sc, layout.slip_mask))
        slip = w[..., 1][mask] / sc.slip_sigma            # standard normal slip draws
        z = (w / sig).copy()
        z[..., 1][mask] = np.nan                            # the other draws, standardised
        z = z[np.isfinite(z)]
        d = np.abs(slip[:, None] - z[None, :]).min()
        assert d > 1e-9, f"seed {seed}: a slip draw equals a process-noise draw ({d:.2e})"


def test_simulated_truth_uses_motion_noise():
    """The simulator's truth is the nominal controls plus :func:`motion_noise`, integrated."""
    sc = tv.Scenario(num_steps=40, slip_vehicle=0, slip_window=(0.3, 0.6))
    layout = tv.make_layout(sc)
    key = jax.random.PRNGKey(3)
    d = tv.simulate(key, sc, layout)
    k_motion = jax.random.split(key, 3)[0]
    u = layout.controls + tv.motion_noise(k_motion, sc, layout.slip_mask)
    for v in range(2):
        x = np.asarray(layout.nominal[v, 0])
        xs = [x]
        for k in range(sc.num_steps - 1):
            x = np.asarray(predict(jnp.asarray(x), u[v, k], sc.dt))
            xs.append(x)
        np.testing.assert_allclose(np.stack(xs), np.asarray(d.truth_world[v]), atol=1e-10)


@pytest.mark.slow
@pytest.mark.parametrize("estimator", ["ekf"])
def test_csam_scenario_vehicle_frames(estimator):
    """Vehicle 1 (Q) in its own frame: its landmark NEES is like vehicle 0's (was ~6e4)."""
    from jaxsam.montecarlo.estimators import make_trial_fn
    from jaxsam.montecarlo.scenarios import make_scenario
    from jaxsam.montecarlo.runner import monte_carlo

    med = []
    for v in (0, 1):
        sc = make_scenario("csam", num_steps=40, vehicle=v)
        # frames: the layout's landmarks seen from the true local trajectory match the
        # noise-free observation geometry (first observation of each landmark)
        res = monte_carlo(make_trial_fn(sc, estimator), jax.random.PRNGKey(0), 8, batch_per_device=8,
                          progress=False)
        med.append(float(np.nanmedian(res["nees_landmarks"])))
    assert 0.5 < med[0] < 8.0, med
    assert 0.5 < med[1] < 8.0, med
    assert 1 / 3 < med[1] / med[0] < 3, med


def test_csam_scenario_landmarks_in_vehicle_frame():
    """Noise-free range and bearing from the local truth to the layout's landmarks equal the
    simulator's world-frame geometry, for both vehicles (an independent frame check)."""
    from jaxsam.horizontal.observation import range_bearing
    from jaxsam.montecarlo.scenarios import make_scenario

    sc2 = tv.Scenario(num_steps=30, slip_vehicle=-1)
    L = tv.make_layout(sc2)
    for v in (0, 1):
        sc = make_scenario("csam", num_steps=30, vehicle=v)
        tr = sc.simulate(jax.random.PRNGKey(1))
        d = tv.simulate(jax.random.PRNGKey(1), sc2, L)
        keep = np.asarray(L.obs_pose[v]) > 0
        pose_ids = np.asarray(L.obs_pose[v])[keep]
        lm_world = np.asarray(L.landmarks)[np.asarray(L.obs_landmark[v])[keep]]
        r_w, b_w = range_bearing(d.truth_world[v][pose_ids], jnp.asarray(lm_world))
        lm_local = np.asarray(sc.layout.landmarks)[sc.layout.obs_landmark]
        r_l, b_l = range_bearing(tr.truth[sc.layout.obs_pose], jnp.asarray(lm_local))
        np.testing.assert_allclose(np.asarray(r_l), np.asarray(r_w), atol=1e-9)
        np.testing.assert_allclose(np.asarray(b_l), np.asarray(b_w), atol=1e-9)


@pytest.fixture(scope="module")
def tiny_huang_sam():
    from jaxsam.montecarlo.scenarios import make_scenario
    sc = make_scenario("huang", max_epochs=24)
    trial = jax.jit(sc.simulate)(jax.random.PRNGKey(2))
    return sc.layout, trial


def test_sam_every_epoch_equals_batch_sam(tiny_huang_sam, monkeypatch):
    """Relinearised at every epoch with 3 GN steps, SAM at every epoch is the from-scratch
    LM optimum of the data up to t, with its marginals (sam_at_epochs, dense Cholesky).
    Blocks of 5 poses in the landmarks' Schur complement (several blocks, some after t)."""
    from jaxsam.montecarlo import sam as S
    from jaxsam.montecarlo.sam import sam_at_epochs, sam_every_epoch
    monkeypatch.setattr(S, "_CHUNK", 5)
    L, trial = tiny_huang_sam
    ep = np.arange(1, L.num_epochs)
    ref = jax.jit(lambda t: sam_at_epochs(L, t, ep, epoch_batch=1))(trial)
    r = jax.jit(lambda t: sam_every_epoch(L, t, relinearize_every=1, gn_steps=3))(trial)
    assert bool(np.all(r.relinearized))
    np.testing.assert_allclose(r.pose, ref.pose, atol=1e-6)
    np.testing.assert_allclose(r.pose_cov, ref.pose_cov, rtol=1e-4, atol=1e-10)
    seen = (L.first_seen[None, :] <= ep[:, None])
    np.testing.assert_allclose(np.where(seen[..., None], r.landmarks, 0), np.where(seen[..., None], ref.landmarks, 0),
                               atol=1e-6)
    np.testing.assert_allclose(np.where(seen[..., None, None], r.landmark_cov, 0),
                               np.where(seen[..., None, None], ref.landmark_cov, 0), rtol=1e-4, atol=1e-10)


def test_sam_incremental_step_is_exact_gauss_newton(tiny_huang_sam, monkeypatch):
    """Between relinearisations, epoch t's estimate and covariance are one Gauss-Newton step
    of the whole problem up to t at the linearisation points (rebuilt here from the outputs:
    pose s enters at pose_{s-1} (+) z_{s-1}, a landmark at its first sighting from there),
    solved densely."""
    from jaxsam.geometry import compose, transform_point
    from jaxsam.horizontal.linear import DenseCholesky, linearize
    from jaxsam.horizontal.problem import Values
    import equinox as eqx
    from jaxsam.horizontal.solver import marginal_covariances
    from jaxsam.montecarlo.sam import mask_to_epoch, sam_every_epoch, sam_problem
    from jaxsam.montecarlo import sam as S
    monkeypatch.setattr(S, "_CHUNK", 7)
    L, trial = tiny_huang_sam
    K, M = L.num_epochs, L.num_landmarks
    r = jax.jit(lambda t: sam_every_epoch(L, t, relinearize_every=1000, gn_steps=1))(trial)
    est = np.concatenate([np.asarray(L.x0)[None], np.asarray(r.pose)])
    lin = np.concatenate([np.asarray(L.x0)[None], np.asarray(compose(jnp.asarray(est[:-1]), trial.increments))])
    first = np.zeros(M, int)
    ids, rows = np.unique(L.obs_landmark, return_index=True)
    first[ids] = rows
    pts = np.asarray(transform_point(jnp.asarray(lin[L.first_seen]), trial.obs_z[first]))
    v = Values(jnp.asarray(lin), jnp.asarray(pts))
    problem, _ = sam_problem(L, trial, init=v)
    dc = DenseCholesky()

    @eqx.filter_jit
    def gauss_newton_at(problem, v, t):
        """The dense GN step and marginals of the problem up to epoch ``t`` (traced: one
        compile for every t; inside jit: no singular check, landmarks not yet seen have no
        information)."""
        p = mask_to_epoch(problem, L, t)
        delta = dc.solve(p, dc.build(p, linearize(p, v)), 0.0)
        return (delta,) + marginal_covariances(p, v, t[None], jnp.arange(M), dc)

    for t in (5, 13, K - 2):
        delta, pc, lc = gauss_newton_at(problem, v, jnp.asarray(t))
        delta = np.asarray(delta)
        x_t = lin[t] + delta[3 * t:3 * t + 3]
        x_t[2] = (x_t[2] + np.pi) % (2 * np.pi) - np.pi
        np.testing.assert_allclose(r.pose[t - 1], x_t, atol=1e-9)
        np.testing.assert_allclose(r.pose_cov[t - 1], pc[0], rtol=1e-7, atol=1e-13)
        seen = L.first_seen <= t
        np.testing.assert_allclose(r.landmarks[t - 1][seen], (pts + delta[3 * K:].reshape(M, 2))[seen], atol=1e-9)
        np.testing.assert_allclose(r.landmark_cov[t - 1][seen], lc[seen], rtol=1e-7, atol=1e-13)

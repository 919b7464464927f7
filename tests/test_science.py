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

"""Id-free simulation, PCM consistency of rendezvous and the two-vehicle pipeline."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsam.association import rendezvous as rdv
from jaxsam.geometry import compose, inverse
from jaxsam.horizontal.observation import range_bearing
from jaxsam.simulation.association import (AssociationScenario, footprint_match, make_association_layout,
                                           simulate_association)
from jaxsam.simulation.two_vehicles import Scenario

BASE = Scenario(num_steps=40, num_landmarks=10, max_rendezvous=10, slip_vehicle=-1)


@pytest.fixture(scope="module")
def tiny():
    cfg = AssociationScenario(base=BASE, outlier_rate=0.25)
    lay = make_association_layout(cfg)
    return cfg, lay, jax.jit(lambda k: simulate_association(k, cfg, lay))(jax.random.PRNGKey(3))


def test_simulation_shares_and_labels(tiny):
    cfg, lay, d = tiny
    R = lay.base.rdv_time.size
    Nc = int(d.cand_vehicle.size)
    assert Nc == 2 * R + 2 * lay.num_wrong_time + lay.num_confusions
    spurious = Nc - 2 * R
    assert spurious / Nc == pytest.approx(cfg.outlier_rate, abs=1.0 / Nc)
    assert int(jnp.sum(d.cand_true)) == 2 * R
    assert bool(jnp.all(footprint_match(d.cand_diameter, cfg)))
    # true candidates measure the other vehicle: range from the truth within 5 sigma
    tw = np.asarray(d.base.truth_world)
    t = lay.base.rdv_time
    r_true, _ = range_bearing(jnp.asarray(tw[0][t]), jnp.asarray(tw[1][t][:, :2]))
    np.testing.assert_allclose(np.asarray(d.cand_range[:R]), r_true, atol=5 * BASE.sigma_r)
    for v in range(2):
        K = lay.base.obs_pose[v].size
        assert d.det_pose[v].shape == (K + lay.num_clutter,)
        assert np.all(np.asarray(d.det_truth[v][K:]) == -1)
        assert np.all(np.asarray(d.det_range[v][K:]) <= BASE.max_range)


def test_missed_detection_rate_binomial():
    cfg = AssociationScenario(base=BASE, outlier_rate=0.0, p_miss=0.2)
    lay = make_association_layout(cfg)
    ds = jax.jit(jax.vmap(lambda k: simulate_association(k, cfg, lay)))(jax.random.split(jax.random.PRNGKey(0), 20))
    K = lay.base.obs_pose[0].size
    miss = 1.0 - np.asarray(ds.det_valid[0][:, :K]).mean()
    n = 20 * K
    assert abs(miss - 0.2) < 4 * np.sqrt(0.2 * 0.8 / n)


def test_bad_outlier_rate():
    with pytest.raises(ValueError, match="outlier_rate"):
        make_association_layout(AssociationScenario(base=BASE, outlier_rate=1.0))


def _rdv_setup(rng, n, sigma_r, sigma_b):
    xp = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-2, 2, n), rng.uniform(-3, 3, n)])
    anchor = np.array([4.0, 1.0, 2.5])
    xq_world = np.column_stack([xp[:, 0] + rng.uniform(1, 3, n), xp[:, 1] + rng.uniform(-1, 1, n),
                                rng.uniform(-3, 3, n)])
    xq = np.asarray(compose(inverse(jnp.asarray(anchor))[None], jnp.asarray(xq_world)))
    rp, bp = range_bearing(jnp.asarray(xp), jnp.asarray(xq_world[:, :2]))
    rq, bq = range_bearing(jnp.asarray(xq_world), jnp.asarray(xp[:, :2]))
    return xp, xq, np.asarray(rp), np.asarray(bp), np.asarray(rq), np.asarray(bq)


def test_pairwise_consistency_is_chi2_3():
    """With measurement noise only, the pairwise statistic of true pairs is chi2(3): its
    Monte Carlo mean is 3; a pair stamped at the wrong time is flagged."""
    rng = np.random.default_rng(0)
    n, sr, sb = 4, 0.03, np.deg2rad(1.0)
    xp, xq, rp, bp, rq, bq = _rdv_setup(rng, n, sr, sb)
    cov = np.zeros((n, n, 3, 3))
    stats = []
    for _ in range(150):
        C, d2 = rdv.pairwise_rendezvous_consistency(
            xp, cov, xq, cov, rp + sr * rng.normal(size=n), bp + sb * rng.normal(size=n),
            rq + sr * rng.normal(size=n), bq + sb * rng.normal(size=n), sr, sb)
        stats.append(d2[np.triu_indices(n, 1)])
    stats = np.concatenate(stats)
    assert abs(stats.mean() - 3.0) < 4 * np.sqrt(6.0 / stats.size) * 2  # pairs share terms: loose
    # wrong time: pair 0's measurements with pair 1's poses
    C, d2 = rdv.pairwise_rendezvous_consistency(xp[[1, 1, 2, 3]], cov, xq[[1, 1, 2, 3]], cov, rp, bp, rq, bq, sr, sb)
    assert not C[0, 2] and not C[0, 3] and C[2, 3]


def test_mutual_pairs_need_both_sides_and_equal_ranges():
    veh = np.array([0, 1, 0, 1, 0])
    t = np.array([5, 5, 9, 9, 12])
    r = np.array([2.0, 2.05, 3.0, 3.9, 1.0])
    pairs = rdv.mutual_pairs(veh, t, r, np.ones(5, bool), 0.03)
    np.testing.assert_array_equal(pairs, [[0, 1]])


@pytest.mark.slow
def test_all_rejected_stays_separate_and_says_so(tiny):
    from jaxsam.association.pipeline import associate_two_vehicles, build_submap
    cfg, lay, d = tiny
    subs = tuple(build_submap(cfg, d, v, window=10) for v in range(2))
    # only the one-sided confusions (landmarks mistaken for the other vehicle) remain
    first_confusion = 2 * lay.base.rdv_time.size + 2 * lay.num_wrong_time
    bad = d._replace(cand_valid=d.cand_valid & (jnp.arange(d.cand_valid.size) >= first_confusion))
    with pytest.warns(UserWarning, match="sub-maps stay separate"):
        res = associate_two_vehicles(cfg, bad, subs)
    assert not res.aligned and res.values is None and "rejected" in res.message
    assert not res.accepted.any()
    good = associate_two_vehicles(cfg, d, subs)
    assert good.aligned
    truth_anchor = np.asarray(d.base.start_Q)
    assert np.linalg.norm(np.asarray(good.anchor)[:2] - truth_anchor[:2]) < 0.3


@pytest.mark.slow
def test_experiment_tiny(tmp_path):
    from jaxsam.cli import main
    rc = main(["association", "--out", str(tmp_path), "--steps", "40", "--landmarks", "10", "--trials", "1",
               "--rates", "0", "0.2"])
    assert rc == 0
    env = json.loads((tmp_path / "metrics.json").read_text())
    assert env["command"] == "association" and env["args"]["rates"] == [0.0, 0.2]
    m = env["metrics"]
    assert [e["outlier_rate"] for e in m["sweep"]] == [0.0, 0.2]
    # Reference run (seed 0, CPU, x64): every rendezvous and landmark decision right at both
    # rates, joint map RMSE 0.347 m, equal to the oracle's (true associations). (0.284 m before
    # the simulator's slip draws got their own key, issue 19: other noise, another map.)
    for e in m["sweep"]:
        assert e["rendezvous_precision"] == 1.0 and e["rendezvous_recall"] == 1.0, e
        assert e["landmark_association_f1"] == 1.0, e
        assert e["joint_map_rmse"] == pytest.approx(0.347, abs=0.02)
        assert e["joint_map_rmse"] == pytest.approx(e["joint_map_rmse_oracle"], rel=0.01)
    assert m["all_rejected_case"]["aligned"] is False and m["all_rejected_case"]["warned"] is True
    assert (tmp_path / "association_sweep.png").stat().st_size > 10_000
    assert (tmp_path / "association_map.png").stat().st_size > 10_000
